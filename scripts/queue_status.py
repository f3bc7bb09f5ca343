"""Where the background queues of the quality table stand (issue #19), from the files they write: the jobs
running now, each SAC run's last checkpoint, each lmap seed's training phase and evaluation, the baseline runs
in flight, and each table worker's last step. Reads only:

    python scripts/queue_status.py [--root .] [--recent-minutes 30]
"""

from __future__ import annotations

import argparse
import json
import subprocess
import time
from pathlib import Path

JOBS = ("lmap-train", "train_d3rlpy.py", "train-sac", "eval_lmap.py", "lmap_client.collect build", "frontier.py")


def last_json_line(path: Path) -> dict | None:
    lines = path.read_text().splitlines() if path.exists() else []
    return json.loads(lines[-1]) if lines else None


def running_jobs() -> list[str]:
    out = subprocess.run(["ps", "-eo", "ni,etime,args"], capture_output=True, text=True, check=True).stdout
    rows = []
    for line in out.splitlines()[1:]:
        ni, etime, args = line.split(None, 2)
        if any(job in args for job in JOBS) and "queue_status" not in args:
            rows.append(f"  nice {ni:>3}  {etime:>11}  {args[:150]}")
    return rows


def sac_runs(runs: Path) -> list[str]:
    rows = []
    for progress in sorted(runs.glob("sac-*/progress.jsonl")):
        lines = [json.loads(line) for line in progress.read_text().splitlines()]
        if not lines:
            continue
        last = lines[-1]
        rate = ""
        if len(lines) >= 2 and lines[-1]["wall_s"] > lines[-2]["wall_s"]:  # wall_s restarts when a run resumes
            rate = f", {(last['step'] - lines[-2]['step']) / (last['wall_s'] - lines[-2]['wall_s']):.0f} steps/s lately"
        age = (time.time() - progress.stat().st_mtime) / 60
        rows.append(f"  {progress.parent.name:<28} step {last['step']:>7}  sampled {last['sto_mean']:7.1f}  "
                    f"(written {age:.0f} min ago{rate})")
    return rows


def lmap_seeds(runs: Path) -> list[str]:
    rows = []
    for ck in sorted(p for p in runs.glob("lmap/*") if p.is_dir()):
        # The manifest is written once the VQ-VAE is trained and again with the prior; metrics.jsonl as they train.
        m = json.loads((ck / "manifest.json").read_text()) if (ck / "manifest.json").exists() else {}
        last = last_json_line(ck / "metrics.jsonl")
        if m.get("prior"):
            phase = f"trained ({m['vqvae']['cpu_seconds'] + m['prior']['cpu_seconds']:.0f} CPU s)"
        elif last is None:
            ds, _, seed = ck.name.rpartition("-s")
            committed = runs.parent / "models/evaluations" / ds / f"lmap-s{seed}-defaults.eval.json"
            phase = "committed (models/evaluations), not trained here" if committed.exists() else "not started"
        else:
            phase = f"training {last.get('phase', 'vqvae')} at step {last.get('step', 0)}"
        ev = runs / "eval" / ck.name
        done = [row for row in ("defaults", "official", "nosearch") if (ev / row / "results.json").exists()]
        rows.append(f"  {ck.name:<36} {phase}; evaluated: {', '.join(done) or 'no'}")
    return rows


def baselines_in_flight(runs: Path, recent_s: float) -> list[str]:
    rows = []
    for progress in sorted(runs.glob("baselines/*/*/progress.json")):
        if time.time() - progress.stat().st_mtime > recent_s:
            continue
        p = json.loads(progress.read_text())
        rows.append(f"  {progress.parent.parent.name}/{progress.parent.name}: epoch {p['epoch']}, step {p['step']}, "
                    f"{p['elapsed_s']:.0f} s")
    return rows


def worker_logs(logs: Path) -> list[str]:
    rows = []
    for log in sorted(logs.glob("table-*.log")):
        lines = log.read_text(errors="replace").splitlines()
        stamped = [line for line in lines if line[:2].isdigit() and line[2:3] == ":"]  # "HH:MM:SS what"
        if stamped:
            rows.append(f"  {log.name}: {stamped[-1][:160]}")
    return rows


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--root", type=Path, default=Path("."), help="the repository root")
    ap.add_argument("--recent-minutes", type=float, default=30, help="a baseline run written within this is in flight")
    args = ap.parse_args()
    runs = args.root / "runs"
    sections = [("jobs running", running_jobs()), ("SAC runs", sac_runs(runs)), ("lmap seeds", lmap_seeds(runs)),
                ("baseline runs in flight", baselines_in_flight(runs, args.recent_minutes * 60)),
                ("table workers' last steps", worker_logs(runs / "logs"))]
    for title, rows in sections:
        print(f"{title}:")
        print("\n".join(rows) if rows else "  none")


if __name__ == "__main__":
    main()
