"""A model's own planner defaults (its manifest's ``planner`` section), set with ``lmap-train planner-defaults`` and
served by the real binary: its episodes get them over the server's, a request's overrides still win, and a bad
section is refused by name, by the tool and by the server, without touching the checkpoint."""

from __future__ import annotations

import json
import subprocess

import numpy as np
import pytest

from lmap_client import errors
from lmap_client.client import PlannerClient
from test_deploy_support import ROOT, Server, binary, make_checkpoint


def lmap_train(*args: str) -> subprocess.CompletedProcess[str]:
    train = binary("LMAP_TRAIN_BIN", "lmap-train", "lmap-models")
    return subprocess.run([str(train), *args], cwd=ROOT, capture_output=True, text=True, timeout=600)


def planner_defaults(ckpt, *sets: str) -> subprocess.CompletedProcess[str]:
    return lmap_train("planner-defaults", "--ckpt", str(ckpt), *sets)


def test_a_models_planner_defaults_apply_to_its_episodes_and_bad_ones_are_refused_by_name(tmp_path):
    ck = make_checkpoint(tmp_path)
    done = planner_defaults(ck, "support_penalty=0.5", "support_measure=prior")
    assert done.returncode == 0, done.stderr
    assert json.loads(done.stdout) == {"support_measure": "prior", "support_penalty": 0.5}
    manifest = (ck / "manifest.json").read_text()

    # Refused by the tool, naming the key; the manifest is as it was.
    for bad, key in (("bogus=1", "planner.bogus"), ("support_measure=nearest", "planner.support_measure"),
                     ("support_penalty=-1", "support_penalty")):
        refused = planner_defaults(ck, bad)
        assert refused.returncode != 0 and key in refused.stderr, (bad, refused.stderr)
        assert (ck / "manifest.json").read_text() == manifest
    # Printing the section, or setting what it already holds, does not rewrite the file (laid out by hand here,
    # as the tool would not write it).
    hand_laid = json.dumps(json.loads(manifest), indent=1)
    (ck / "manifest.json").write_text(hand_laid)
    for sets in ((), ("support_penalty=0.5",)):
        shown = planner_defaults(ck, *sets)
        assert shown.returncode == 0 and json.loads(shown.stdout)["support_penalty"] == 0.5, shown.stderr
        assert (ck / "manifest.json").read_text() == hand_laid
    (ck / "manifest.json").write_text(manifest)

    srv = Server(ck, tmp_path / "server.log", "--planner", "iterations=5")
    try:
        srv.wait_serving()
        with PlannerClient(srv.address) as client:
            d = client.get_model_info().planner_defaults
            assert (d.support_penalty, d.support_measure, d.iterations) == (0.5, "prior", 5)
            rng = np.random.default_rng(0)
            with client.episode(seed=1, budget_ms=5000) as ep:
                assert (ep.settings.support_penalty, ep.settings.support_measure) == (0.5, "prior")
                for _ in range(3):
                    assert np.all(np.isfinite(ep.act(rng.normal(size=4).astype(np.float32))))
                assert ep.last.stats.iterations == 5
            with client.episode(seed=2, budget_ms=5000, support_penalty=0.0) as ep:
                assert ep.settings.support_penalty == 0.0
                assert ep.act(np.zeros(4, dtype=np.float32)).shape == (2,)
    finally:
        srv.stop()

    # A hand-edited section the planner cannot read: the server does not start, and says which key.
    m = json.loads(manifest)
    m["planner"] = {"depth": "deep"}
    (ck / "manifest.json").write_text(json.dumps(m))
    log = tmp_path / "refused.log"
    srv = Server(ck, log)
    assert srv.proc.wait(timeout=60) != 0
    assert "planner.depth" in log.read_text()


def test_the_ensemble_measure_needs_a_decoder_ensemble_which_lmap_train_adds_and_the_server_serves(tmp_path):
    ck = make_checkpoint(tmp_path)
    # Without an ensemble: the tool refuses the measure, and so does the server, for an episode that asks.
    refused = planner_defaults(ck, "support_measure=ensemble")
    assert refused.returncode != 0 and "planner.support_measure" in refused.stderr, refused.stderr
    srv = Server(ck, tmp_path / "plain.log")
    try:
        srv.wait_serving()
        with PlannerClient(srv.address) as client, pytest.raises(errors.InvalidArgument) as ei:
            client.start_episode(support_penalty=1.0, support_measure="ensemble")
        assert ei.value.field == "overrides.support_measure"
    finally:
        srv.stop()

    # Two extra decoders on the checkpoint's frozen codebook (the same synthetic data it was trained on).
    data = tmp_path / "ensemble-data.hdf5"
    assert lmap_train("synth", "--out", str(data), "--steps", "3000").returncode == 0
    done = lmap_train("ensemble", "--ckpt", str(ck), "--data", str(data), "--heads", "3", "--steps", "20",
                      "--batch-size", "64", "--quiet")
    assert done.returncode == 0, done.stderr
    assert json.loads(done.stdout)["extra_heads"] == 2
    inspected = lmap_train("inspect", str(ck))
    assert inspected.returncode == 0 and "2 extra decoders" in inspected.stdout, inspected.stdout
    assert planner_defaults(ck, "support_penalty=1", "support_measure=ensemble").returncode == 0

    srv = Server(ck, tmp_path / "ensemble.log", "--planner", "iterations=5")
    try:
        srv.wait_serving()
        with PlannerClient(srv.address) as client:
            d = client.get_model_info().planner_defaults
            assert (d.support_penalty, d.support_measure) == (1.0, "ensemble")
            rng = np.random.default_rng(0)
            with client.episode(seed=1, budget_ms=5000) as ep:
                assert ep.settings.support_measure == "ensemble"
                for _ in range(3):
                    assert np.all(np.isfinite(ep.act(rng.normal(size=4).astype(np.float32))))
                assert ep.last.stats.iterations == 5
    finally:
        srv.stop()
