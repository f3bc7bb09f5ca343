"""scripts/lowest_priority.sh, which every queue script sources first: the queue runs at the lowest priority in a
session of its own, and the shell that started it keeps its priority (with autogroups, lowering the caller's session
would lower everything the caller starts afterwards, evaluations whose budgets are wall-clock included)."""

from __future__ import annotations

import os
import signal
import subprocess
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
AUTOGROUP = Path("/proc/self/autogroup")


def queue_script(tmp_path: Path, body: str) -> Path:
    script = tmp_path / "queue.sh"
    script.write_text(f'set -euo pipefail\n. "{ROOT}/scripts/lowest_priority.sh"\n{body}\n')
    return script


def report_line() -> str:
    """What a queue prints of itself: its pid, its session, its nice value and its autogroup line."""
    return ('echo "$$ $(ps -o sid= -p $$ | tr -d \' \') $(ps -o ni= -p $$ | tr -d \' \') '
            '$(cat /proc/self/autogroup 2>/dev/null || echo none)"')


def caller(command: str) -> subprocess.CompletedProcess:
    """Runs `command` from a bash that is not a session leader, as a terminal's or an agent's shell is, and prints
    that caller's own autogroup line after it."""
    wrapper = f"{command}; status=$?; echo caller $(cat /proc/self/autogroup 2>/dev/null || echo none); exit $status"
    # The wrapper leads a new session (so that the test leaves pytest's alone); the command's bash is a member.
    return subprocess.run(["bash", "-c", wrapper], capture_output=True, text=True, start_new_session=True, timeout=60)


def test_a_queue_moves_to_its_own_session_at_the_lowest_priority_and_leaves_its_caller_alone(tmp_path: Path) -> None:
    script = queue_script(tmp_path, report_line() + f"\nbash {tmp_path / 'inner.sh'}")
    # A queue that a queue starts stays in the outer queue's session.
    (tmp_path / "inner.sh").write_text(f'set -euo pipefail\n. "{ROOT}/scripts/lowest_priority.sh"\n{report_line()}\n')
    done = caller(f"bash {script}")
    assert done.returncode == 0, done.stderr
    outer, inner, last = done.stdout.strip().splitlines()
    pid, sid, nice, *group = outer.split()
    assert pid == sid, "the queue leads a session of its own"
    assert nice == "19"
    inner_pid, inner_sid, inner_nice, *_ = inner.split()
    assert inner_sid == sid and inner_pid != pid and inner_nice == "19"
    if AUTOGROUP.exists():
        assert group[-2:] == ["nice", "19"], outer
        assert last.split()[-2:] == ["nice", "0"], f"the caller's autogroup was lowered: {last}"


def test_the_queue_exit_status_reaches_its_caller(tmp_path: Path) -> None:
    done = caller(f"bash {queue_script(tmp_path, 'exit 3')}")
    assert done.returncode == 3


def test_stopping_the_caller_stops_the_queue(tmp_path: Path) -> None:
    marker = tmp_path / "started"
    script = queue_script(tmp_path, f"touch {marker}\nsleep 300")
    # The outer bash leads a session; the script's bash (the caller's side) moves the queue to a session of its own
    # and relays a TERM to it.
    proc = subprocess.Popen(["bash", "-c", f"bash {script}; true"], start_new_session=True)
    try:
        deadline = time.monotonic() + 30
        while not marker.exists():
            assert time.monotonic() < deadline, "the queue did not start"
            time.sleep(0.05)
        pids = [int(p) for p in subprocess.run(["pgrep", "-f", f"bash {script}$"], capture_output=True,
                                               text=True).stdout.split()]
        queue = [p for p in pids if os.getsid(p) == p]
        relay = [p for p in pids if os.getsid(p) == proc.pid]
        assert len(queue) == 1 and len(relay) == 1, (pids, proc.pid)
        os.kill(relay[0], signal.SIGTERM)
        proc.wait(timeout=30)
        deadline = time.monotonic() + 30
        while subprocess.run(["pgrep", "-s", str(queue[0])], capture_output=True).returncode == 0:
            assert time.monotonic() < deadline, "the queue's session outlived its caller"
            time.sleep(0.05)
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
