"""Waiting on a real `robotd run` process in the end-to-end tests."""

from __future__ import annotations

import subprocess
import time
from pathlib import Path

from tests.e2e.zenoh_helpers import Collector


def run_until_stopped(daemon: subprocess.Popen, col: Collector, robot_id: str, timeout_s: float = 120) -> bool:
    """Waits for the daemon's last health (state "stopped") on col and for its exit, killing it if it hangs;
    whether that last health came."""
    key = f"robotd/{robot_id}/health"
    try:
        finished = col.wait_for(lambda s: any(h["state"] == "stopped" for h in s[key]), timeout_s)
        daemon.wait(timeout=30)
    finally:
        if daemon.poll() is None:
            daemon.kill()
    return finished


def wait_for_control_socket(daemon: subprocess.Popen, sock: Path, timeout_s: float = 60) -> None:
    """Until the daemon has made its control socket; fails with its stderr if it exited first."""
    deadline = time.monotonic() + timeout_s
    while not sock.exists() and time.monotonic() < deadline and daemon.poll() is None:
        time.sleep(0.05)
    assert sock.exists(), daemon.stderr.read() if daemon.poll() is not None else "no control socket"
