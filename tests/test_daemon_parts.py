"""Daemon pieces in-process: the frame ring, the systemd notify socket, and a whole replay run's LED."""

from __future__ import annotations

import asyncio
import socket

import numpy as np

from robotd.config import parse
from robotd.daemon.notify import Notifier
from robotd.daemon.ring import FrameRing
from robotd.daemon.service import Service


def test_ring_round_trip_and_overwritten_frames_are_detected():
    with FrameRing(None, 4, 6, 8, create=True) as ring, FrameRing(ring.name, 4, 6, 8, create=False) as reader:
        out = np.empty((6, 8), np.uint8)
        for seq in range(6):
            ring.write(seq, np.full((6, 8), seq, np.uint8), 1000 + seq, 2000 + seq)
        assert reader.read(5, out) == (1005, 2005) and (out == 5).all()
        assert reader.read(1, out) is None  # slot 1 now holds frame 5: frame 1 was overwritten
        ring.begin(6)  # being written: a reader must not take it
        assert reader.read(2, out) is None


def test_notifier_speaks_the_sd_notify_protocol(tmp_path):
    path = str(tmp_path / "notify.sock")
    server = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    server.bind(path)
    server.settimeout(2)
    n = Notifier({"NOTIFY_SOCKET": path, "WATCHDOG_USEC": "2000000"})
    assert n.enabled and n.watchdog_s == 2.0
    n.send("READY=1")
    assert server.recv(64) == b"READY=1"
    n.close()
    server.close()
    assert not Notifier({}).enabled


def test_a_replay_run_lights_the_led_and_leaves_it_off(short_drive):
    cfg = parse({"robot_id": "inproc", "encoder": {"driver": "none"}, "illuminator": {"mock": True},
                 "control": {"socket": None},
                 "zenoh": {"mode": "peer", "scouting": {"multicast": {"enabled": False}}}})  # fmt: skip
    svc = Service(cfg, replay=short_drive)
    assert asyncio.run(svc.run()) == 0
    assert svc.exit_reason == "end of recording"
    assert svc.counters.frames_processed + svc.counters.frames_dropped == svc.counters.frames_captured
    assert svc.counters.frames_processed > 300
    pin = svc.pin_factory.pin(cfg.illuminator.pin)
    assert pin.state == 0.0
    assert svc._health is not None and svc._health.state == "stopped"


def test_the_sim_drivers_drive_the_daemon_live():
    cfg = parse({"robot_id": "sim", "illuminator": {"mock": True}, "control": {"socket": None},
                 "camera": {"driver": "sim", "fps": 60,
                            "sim": {"scenario": "straight-1m", "speed_scale": 2.0, "all_effects": False}},
                 "encoder": {"driver": "sim", "poll_hz": 200},
                 "zenoh": {"mode": "peer", "scouting": {"multicast": {"enabled": False}}}})  # fmt: skip
    svc = Service(cfg)
    assert asyncio.run(svc.run()) == 0
    assert svc.exit_reason == "end of recording"
    assert svc.counters.frames_processed > 60
    x, y, _ = svc._last_pose
    assert abs(x - 1.0) < 0.03 and abs(y) < 0.03  # the drive is 1 m straight ahead
    assert abs(svc._odometer.distance_m - 1.0) < 0.01  # and the wheel saw it too


def test_sim_encoder_without_sim_camera_is_a_config_error():
    import pytest

    from robotd.errors import ConfigError

    with pytest.raises(ConfigError, match="share one simulated drive"):
        parse({"encoder": {"driver": "sim"}})
