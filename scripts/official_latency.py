"""The official L-MAP planner's decision latency on this CPU (docs/official-reference.md, "Method").

Times the official `MCTS_P` (pre-construction, 100 iterations, final decode) on random-init hopper
models, one thread, a fresh random normalized state per decision, in this process only: run one
configuration per process, one process at a time, in the same hour as `lmap-bench speedup`.

    git clone https://github.com/BaitingLuo/L-MAP "$OFFICIAL"   # commit 1f4379fe, any folder outside the repo
    sed -i "s/.to('cuda')/.to('cpu')/" "$OFFICIAL/latentplan/search/mcts_expand.py"
    .venv-baselines/bin/python scripts/official_latency.py --official "$OFFICIAL" --width 128 --depth 3

Needs torch and networkx (`.venv-baselines` has both). Prints one JSON line: the CPU, the
configuration, every timed repetition and their median.
"""

import argparse
import contextlib
import io
import json
import os
import statistics
import sys
import time
import types
from pathlib import Path

for var in ("OMP_NUM_THREADS", "MKL_NUM_THREADS", "OPENBLAS_NUM_THREADS"):
    os.environ[var] = "1"

import numpy as np  # noqa: E402
import torch  # noqa: E402

# The hopper locomotion config of the official config/vqvae.py: O=11, A=3, macro 3, 2 tokens
# (subsampled_sequence_length 6): the VQ-VAE's block is 6 transitions of 22, the prior's 6.
OBS, ACT, MACRO, TOKENS = 11, 3, 3, 2
TRANSITION = OBS + MACRO * ACT + 2


class Config(dict):
    """The official `utils.Config` as the models read it: attribute access and `in`."""

    __getattr__ = dict.__getitem__


def import_official(root: Path):
    """The official models and planner, without the packages the planner never reaches."""
    for name in ("mujoco_py", "d4rl", "gym", "skvideo", "skvideo.io", "wandb", "git", "tap", "cv2"):
        sys.modules.setdefault(name, types.ModuleType(name))
    sys.path.insert(0, str(root))
    # latentplan/search/__init__.py imports the rendering code; register the package empty.
    search = types.ModuleType("latentplan.search")
    search.__path__ = [str(root / "latentplan" / "search")]
    sys.modules["latentplan.search"] = search
    from latentplan.models.vqvae import TransformerPrior, VQContinuousVAE
    from latentplan.search.optimizer import MCTS_P

    return VQContinuousVAE, TransformerPrior, MCTS_P


def models(width: int, VQContinuousVAE, TransformerPrior):
    heads, layers, pdrop = 4, 4, 0.1
    common = {"n_layer": layers, "n_head": heads, "n_embd": width, "observation_dim": OBS, "K": 512,
              "latent_step": 1, "embd_pdrop": pdrop, "resid_pdrop": pdrop, "attn_pdrop": pdrop,
              "obs_shape": [-1]}
    vq = VQContinuousVAE(Config(common, vocab_size=100, block_size=TOKENS * MACRO * TRANSITION,
                                action_dim=ACT, transition_dim=TRANSITION, action_weight=5, reward_weight=1,
                                value_weight=1, position_weight=1, first_action_weight=0.3, return_weight=0.3,
                                state_weight=0.3, trajectory_embd=512, model="VQTransformer", ma_update=True,
                                residual=True, bottleneck="vq", masking="uniform", state_conditional=True,
                                macro_step=MACRO))
    prior = TransformerPrior(Config(common, block_size=TOKENS * MACRO))
    return vq.eval(), prior.eval()


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--official", type=Path, required=True, help="an export of BaitingLuo/L-MAP, patched to CPU")
    ap.add_argument("--width", type=int, choices=(128, 512), required=True, help="E (128: 32 per head)")
    ap.add_argument("--depth", type=int, required=True, help="D in macros")
    ap.add_argument("--reps", type=int, default=7, help="timed decisions after one warm-up")
    args = ap.parse_args()
    torch.set_num_threads(1)
    torch.set_num_interop_threads(1)
    torch.manual_seed(0)
    vq_cls, prior_cls, mcts = import_official(args.official)
    vq, prior = models(args.width, vq_cls, prior_cls)
    rng = np.random.default_rng(0)

    def decide() -> float:
        state = torch.from_numpy(rng.standard_normal(OBS).astype(np.float32))
        x = torch.cat([state, torch.tensor([-1.0, -1.0, 0.0, 0.0, 0.0])]).view(1, 1, -1)
        start = time.perf_counter()
        with contextlib.redirect_stdout(io.StringIO()):  # MCTS_P prints its phases
            mcts(prior, vq, x, initial_width=16, n_expand=4, n_action=4, b_percent=0.5, action_percent=0.5,
                 pw_alpha=0.1, mcts_itr=100, macro_step=MACRO, depth=args.depth)
        return time.perf_counter() - start

    def count(m: torch.nn.Module) -> int:
        return sum(p.numel() for p in m.parameters())

    warm = decide()
    times = [decide() for _ in range(args.reps)]
    lines = Path("/proc/cpuinfo").read_text().splitlines()
    cpu = next((line.split(":", 1)[1].strip() for line in lines if line.startswith("model name")), "?")
    print(json.dumps({"cpu": cpu, "width": args.width, "depth": args.depth, "warm_up_s": round(warm, 4),
                      "times_s": [round(t, 4) for t in times], "median_s": round(statistics.median(times), 4),
                      "parameters": {"vqvae": count(vq), "prior": count(prior)}, "torch": torch.__version__}))


if __name__ == "__main__":
    main()
