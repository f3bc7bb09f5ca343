"""Train a d3rlpy offline-RL baseline (BC, IQL, CQL) on an lmap D4RL-layout dataset and export its actor.

Run with the separate baselines venv (d3rlpy 2.8.1 pins gymnasium==1.0.0; see baselines/README.md)::

    OMP_NUM_THREADS=1 MKL_NUM_THREADS=1 .venv-baselines/bin/python baselines/train_d3rlpy.py \
        --algo iql --data data/hopper-mod-medium.hdf5 --seed 0 --steps 50000 --out runs/baselines/medium/iql-s0

Equal compute: ``--cpu-seconds S`` instead of ``--steps`` trains for S seconds of this process's CPU time
(the CPU seconds one lmap training seed took on the same data: its manifest's ``cpu_seconds``); ``--wall-seconds
S`` the same in wall-clock seconds. The budget is spent, not predicted once: a calibration epoch (same data,
config and seed) gives a first plan of whole epochs, and after every epoch the plan is made again from the
throughput this run has measured so far, so the run ends at the whole epoch nearest its budget however fast the
calibration happened to run (a 1,000-step calibration beside other jobs had left runs up to 45% short). IQL's cosine
learning-rate schedule follows the plan (its T_max moves with it, continuously, and reaches zero at the last
step). train.json records the budget, the calibration, the steps trained and the CPU and wall seconds spent.

Resumable: every --save-interval epochs the run writes a resume point (``resume.json`` naming
``resume-<step>.d3``: parameters, optimizer and learning-rate schedule states, the steps, the calibration and
the CPU and wall seconds so far). The same command on the same --out continues from it, with the same steps
and schedule; the batch sampler is reseeded at the resumed step, so a resumed run is not bitwise the
uninterrupted one. The seconds a killed run spent past its last resume point are not counted.

Writes into --out:
  model.d3        the full d3rlpy model (config + parameters + optimizer state), d3rlpy's ``load_learnable``
  policy.npz      the actor exported to ``lmap_client.policy.ActorPolicy`` layout (verified, see export.py)
  train.json      wall time, steps, steps/s, hyperparameters, final epoch losses, export check
  logs/           d3rlpy's per-epoch CSV metrics
"""

from __future__ import annotations

import os

# One core: the other core of this machine runs benchmarks.  Must be set before torch is imported.
for _var in ("OMP_NUM_THREADS", "MKL_NUM_THREADS", "OPENBLAS_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

import argparse  # noqa: E402
import dataclasses  # noqa: E402
import json  # noqa: E402
import platform  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

import h5py  # noqa: E402
import numpy as np  # noqa: E402
import torch  # noqa: E402

torch.set_num_threads(1)
torch.set_num_interop_threads(1)

import d3rlpy  # noqa: E402

sys.path.insert(0, str(Path(__file__).resolve().parent))
from d3rlpy.algos.utility import build_scalers_with_transition_picker  # noqa: E402
from export import export_actor  # noqa: E402

BATCH_SIZE = 256


def load_dataset(path: str) -> tuple[d3rlpy.dataset.MDPDataset, np.ndarray]:
    with h5py.File(path, "r") as h:
        obs = h["observations"][:].astype(np.float32)
        act = h["actions"][:].astype(np.float32)
        rew = h["rewards"][:].astype(np.float32)
        term = h["terminals"][:].astype(bool)
        tout = h["timeouts"][:].astype(bool)
    # d3rlpy splits episodes at terminals | timeouts; the final row must close an episode.
    if not (term[-1] or tout[-1]):
        tout[-1] = True
    dataset = d3rlpy.dataset.MDPDataset(
        observations=obs, actions=act, rewards=rew, terminals=term, timeouts=tout,
        action_space=d3rlpy.constants.ActionSpace.CONTINUOUS,
    )
    return dataset, obs


def make_algo(name: str, steps: int, device: str):
    """d3rlpy's defaults per algorithm (batch 256); IQL with the reward scaling and actor cosine schedule of
    d3rlpy's MuJoCo reproduction script (reproductions/offline/iql.py)."""
    if name == "bc":
        # BCConfig defaults: lr 1e-3, Adam, deterministic tanh policy, [256, 256] ReLU encoder.
        cfg = d3rlpy.algos.BCConfig(batch_size=BATCH_SIZE)
    elif name == "iql":
        cfg = d3rlpy.algos.IQLConfig(
            actor_learning_rate=3e-4,
            critic_learning_rate=3e-4,
            batch_size=BATCH_SIZE,
            expectile=0.7,
            weight_temp=3.0,
            max_weight=100.0,
            reward_scaler=d3rlpy.preprocessing.ReturnBasedRewardScaler(multiplier=1000.0),
            actor_optim_factory=d3rlpy.optimizers.AdamFactory(
                lr_scheduler_factory=d3rlpy.optimizers.CosineAnnealingLRFactory(T_max=steps)
            ),
        )
    elif name == "cql":
        # CQLConfig defaults: actor 1e-4, critic 3e-4, temp 1e-4, alpha 1e-4, alpha_threshold 10,
        # conservative_weight 5, n_action_samples 10, 2 critics, [256, 256] ReLU encoders.
        cfg = d3rlpy.algos.CQLConfig(batch_size=BATCH_SIZE)
    else:
        raise SystemExit(f"unknown --algo {name!r}")
    return cfg.create(device=device)


def steps_for_budget(args: argparse.Namespace, dataset: d3rlpy.dataset.MDPDataset, out: Path,
                     seconds: float, clock) -> tuple[int, dict]:
    """The first plan: whole epochs that fit in ``seconds`` of ``clock`` (``time.time`` or ``time.process_time``)
    at the throughput of one calibration epoch (same data, config and seed; its own log directory)."""
    d3rlpy.seed(args.seed)
    probe = make_algo(args.algo, args.steps_per_epoch, args.device)
    fitter = probe.fitter(dataset, n_steps=args.steps_per_epoch, n_steps_per_epoch=args.steps_per_epoch,
                          experiment_name="calibration", with_timestamp=False,
                          logger_adapter=d3rlpy.logging.FileAdapterFactory(root_dir=str(out)),
                          show_progress=False, save_interval=10**9)
    t, wall, cpu = clock(), time.time(), time.process_time()
    for _ in fitter:
        pass
    rate = args.steps_per_epoch / (clock() - t)
    # The share of a core the calibration got: a wall-clock calibration starved by other jobs sets too
    # few steps for the whole budget (a CQL run beside builds got 8 % and trained 1,000 steps of ~6,000).
    cpu_share = (time.process_time() - cpu) / max(time.time() - wall, 1e-9)
    if clock is time.time and cpu_share < 0.7:
        print(f"[{args.algo} s{args.seed}] warning: the calibration got {cpu_share:.0%} of a core, so "
              f"{rate:.2f} steps/s understates this machine; on a shared machine use --cpu-seconds",
              file=sys.stderr, flush=True)
    epochs = max(1, int(seconds * rate // args.steps_per_epoch))
    return epochs * args.steps_per_epoch, {"steps": args.steps_per_epoch, "steps_per_s": round(rate, 2),
                                           "clock": clock.__name__, "cpu_share": round(cpu_share, 3)}


def replanned_steps(done: int, spent: float, budget_s: float, rate: float, steps_per_epoch: int) -> int:
    """The run's last step: ``done`` plus the whole epochs that the budget not yet ``spent`` buys at ``rate``
    steps per second, to the nearest epoch (so a run ends within half an epoch of its budget)."""
    return done + round(max(budget_s - spent, 0.0) * rate / steps_per_epoch) * steps_per_epoch


def cosine_schedules(algo) -> list:
    """The cosine learning-rate schedules of ``algo``'s optimizers (IQL's actor): each must end at the last step.
    torch's CosineAnnealingLR steps by the ratio of consecutive cosine values, so a new T_max bends the rest of
    the schedule toward zero at the new end without a jump."""
    from torch.optim.lr_scheduler import CosineAnnealingLR

    modules = algo.impl.modules
    found = [getattr(getattr(modules, f.name), "_lr_scheduler", None) for f in dataclasses.fields(modules)]
    return [s for s in found if isinstance(s, CosineAnnealingLR)]


RESUME = "resume.json"


def load_resume(settings: dict, out: Path) -> dict | None:
    """The run's resume point in ``out``, if any, checked against this command's ``run_settings``."""
    path = out / RESUME
    if not path.exists():
        return None
    state = json.loads(path.read_text())
    for key, value in settings.items():
        if state[key] != value:
            raise SystemExit(f"{key}: {value!r}, but the run in {out} was started with {state[key]!r} "
                             f"({path}); give the same settings or a new --out")
    return state


def run_settings(args: argparse.Namespace) -> dict:
    """What a resumed run must share with the run it continues; the budget as asked (its steps are a plan,
    made again after every epoch, so the plan is not part of it)."""
    if args.wall_seconds is not None:
        budget = {"wall_seconds": args.wall_seconds}
    elif args.cpu_seconds is not None:
        budget = {"cpu_seconds": args.cpu_seconds}
    else:
        budget = {"steps": args.steps}
    return {"algo": args.algo, "seed": args.seed, "data": os.path.basename(args.data),
            "steps_per_epoch": args.steps_per_epoch, "budget": budget}


def save_resume(algo, out: Path, state: dict) -> None:
    """Writes a resume point: the weights under a name of their own step, then the record naming them, so a
    kill at any moment leaves a record whose file exists; then drops the older weights."""
    name = f"resume-{state['step']}.d3"
    tmp = out / (name + ".tmp")
    algo.save_model(str(tmp))
    os.replace(tmp, out / name)
    record = out / (RESUME + ".tmp")
    record.write_text(json.dumps({**state, "model": name}))
    os.replace(record, out / RESUME)
    for old in out.glob("resume-*.d3"):
        if old.name != name:
            old.unlink()


def preloaded_libraries() -> str | None:
    """LD_PRELOAD, each library under the working directory (the repository root, where the queues run) named
    relative to it: the record says which build ran, not where this machine keeps it."""
    here = Path.cwd().resolve()

    def name(lib: str) -> str:
        path = Path(lib).resolve()
        return str(path.relative_to(here)) if path.is_relative_to(here) else lib

    value = os.environ.get("LD_PRELOAD")
    return ":".join(name(lib) for lib in value.split(":") if lib) if value else None


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--algo", required=True, choices=["bc", "iql", "cql"])
    ap.add_argument("--data", required=True)
    ap.add_argument("--seed", type=int, required=True)
    budget = ap.add_mutually_exclusive_group(required=True)
    budget.add_argument("--steps", type=int, help="gradient steps (multiple of --steps-per-epoch)")
    budget.add_argument("--wall-seconds", type=float,
                        help="train for about this wall-clock instead (steps set by a one-epoch calibration)")
    budget.add_argument("--cpu-seconds", type=float,
                        help="train for about this many CPU seconds instead (the calibration timed in CPU time)")
    ap.add_argument("--steps-per-epoch", type=int, default=1000)
    ap.add_argument("--save-interval", type=int, default=10, help="write a resume point every this many epochs")
    ap.add_argument("--out", required=True)
    ap.add_argument("--device", default="cpu:0")
    args = ap.parse_args()
    if args.steps is not None and (args.steps <= 0 or args.steps % args.steps_per_epoch):
        ap.error("--steps must be a positive multiple of --steps-per-epoch")
    for name in ("wall_seconds", "cpu_seconds"):
        value = getattr(args, name)
        if value is not None and not value > 0:
            ap.error(f"--{name.replace('_', '-')} must be > 0")

    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    t_start = time.time()
    dataset, obs = load_dataset(args.data)
    settings = run_settings(args)
    state = load_resume(settings, out)
    budget_s, clock = ((args.wall_seconds, time.time) if args.wall_seconds is not None
                       else (args.cpu_seconds, time.process_time))
    if state is not None:
        args.steps, calibration, start = state["steps"], state["calibration"], state["step"]
        print(f"[{args.algo} s{args.seed}] resuming at step {start}/{args.steps} ({out / state['model']})",
              flush=True)
    else:
        calibration, start = None, 0
        if budget_s is not None:
            args.steps, calibration = steps_for_budget(args, dataset, out, budget_s, clock)
            calibration["first_plan_steps"] = args.steps
            print(f"[{args.algo} s{args.seed}] {budget_s:.0f} s ({clock.__name__}) at "
                  f"{calibration['steps_per_s']:.1f} steps/s: {args.steps} steps planned", flush=True)
    d3rlpy.seed(args.seed)
    algo = make_algo(args.algo, args.steps, args.device)
    history = []
    earlier_wall = earlier_cpu = 0.0
    if state is not None:
        build_scalers_with_transition_picker(algo, dataset)
        algo.build_with_dataset(dataset)
        algo.load_model(str(out / state["model"]))
        algo.set_grad_step(start)
        history, earlier_wall, earlier_cpu = state["history"], state["train_wall_s"], state["train_cpu_s"]
        d3rlpy.seed(args.seed + start)  # a fresh sampler for the steps still to come

    t_fit, cpu_fit = time.time(), time.process_time()
    clock_fit, earlier_spent = (clock(), earlier_cpu if clock is time.process_time else earlier_wall)
    plan = args.steps
    fitter = algo.fitter(
        dataset,
        # A budget's plan moves with the measured throughput: room for ten times the first one.
        n_steps=(plan - start) if budget_s is None else 10 * plan,
        n_steps_per_epoch=args.steps_per_epoch,
        experiment_name="logs",
        with_timestamp=False,
        logger_adapter=d3rlpy.logging.FileAdapterFactory(root_dir=str(out)),
        show_progress=False,
        save_interval=10**9,  # the resume points below are the checkpoints
    )
    done = start
    for epoch, metrics in fitter:
        done = start + epoch * args.steps_per_epoch
        if budget_s is not None:
            used = clock() - clock_fit
            plan = replanned_steps(done, earlier_spent + used, budget_s, (done - start) / max(used, 1e-9),
                                   args.steps_per_epoch)
            for schedule in cosine_schedules(algo):
                schedule.T_max = plan
        el = earlier_wall + time.time() - t_fit
        history.append({"epoch": done // args.steps_per_epoch, "step": done, "elapsed_s": round(el, 1),
                        **{k: float(v) for k, v in metrics.items()}})
        losses = {k: round(float(v), 4) for k, v in metrics.items() if k.endswith("loss") or k in ("temp", "alpha")}
        print(f"[{args.algo} s{args.seed}] step {done}/{plan} {(done - start) / (time.time() - t_fit):.1f} "
              f"steps/s {losses}", flush=True)
        (out / "progress.json").write_text(json.dumps(history[-1]))
        if done >= plan:
            break
        if epoch % args.save_interval == 0:
            save_resume(algo, out, {
                **settings, "steps": plan, "calibration": calibration, "step": done, "history": history,
                "train_wall_s": el, "train_cpu_s": earlier_cpu + time.process_time() - cpu_fit,
            })
    args.steps = done
    train_wall = earlier_wall + time.time() - t_fit
    train_cpu = earlier_cpu + time.process_time() - cpu_fit

    algo.save(str(out / "model.d3"))
    meta = {"source": "d3rlpy", "algo": args.algo, "seed": args.seed, "steps": args.steps,
            "batch_size": BATCH_SIZE, "dataset": os.path.basename(args.data), "d3rlpy": d3rlpy.__version__}
    check = export_actor(algo, obs, out / "policy.npz", meta)

    final = {k: v for k, v in history[-1].items() if k not in ("epoch", "step", "elapsed_s")}
    record = {
        "algo": args.algo, "seed": args.seed, "data": args.data, "steps": args.steps,
        "batch_size": BATCH_SIZE, "steps_per_epoch": args.steps_per_epoch,
        "train_wall_s": round(train_wall, 1), "total_wall_s": round(time.time() - t_start, 1),
        "train_cpu_s": round(train_cpu, 1),
        "steps_per_s": round(args.steps / train_wall, 2),
        "final_epoch_metrics": final,
        "config": json.loads(algo.config.serialize()),
        "export_check": check,
        "versions": {"d3rlpy": d3rlpy.__version__, "torch": torch.__version__, "numpy": np.__version__,
                     "python": platform.python_version()},
        "threads": {"torch": torch.get_num_threads(), "OMP_NUM_THREADS": os.environ.get("OMP_NUM_THREADS")},
        # lmap's sgemm_ when the queue preloads it (scripts/sgemm_preload.sh): the kernels torch's products ran on.
        "ld_preload": preloaded_libraries(),
        "command": " ".join(sys.argv),
        "wall_budget_s": args.wall_seconds,
        "cpu_budget_s": args.cpu_seconds,
        "calibration": calibration,
        "resumed_from_step": start or None,
    }
    (out / "train.json").write_text(json.dumps(record, indent=2, sort_keys=True) + "\n")
    for finished in [out / RESUME, *out.glob("resume-*.d3")]:
        finished.unlink()
    print(json.dumps({k: record[k] for k in ("algo", "seed", "steps", "train_wall_s", "steps_per_s",
                                             "final_epoch_metrics", "export_check")}), flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
