"""The real daemon as a process, read through real Zenoh sessions on 127.0.0.1."""

from __future__ import annotations

import contextlib
import itertools
import os
import signal
import subprocess
import sys
from pathlib import Path

import pytest
import yaml

from robotd.messages import Health, Pose
from robotd.offline.replay import replay
from robotd.recording import load as read_recording
from tests.e2e.daemons import run_until_stopped
from tests.e2e.zenoh_helpers import Collector, free_port, loopback_config, open_session

pytestmark = pytest.mark.e2e


def write_config(path: Path, robot_id: str, zenoh_cfg: dict, **sections) -> Path:
    path.write_text(
        yaml.safe_dump(
            {
                "robot_id": robot_id,
                "encoder": {"driver": "none"},
                "zenoh": zenoh_cfg,
                "control": {"socket": None},
                **sections,
            }
        )
    )
    return path


def start_daemon(cfg: Path, rec: Path) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, "-m", "robotd.cli", "run", "--config", str(cfg), "--replay", str(rec)],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)  # fmt: skip


@contextlib.contextmanager
def daemon_and_subscriber(tmp_path: Path, robot_id: str, rec: Path):
    """A daemon replaying rec and a subscriber on robotd/<id>/**; the daemon is killed if a test leaves it."""
    port = free_port()
    cfg = write_config(tmp_path / "robotd.yaml", robot_id, loopback_config(listen=port))
    daemon = start_daemon(cfg, rec)
    try:
        with open_session(loopback_config(connect=port)) as session:
            yield daemon, Collector(session, f"robotd/{robot_id}/**")
    finally:
        if daemon.poll() is None:
            daemon.kill()


def test_daemon_publishes_the_replay_trajectory_and_stops_cleanly(short_drive, tmp_path):
    port = free_port()
    # The subscriber listens and the daemon connects: the link is up before the first frame.
    cfg = write_config(tmp_path / "robotd.yaml", "e2e", loopback_config(connect=port))
    with open_session(loopback_config(listen=port)) as session:
        col = Collector(session, "robotd/e2e/**")
        daemon = start_daemon(cfg, short_drive)
        finished = run_until_stopped(daemon, col, "e2e")
    assert finished, daemon.stderr.read()
    assert daemon.returncode == 0
    assert col.encodings == {"application/json"}
    poses = [Pose.model_validate(p) for p in col.samples["robotd/e2e/pose"]]
    health = [Health.model_validate(h) for h in col.samples["robotd/e2e/health"]]
    assert health[-1].state == "stopped" and health[-1].led_duty == 0.0
    # Every frame was published (the link came up first) and equals robotd replay's pose to within 1 mm.
    ref = replay(short_drive, tmp_path / "ref.tum")
    assert len(poses) == ref["frames"] - health[-1].frames_dropped
    from robotd.tum import read_tum

    est = read_tum(tmp_path / "ref.tum")
    by_t = {int(t): (x, y) for t, (x, y) in zip(est.t_ns, est.xy, strict=True)}
    worst = max(((p.x_m - by_t[p.t_ns][0]) ** 2 + (p.y_m - by_t[p.t_ns][1]) ** 2) ** 0.5 for p in poses)
    assert worst < 1e-3
    assert [p.seq for p in poses] == sorted(p.seq for p in poses)


def test_sigterm_stops_at_once_with_a_last_health(short_drive, tmp_path):
    # Played 20 times over, the replay would last about a minute: a daemon that stopped because of the signal
    # (not because the recording ended) has processed only part of it, and said why on its way out.
    port = free_port()
    cfg = write_config(tmp_path / "robotd.yaml", "term", loopback_config(listen=port), camera={"replay_loops": 20})
    daemon = start_daemon(cfg, short_drive)
    try:
        with open_session(loopback_config(connect=port)) as session:
            col = Collector(session, "robotd/term/**")
            assert col.wait_for(lambda s: len(s["robotd/term/pose"]) > 20, 60), daemon.stderr.read()
            daemon.send_signal(signal.SIGTERM)
            daemon.wait(timeout=10)
            col.wait_for(lambda s: any(h["state"] == "stopped" for h in s["robotd/term/health"]), 2)
    finally:
        if daemon.poll() is None:
            daemon.kill()
    assert daemon.returncode == 0
    last = Health.model_validate(col.samples["robotd/term/health"][-1])
    assert last.state == "stopped" and last.led_duty == 0.0
    frames_in_replay = 20 * len(read_recording(short_drive).t_ns)
    assert last.frames + last.frames_dropped < frames_in_replay / 2
    assert "shutting down: SIGTERM" in daemon.stderr.read()


def test_invalid_config_exits_78(tmp_path, short_drive):
    bad = tmp_path / "bad.yaml"
    bad.write_text("robot_id: ok\ncamera:\n  fps: -5\n")
    cmd = [sys.executable, "-m", "robotd.cli", "run", "--config", str(bad), "--replay", str(short_drive)]
    out = subprocess.run(cmd, capture_output=True, text=True, timeout=60)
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


def child_pids(pid: int) -> list[int]:
    out = []
    for entry in os.listdir("/proc"):
        if entry.isdigit():
            try:
                with open(f"/proc/{entry}/stat") as f:
                    fields = f.read().rsplit(")", 1)[1].split()
            except OSError:
                continue
            if int(fields[1]) == pid:
                out.append(int(entry))
    return out


def flow_worker_pid(daemon_pid: int) -> int | None:
    for child in child_pids(daemon_pid):
        with open(f"/proc/{child}/cmdline", "rb") as f:
            if b"spawn_main" in f.read():  # not the resource tracker, which is a child too
                return child
    return None


def test_a_killed_worker_is_restarted_and_the_pose_goes_on(circle_drive, tmp_path):
    with daemon_and_subscriber(tmp_path, "crash", circle_drive) as (daemon, col):
        assert col.wait_for(lambda s: len(s["robotd/crash/pose"]) > 100, 60), daemon.stderr.read()
        worker = flow_worker_pid(daemon.pid)
        assert worker is not None
        before = len(col.samples["robotd/crash/pose"])
        os.kill(worker, signal.SIGKILL)
        restarted = col.wait_for(
            lambda s: (
                any(h["worker_restarts"] >= 1 for h in s["robotd/crash/health"])
                and len(s["robotd/crash/pose"]) > before + 100
            ),
            30,
        )
        daemon.send_signal(signal.SIGTERM)
        daemon.wait(timeout=10)
    assert restarted
    poses = [Pose.model_validate(p) for p in col.samples["robotd/crash/pose"]]
    # No jump across the restart larger than the robot can move in the gap (0.2 m/s here, well under 1 s).
    steps = [((b.x_m - a.x_m) ** 2 + (b.y_m - a.y_m) ** 2) ** 0.5 for a, b in itertools.pairwise(poses)]
    gaps = [(b.t_ns - a.t_ns) / 1e9 for a, b in itertools.pairwise(poses)]
    assert all(d <= 0.5 * g + 0.002 for d, g in zip(steps, gaps, strict=True))
    print(f"largest gap between published poses across the worker restart: {max(gaps):.3f} s")
    assert daemon.returncode == 0


def test_daemon_tells_systemd_ready_and_feeds_the_watchdog(short_drive, tmp_path, notify_socket):
    path, server = notify_socket
    server.settimeout(60)
    cfg = write_config(tmp_path / "robotd.yaml", "sd", loopback_config())
    env = {**os.environ, "NOTIFY_SOCKET": path, "WATCHDOG_USEC": "400000"}
    daemon = subprocess.Popen([sys.executable, "-m", "robotd.cli", "run", "--config", str(cfg), "--replay",
                               str(short_drive)], env=env, stderr=subprocess.PIPE, text=True)  # fmt: skip
    messages = []
    try:
        while "READY=1" not in messages or messages.count("WATCHDOG=1") < 3:
            messages.append(server.recv(256).decode())
        daemon.send_signal(signal.SIGTERM)
        daemon.wait(timeout=10)
        server.settimeout(2)
        with contextlib.suppress(TimeoutError):
            while True:
                messages.append(server.recv(256).decode())
    finally:
        if daemon.poll() is None:
            daemon.kill()
    assert messages.count("READY=1") == 1 and "STOPPING=1" in messages
    assert messages.index("STOPPING=1") > messages.index("READY=1")


def test_publishing_resumes_when_a_subscriber_comes_back(circle_drive, tmp_path):
    port = free_port()
    cfg = write_config(tmp_path / "robotd.yaml", "peers", loopback_config(listen=port))
    daemon = start_daemon(cfg, circle_drive)
    try:
        with open_session(loopback_config(connect=port)) as session:
            first = Collector(session, "robotd/peers/pose")
            assert first.wait_for(lambda s: len(s["robotd/peers/pose"]) > 50, 60), daemon.stderr.read()
        assert daemon.poll() is None  # the peer went away; the daemon did not mind
        with open_session(loopback_config(connect=port)) as session:
            second = Collector(session, "robotd/peers/pose")
            assert second.wait_for(lambda s: len(s["robotd/peers/pose"]) > 50, 30)
        later = [p["seq"] for p in second.samples["robotd/peers/pose"]]
        assert min(later) > max(p["seq"] for p in first.samples["robotd/peers/pose"])
        daemon.send_signal(signal.SIGTERM)
        assert daemon.wait(timeout=10) == 0
    finally:
        if daemon.poll() is None:
            daemon.kill()
