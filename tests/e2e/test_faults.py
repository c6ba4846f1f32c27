"""The daemon under faults, as a real process read through real Zenoh sessions on 127.0.0.1 (scouting off):
a camera that stalls or goes away (the fake driver's drills), and an encoder line full of garbage that vanishes
and comes back (a pty)."""

from __future__ import annotations

import contextlib
import json
import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest
import yaml

from robotd.hardware.encoder import format_line
from tests.e2e.zenoh_helpers import free_port, loopback_config, open_session

pytestmark = pytest.mark.e2e


class Watcher:
    """Every pose and health of one robot, with the time each arrived here."""

    def __init__(self, session, robot_id: str) -> None:
        self.health: list[tuple[float, dict]] = []
        self.poses: list[tuple[float, dict]] = []
        self._cond = threading.Condition()
        self._subs = [session.declare_subscriber(f"robotd/{robot_id}/{t}", self._on) for t in ("pose", "health")]

    def _on(self, sample) -> None:
        msg = (time.monotonic(), json.loads(sample.payload.to_bytes()))
        with self._cond:
            (self.poses if str(sample.key_expr).endswith("/pose") else self.health).append(msg)
            self._cond.notify_all()

    def wait_for(self, predicate, timeout: float) -> bool:
        with self._cond:
            return self._cond.wait_for(predicate, timeout)

    def states(self) -> list[str]:
        return [h["state"] for _, h in self.health]

    def first(self, state: str, reason: str) -> int | None:
        return next((i for i, (_, h) in enumerate(self.health) if h["state"] == state and reason in h["reason"]), None)


def run_daemon(tmp_path: Path, cfg: dict, rec: Path | None = None):
    port = free_port()
    cfg = {"robot_id": "f", "control": {"socket": None}, "zenoh": loopback_config(connect=port), **cfg}
    path = tmp_path / "robotd.yaml"
    path.write_text(yaml.safe_dump(cfg))
    session = open_session(loopback_config(listen=port))
    watcher = Watcher(session, "f")
    cmd = [sys.executable, "-m", "robotd.cli", "run", "--config", str(path)] + (["--replay", str(rec)] if rec else [])
    daemon = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    return daemon, session, watcher


def stop(daemon, session) -> None:
    if daemon.poll() is None:
        daemon.send_signal(signal.SIGTERM)
        try:
            daemon.wait(timeout=20)
        except subprocess.TimeoutExpired:
            daemon.kill()
    session.close()


def test_a_camera_stall_degrades_health_restarts_capture_and_recovers(short_drive, tmp_path):
    stall = {"at_s": 1.0, "kind": "stall", "duration_s": 2.0}
    cfg = {"encoder": {"driver": "none"}, "camera": {"faults": [stall]}}
    daemon, session, w = run_daemon(tmp_path, cfg, short_drive)
    try:
        assert w.wait_for(lambda: w.first("degraded", "no frame") is not None, 60), daemon.stderr
        assert w.wait_for(lambda: "ok" in w.states()[w.first("degraded", "no frame"):], 30)
        n = len(w.poses)
        assert w.wait_for(lambda: len(w.poses) > n + 50, 30)  # poses flow again
    finally:
        stop(daemon, session)
    i = w.first("degraded", "no frame")
    t_degraded = w.health[i][0]
    # The last pose before the stall and the first after it: the gap is the stall, and health spoke inside it.
    before = max(t for t, _ in w.poses if t < t_degraded)
    after = min(t for t, _ in w.poses if t > t_degraded)
    assert before < t_degraded < after
    later = [h for _, h in w.health[i:] if h["state"] == "ok"]
    assert later and later[0]["camera_restarts"] >= 1
    seqs = [p["seq"] for _, p in w.poses]
    assert seqs == sorted(seqs)  # one sequence across the restart
    print(f"degraded {t_degraded - before:.3f} s after the last frame before the stall")


def test_a_camera_that_goes_away_is_retried_while_the_daemon_keeps_answering(short_drive, tmp_path):
    faults = [{"at_s": 0.0, "kind": "fail", "duration_s": 1.2}, {"at_s": 2.5, "kind": "fail", "duration_s": 1.5}]
    daemon, session, w = run_daemon(tmp_path, {"encoder": {"driver": "none"}, "camera": {"faults": faults}},
                                    short_drive)  # fmt: skip
    try:
        # Will not open at first: health says failed before any frame, then the retry gets it.
        assert w.wait_for(lambda: w.health and w.poses, 60), daemon.stderr
        first_failed = w.first("failed", "camera")
        assert first_failed is not None and not any(t < w.health[first_failed][0] for t, _ in w.poses)
        # Goes away mid-run: failed again; the status query is answered all the while.
        assert w.wait_for(lambda: any(h["state"] == "failed" and t > w.poses[0][0] for t, h in w.health)
                          and w.states()[-1] == "failed", 30)  # fmt: skip
        replies = list(session.get("robotd/f/status", timeout=5.0))
        status = json.loads(replies[0].ok.payload.to_bytes())
        assert status["health"]["state"] == "failed" and "camera" in status["health"]["reason"]
        n = len(w.poses)
        assert w.wait_for(lambda: w.states()[-1] == "ok" and len(w.poses) > n + 50, 30)
    finally:
        stop(daemon, session)
    assert w.health[-1][1]["camera_restarts"] >= 2
    assert daemon.returncode == 0


def test_encoder_garbage_is_counted_the_port_comes_back_and_the_estimate_goes_on(short_drive, tmp_path):
    link = tmp_path / "ttyACE"
    master, slave = os.openpty()
    os.symlink(os.ttyname(slave), link)
    cfg = {"camera": {"driver": "replay", "recording": str(short_drive), "replay_loops": 8},
           "illuminator": {"mock": True}, "encoder": {"driver": "serial", "port": str(link)}}  # fmt: skip
    daemon, session, w = run_daemon(tmp_path, cfg)
    stop_writing = threading.Event()
    ports = {"master": master, "slave": slave}

    def writer() -> None:  # a microcontroller that sends good lines with garbage in between
        seq = 0
        while not stop_writing.is_set():
            m = ports["master"]
            if m is not None:
                lines = [format_line(seq, (seq // 3) % 128)]
                if seq % 10 == 0:
                    lines.append(b"$ACE,1,2*00\r\n")  # bad checksum
                if seq % 15 == 0:
                    lines.append(b"\x00\xfe\xff noise\r\n")
                if seq % 25 == 0:
                    lines.append(format_line(seq + 1, 255))  # the microcontroller read an invalid code
                    seq += 1
                for line in lines:
                    try:
                        os.write(m, line)
                    except OSError:
                        break
                seq += 1
            time.sleep(0.005)

    t = threading.Thread(target=writer, daemon=True)
    t.start()
    try:
        assert w.wait_for(lambda: any(h["encoder_bad_lines"] > 5 and h["state"] == "ok" for _, h in w.health), 60), \
            daemon.stderr  # fmt: skip
        # The port vanishes (USB unplugged).
        ports["master"] = None
        os.close(master)
        os.close(slave)
        link.unlink()
        assert w.wait_for(lambda: "encoder" in w.health[-1][1]["reason"], 20)
        n = len(w.poses)
        assert w.wait_for(lambda: len(w.poses) > n + 30, 20)  # the flow goes on alone
        assert all(p["source"] == "flow" for _, p in w.poses[n + 10 : n + 30])
        # ... and comes back, as a new device behind the same name.
        master, slave = os.openpty()
        os.symlink(os.ttyname(slave), link)
        ports["master"], ports["slave"] = master, slave
        assert w.wait_for(lambda: w.health[-1][1]["encoder_reconnects"] >= 1 and w.health[-1][1]["state"] == "ok"
                          and w.health[-1][1]["reason"] == "", 20), w.health[-3:]  # fmt: skip
        # Readings arrive again (this fake wheel does not follow the replayed floor, so fusion calls it a slip
        # and the source stays "flow"; the fused e2e tests use a consistent wheel).
        got = w.health[-1][1]["encoder_samples"]
        assert w.wait_for(lambda: w.health[-1][1]["encoder_samples"] > got + 100, 20)
    finally:
        stop_writing.set()
        stop(daemon, session)
        for fd in (ports["master"], ports["slave"]):
            if fd is not None:
                with contextlib.suppress(OSError):
                    os.close(fd)
    last = w.health[-1][1]
    assert last["encoder_invalid"] >= last["encoder_bad_lines"] > 5
    assert daemon.returncode == 0, daemon.stderr.read()


def test_publishing_resumes_when_the_router_goes_away_and_comes_back(short_drive, tmp_path):
    port = free_port()
    router = open_session(loopback_config(mode="router", listen=port))
    cfg = {"robot_id": "f", "encoder": {"driver": "replay"}, "control": {"socket": None},
           "camera": {"replay_loops": 10}, "zenoh": loopback_config(mode="client", connect=port)}  # fmt: skip
    path = tmp_path / "robotd.yaml"
    path.write_text(yaml.safe_dump(cfg))
    listener = open_session(loopback_config(mode="client", connect=port))
    w = Watcher(listener, "f")
    cmd = [sys.executable, "-m", "robotd.cli", "run", "--config", str(path), "--replay", str(short_drive)]
    daemon = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        assert w.wait_for(lambda: len(w.poses) > 100, 60), daemon.stderr
        router.close()  # the fleet's router goes away...
        time.sleep(1.0)  # ...for a second: the outage itself, not a wait for something to happen
        gone = len(w.poses)
        router = open_session(loopback_config(mode="router", listen=port))  # ...and comes back
        assert w.wait_for(lambda: len(w.poses) > gone + 200, 30)
        assert daemon.poll() is None  # the daemon was never restarted
    finally:
        stop(daemon, listener)
        router.close()
    seqs = [p["seq"] for _, p in w.poses]
    assert seqs == sorted(seqs) and seqs[-1] > seqs[gone - 1]
