"""The lmap demo: the server with the shipped default model, a few stochastic-Hopper episodes from
the Python client, the score and the latency, then a clean stop.

Run by `make demo` (which sets up and builds first); `python scripts/demo.py --help` for options.
"""

from __future__ import annotations

import argparse
import os
import signal
import socket
import subprocess
import sys
import tempfile
import time
import urllib.request
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def wait_ready(client, server: subprocess.Popen, log: Path, timeout_s: float) -> dict:
    from lmap_client.errors import LmapError

    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if server.poll() is not None:
            sys.exit(f"demo: the server exited with {server.returncode}; its log:\n{log.read_text()}")
        try:
            return client.get_model_info()
        except LmapError:
            time.sleep(0.25)
    sys.exit(f"demo: the server was not ready after {timeout_s:.0f} s; its log:\n{log.read_text()}")


def stop(server: subprocess.Popen, timeout_s: float = 30) -> int:
    """SIGTERM (the server drains and exits 0), then SIGKILL if it has not exited in time; its exit code."""
    server.send_signal(signal.SIGTERM)
    try:
        return server.wait(timeout=timeout_s)
    except subprocess.TimeoutExpired:
        server.kill()
        return server.wait()


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--checkpoint", default=str(ROOT / "models/zoo/hopper-mod"), help="checkpoint directory")
    parser.add_argument("--server-bin", default=str(ROOT / "target/release/lmap-server"))
    parser.add_argument("--env", default="lmap/HopperModNoise-v0")
    parser.add_argument("--episodes", type=int, default=3)
    parser.add_argument("--workers", type=int, default=2, help="episodes run concurrently (batched by the server)")
    parser.add_argument("--budget-ms", type=int, default=100, help="time budget of each decision")
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()

    from lmap_client.client import PlannerClient
    from lmap_client.farm import FarmConfig, evaluate, format_summary

    if not Path(args.server_bin).exists():
        sys.exit(f"demo: {args.server_bin} is missing; build it with `cargo build --release -p lmap-server`")
    port, metrics_port = free_port(), free_port()
    address = f"127.0.0.1:{port}"
    log = Path(tempfile.mkdtemp(prefix="lmap-demo-")) / "server.log"
    cmd = [args.server_bin, "--checkpoint", args.checkpoint, "--listen", address,
           "--metrics-listen", f"127.0.0.1:{metrics_port}"]
    print(f"demo: starting {' '.join(cmd)}")
    with open(log, "w") as out:
        server = subprocess.Popen(cmd, stdout=out, stderr=subprocess.STDOUT, env={**os.environ, "RUST_BACKTRACE": "0"})
    try:
        client = PlannerClient(address)
        info = wait_ready(client, server, log, timeout_s=120)
        print(f"demo: serving {info.model_name or args.checkpoint} for {info.env_id} "
              f"(obs {info.obs_dim}, act {info.act_dim}, macro {info.macro_len}, {info.precision}, "
              f"digest {info.model_digest[:19]}…)")
        if info.precision_reason:
            print(f"demo: precision {info.precision}: {info.precision_reason}")
        print(f"demo: {args.episodes} episodes of {args.env}, {args.workers} at a time, budget {args.budget_ms} ms "
              "per decision, polling control (the first action of each planned macro)")
        cfg = FarmConfig(env_id=args.env, policy="lmap", episodes=args.episodes, workers=args.workers,
                         seed=args.seed, servers=[address], budget_ms=args.budget_ms)
        result = evaluate(cfg)
        print()
        print(format_summary(result.summary))
        for row in result.rows:
            if row["error"]:
                print(f"  episode {row['episode']} failed: {row['error']}")
        metrics_url = f"http://127.0.0.1:{metrics_port}/metrics"
        page = urllib.request.urlopen(metrics_url, timeout=5).read().decode()
        acts = [line for line in page.splitlines() if line.startswith("lmap_act_duration_seconds_count")]
        first = acts[0] if acts else "no Act yet"
        print(f"\ndemo: metrics page {metrics_url} ({len(page.splitlines())} lines; {first})")
    finally:
        code = stop(server)
        print(f"demo: server stopped (exit code {code}); log at {log}")
    if code != 0:
        sys.exit(code)


if __name__ == "__main__":
    main()
