"""tools/ci_under_load.sh, the proof that the suite passes on a busy machine, in its short form: bridge
flights beside the script's CPU hog (the whole suite beside it is a run of minutes, made by hand)."""

from __future__ import annotations

import os
import re
import signal
import subprocess
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
SCRIPT = REPO / "tools" / "ci_under_load.sh"


def run_script(*args: str, timeout_s: float) -> tuple[subprocess.CompletedProcess, list[int]]:
    """The script's result and its hogs' pids; on a timeout its whole process group is ended (the trap
    kills the hogs, pytest gets the signal too)."""
    proc = subprocess.Popen([str(SCRIPT), *args], cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                            text=True, start_new_session=True)
    try:
        out, _ = proc.communicate(timeout=timeout_s)
    except subprocess.TimeoutExpired:
        os.killpg(proc.pid, signal.SIGTERM)
        out, _ = proc.communicate()
        raise AssertionError(f"{SCRIPT.name} {' '.join(args)} ran past {timeout_s} s:\n{out[-4000:]}") from None
    pids = re.search(r"\(pids ([\d ]+)\)", out)
    return subprocess.CompletedProcess(proc.args, proc.returncode, out), [int(p) for p in pids.group(1).split()]


def gone(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return True
    return False


def test_bridge_flights_pass_beside_the_cpu_hog():
    """Fault recovery (loss, delay, garbage, a silent vehicle) and a failing policy, two hogs per core."""
    result, hogs = run_script("tests/test_bridge.py", "-k", "faults_hold or dead_or_nan", timeout_s=300)
    last = result.stdout.strip().splitlines()[-1]
    assert result.returncode == 0, result.stdout[-4000:]
    assert re.search(r"exit status 0 \(2 passed, \d+ deselected in .*\) in \d+:\d\d wall beside", last), last
    assert len(hogs) >= len(os.sched_getaffinity(0)) and all(map(gone, hogs))


def test_the_script_exits_with_pytests_status_and_leaves_no_hog():
    result, hogs = run_script("--hogs", "1", "tests/test_load.py", "-k", "no_test_is_called_this", timeout_s=120)
    assert result.returncode == 5, result.stdout[-2000:]  # pytest: no test selected
    assert "exit status 5" in result.stdout.strip().splitlines()[-1]
    assert len(hogs) == 1 and gone(hogs[0])
