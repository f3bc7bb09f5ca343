"""An official L-MAP checkpoint, imported with ``lmap-train import-official`` and served by the real binary.

The committed fixture (models/tests/fixtures/official: state dicts written by the official model classes at a
small width, hopper-like sizes) is imported; ``models/tests/official_import.rs`` checks the numerical parity.
Here the server serves the result: its episodes search the official way (``compat = official``, from the
manifest's ``planner`` section) unless they override it, and they plan.
"""

from __future__ import annotations

import json
import subprocess

import numpy as np

from lmap_client.client import PlannerClient
from test_deploy_support import ROOT, Server, binary

FIXTURE = ROOT / "models" / "tests" / "fixtures" / "official"


def test_an_imported_official_checkpoint_is_served_with_compat_official(tmp_path):
    out = tmp_path / "official-hopper"
    subprocess.run([str(binary("LMAP_TRAIN_BIN", "lmap-train", "lmap-models")), "import-official",
                    "--vqvae", str(FIXTURE / "state_3.pt"), "--prior", str(FIXTURE / "prior_state_3.pt"),
                    "--env", "hopper-medium-replay-v2", "--stats", str(FIXTURE / "stats.json"), "--any-size",
                    "--out", str(out)], cwd=ROOT, check=True, timeout=300, stdout=subprocess.DEVNULL)
    manifest = json.loads((out / "manifest.json").read_text())
    assert manifest["planner"] == {"compat": "official"}
    srv = Server(out, tmp_path / "server.log", "--planner", "iterations=6")
    try:
        srv.wait_serving()
        with PlannerClient(srv.address) as client:
            info = client.get_model_info()
            assert (info.obs_dim, info.act_dim, info.macro_len, info.codebook_size) == (11, 3, 3, 16)
            assert info.planner_defaults.compat == "official"
            rng = np.random.default_rng(0)
            with client.episode(seed=1, budget_ms=5000, max_iterations=6) as ep:
                assert ep.settings.compat == "official"
                for _ in range(3):
                    action = ep.act(rng.normal(size=11).astype(np.float32))
                    assert action.shape == (3,) and np.all(np.isfinite(action))
                    assert ep.last.stats.iterations >= 1
            with client.episode(seed=2, budget_ms=5000, max_iterations=6, compat="lmap") as ep:
                assert ep.settings.compat == "lmap"
                assert ep.act(np.zeros(11, dtype=np.float32)).shape == (3,)
    finally:
        srv.stop()
