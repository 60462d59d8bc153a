"""Pool workers end with their parent: a parent killed with SIGKILL leaves no worker running."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
pytestmark = pytest.mark.skipif(not Path("/proc/self/status").exists(), reason="reads /proc")

PARENT = """
import os, sys, time
from concurrent.futures import ProcessPoolExecutor
from multiprocessing import get_context
from cell.app.workers import exit_with_parent

def pid():
    return os.getpid()

def long_task():
    time.sleep(60)

if __name__ == "__main__":
    init = exit_with_parent if sys.argv[1] == "watch" else None
    with ProcessPoolExecutor(max_workers=1, mp_context=get_context(sys.argv[2]), initializer=init) as ex:
        print(ex.submit(pid).result(), flush=True)
        ex.submit(long_task)
        time.sleep(60)
"""


def _alive(pid: int) -> bool:
    try:
        state = Path(f"/proc/{pid}/status").read_text()
    except FileNotFoundError:
        return False
    return "\nState:\tZ" not in state  # a zombie has exited; only its parent's reaping is left


def _worker_after_parent_killed(tmp_path: Path, mode: str, context: str, wait_s: float) -> bool:
    script = tmp_path / "parent.py"
    script.write_text(PARENT)
    env = {**os.environ, "PYTHONPATH": str(REPO)}
    parent = subprocess.Popen(
        [sys.executable, str(script), mode, context], stdout=subprocess.PIPE, text=True, env=env
    )
    try:
        worker = int(parent.stdout.readline())
        assert _alive(worker)
        parent.send_signal(signal.SIGKILL)
        parent.wait(10)
        deadline = time.monotonic() + wait_s
        while _alive(worker) and time.monotonic() < deadline:
            time.sleep(0.1)
        alive = _alive(worker)
    finally:
        parent.kill()
    if alive:
        os.kill(worker, signal.SIGKILL)
    return alive


@pytest.mark.parametrize("context", ["fork", "spawn"])
def test_worker_ends_when_its_parent_is_killed(tmp_path: Path, context: str):
    assert not _worker_after_parent_killed(tmp_path, "watch", context, wait_s=15.0)


def test_without_the_watch_the_worker_is_orphaned(tmp_path: Path):
    """The problem the watch solves is real: the same pool without it leaves its worker running."""
    assert _worker_after_parent_killed(tmp_path, "none", "fork", wait_s=2.0)
