"""A model's own planner defaults (its manifest's ``planner`` section), set with ``lmap-train planner-defaults`` and
served by the real binary: its episodes get them over the server's, a request's overrides still win, and a bad
section is refused by name, by the tool and by the server, without touching the checkpoint."""

from __future__ import annotations

import json
import subprocess

import numpy as np

from lmap_client.client import PlannerClient
from test_deploy_support import ROOT, Server, binary, make_checkpoint


def planner_defaults(ckpt, *sets: str) -> subprocess.CompletedProcess[str]:
    train = binary("LMAP_TRAIN_BIN", "lmap-train", "lmap-models")
    return subprocess.run([str(train), "planner-defaults", "--ckpt", str(ckpt), *sets], cwd=ROOT,
                          capture_output=True, text=True, timeout=120)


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
