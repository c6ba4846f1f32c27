"""The real daemon as a process, read through real Zenoh sessions on 127.0.0.1."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import yaml

from robotd.messages import Health, Pose
from robotd.replay import replay
from tests.e2e.zenoh_helpers import Collector, free_port, loopback_config, open_session

pytestmark = pytest.mark.e2e


def write_config(path: Path, robot_id: str, zenoh_cfg: dict) -> Path:
    path.write_text(yaml.safe_dump({"robot_id": robot_id, "encoder": {"driver": "none"}, "zenoh": zenoh_cfg}))
    return path


def start_daemon(cfg: Path, rec: Path) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, "-m", "robotd.cli", "run", "--config", str(cfg), "--replay", str(rec)],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)  # fmt: skip


def test_daemon_publishes_the_replay_trajectory_and_stops_cleanly(short_drive, tmp_path):
    port = free_port()
    cfg = write_config(tmp_path / "robotd.yaml", "e2e", loopback_config(listen=port))
    daemon = start_daemon(cfg, short_drive)
    try:
        with open_session(loopback_config(connect=port)) as session:
            col = Collector(session, "robotd/e2e/**")
            finished = col.wait_for(lambda s: any(h["state"] == "stopped" for h in s["robotd/e2e/health"]), 120)
            daemon.wait(timeout=30)
    finally:
        if daemon.poll() is None:
            daemon.kill()
    assert finished, daemon.stderr.read()
    assert daemon.returncode == 0
    assert col.encodings == {"application/json"}
    poses = [Pose.model_validate(p) for p in col.samples["robotd/e2e/pose"]]
    health = [Health.model_validate(h) for h in col.samples["robotd/e2e/health"]]
    assert health[-1].state == "stopped" and health[-1].led_duty == 0.0
    # The subscriber may join after the first frames; everything after that must equal robotd replay's poses.
    ref = replay(short_drive, tmp_path / "ref.tum")
    assert ref["frames"] - len(poses) < 60
    from robotd.tum import read_tum

    est = read_tum(tmp_path / "ref.tum")
    by_t = {int(t): (x, y) for t, (x, y) in zip(est.t_ns, est.xy, strict=True)}
    worst = max(((p.x_m - by_t[p.t_ns][0]) ** 2 + (p.y_m - by_t[p.t_ns][1]) ** 2) ** 0.5 for p in poses)
    assert worst < 1e-3
    assert [p.seq for p in poses] == sorted(p.seq for p in poses)


def test_sigterm_stops_within_two_seconds_with_a_last_health(short_drive, tmp_path):
    port = free_port()
    cfg = write_config(tmp_path / "robotd.yaml", "term", loopback_config(listen=port))
    daemon = start_daemon(cfg, short_drive)
    try:
        with open_session(loopback_config(connect=port)) as session:
            col = Collector(session, "robotd/term/**")
            assert col.wait_for(lambda s: len(s["robotd/term/pose"]) > 20, 60), daemon.stderr.read()
            t0 = time.monotonic()
            daemon.send_signal(signal.SIGTERM)
            daemon.wait(timeout=10)
            elapsed = time.monotonic() - t0
            col.wait_for(lambda s: any(h["state"] == "stopped" for h in s["robotd/term/health"]), 2)
    finally:
        if daemon.poll() is None:
            daemon.kill()
    assert daemon.returncode == 0
    assert elapsed < 2.0
    last = Health.model_validate(col.samples["robotd/term/health"][-1])
    assert last.state == "stopped" and last.led_duty == 0.0


def test_invalid_config_exits_78(tmp_path, short_drive):
    bad = tmp_path / "bad.yaml"
    bad.write_text("robot_id: ok\ncamera:\n  fps: -5\n")
    out = subprocess.run([sys.executable, "-m", "robotd.cli", "run", "--config", str(bad), "--replay", str(short_drive)],
                         capture_output=True, text=True, timeout=60)  # fmt: skip
    assert out.returncode == 78
    assert "camera.fps" in out.stderr and "Traceback" not in out.stderr


def test_fleet_two_daemons_through_a_router(short_drive, tmp_path):
    port = free_port()
    router = open_session(loopback_config(mode="router", listen=port))
    daemons = []
    try:
        with open_session(loopback_config(mode="client", connect=port)) as session:
            col = Collector(session, "robotd/*/pose")
            for rid in ("alpha", "beta"):
                cfg = write_config(tmp_path / f"{rid}.yaml", rid, loopback_config(mode="client", connect=port))
                daemons.append(start_daemon(cfg, short_drive))
            both = col.wait_for(lambda s: len(s["robotd/alpha/pose"]) > 10 and len(s["robotd/beta/pose"]) > 10, 90)
            for d in daemons:
                d.send_signal(signal.SIGTERM)
            for d in daemons:
                d.wait(timeout=10)
    finally:
        for d in daemons:
            if d.poll() is None:
                d.kill()
        router.close()
    assert both, [d.stderr.read() for d in daemons]
    assert all(d.returncode == 0 for d in daemons)
