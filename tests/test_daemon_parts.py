"""Daemon pieces in-process: the frame ring, the systemd notify socket, and a whole replay run's LED."""

from __future__ import annotations

import asyncio
import contextlib
import threading

import numpy as np

from robotd.config import parse
from robotd.daemon.drivers import build_drivers
from robotd.daemon.notify import Notifier
from robotd.daemon.ring import FrameRing
from robotd.daemon.service import Service
from robotd.loopback import loopback_config


def test_ring_round_trip_and_overwritten_frames_are_detected():
    with FrameRing(None, 4, 6, 8, create=True) as ring, FrameRing(ring.name, 4, 6, 8, create=False) as reader:
        out = np.empty((6, 8), np.uint8)
        for seq in range(6):
            ring.write(seq, np.full((6, 8), seq, np.uint8), 1000 + seq, 2000 + seq)
        assert reader.read(5, out) == (1005, 2005) and (out == 5).all()
        assert reader.read(1, out) is None  # slot 1 now holds frame 5: frame 1 was overwritten
        ring.begin(6)  # being written: a reader must not take it
        assert reader.read(2, out) is None


def test_notifier_speaks_the_sd_notify_protocol(notify_socket):
    path, server = notify_socket
    server.settimeout(2)
    n = Notifier({"NOTIFY_SOCKET": path, "WATCHDOG_USEC": "2000000"})
    assert n.enabled and n.watchdog_s == 2.0
    n.send("READY=1")
    assert server.recv(64) == b"READY=1"
    n.close()
    assert not Notifier({}).enabled


def test_a_replay_run_lights_the_led_and_leaves_it_off(short_drive):
    cfg = parse({"robot_id": "inproc", "encoder": {"driver": "none"}, "illuminator": {"mock": True},
                 "control": {"socket": None},
                 "zenoh": loopback_config()})  # fmt: skip
    with build_drivers(cfg, replay=short_drive) as drivers:
        svc = Service(cfg, drivers=drivers)
        assert asyncio.run(svc.run()) == 0
    assert svc.exit_reason == "end of recording"
    assert svc.counters.frames_processed + svc.counters.frames_dropped == svc.counters.frames_captured
    assert svc.counters.frames_processed > 300
    pin = drivers.pin_factory.pin(cfg.illuminator.pin)
    assert pin.state == 0.0
    assert svc.health.last is not None and svc.health.last.state == "stopped"


def test_the_sim_drivers_drive_the_daemon_live():
    cfg = parse({"robot_id": "sim", "illuminator": {"mock": True}, "control": {"socket": None},
                 "camera": {"driver": "sim", "fps": 60,
                            "sim": {"scenario": "straight-1m", "speed_scale": 2.0, "all_effects": False}},
                 "encoder": {"driver": "sim", "poll_hz": 200},
                 "zenoh": loopback_config()})  # fmt: skip
    with build_drivers(cfg) as drivers:
        svc = Service(cfg, drivers=drivers)
        assert asyncio.run(svc.run()) == 0
    assert svc.exit_reason == "end of recording"
    assert svc.counters.frames_processed > 60
    x, y, _ = svc.poses.last_pose
    assert abs(x - 1.0) < 0.03 and abs(y) < 0.03  # the drive is 1 m straight ahead
    assert abs(svc.odometer.distance_m - 1.0) < 0.01  # and the wheel saw it too


def test_sim_encoder_without_sim_camera_is_a_config_error():
    import pytest

    from robotd.errors import ConfigError

    with pytest.raises(ConfigError, match="share one simulated drive"):
        parse({"encoder": {"driver": "sim"}})


def test_the_led_is_driven_off_before_anything_else_at_start(short_drive):
    # A daemon killed with SIGKILL leaves the GPIO at its last level: the LEDs lit. The next start must put them
    # out first — here the pin starts high, and the daemon's very next step (opening Zenoh) already sees it low.
    from gpiozero.pins.mock import MockFactory, MockPWMPin

    from robotd.errors import ConfigError

    factory = MockFactory(pin_class=MockPWMPin)
    pin = factory.pin(18)
    pin.function = "output"
    pin.state = 1.0
    seen = []

    def no_network(*a, **k):
        seen.append(pin.state)
        raise ConfigError("zenoh: refused for this test")

    cfg = parse({"robot_id": "led", "encoder": {"driver": "none"}, "control": {"socket": None}})
    drivers = build_drivers(cfg, replay=short_drive, pin_factory=factory)
    svc = Service(cfg, drivers=drivers, open_publisher=no_network)
    with contextlib.suppress(ConfigError):
        asyncio.run(svc.run())
    assert seen == [0.0]
    assert drivers.illuminator.closed  # the failed start closed the LED it was given
    assert pin.state == 0.0


def test_the_watchdog_stops_when_the_event_loop_is_blocked(short_drive, notify_socket):
    import threading
    import time

    path, server = notify_socket
    server.settimeout(0.2)
    pings: list[float] = []
    five_pings = threading.Event()
    done = threading.Event()

    def listen() -> None:  # systemd's side: when did WATCHDOG=1 come
        while not done.is_set():
            try:
                msg = server.recv(256)
            except TimeoutError:
                continue
            if msg == b"WATCHDOG=1":
                pings.append(time.monotonic())
                if len(pings) >= 5:
                    five_pings.set()

    cfg = parse({"robot_id": "wd", "encoder": {"driver": "none"}, "illuminator": {"mock": True},
                 "control": {"socket": None}, "zenoh": loopback_config()})  # fmt: skip
    drivers = build_drivers(cfg, replay=short_drive)
    svc = Service(cfg, drivers=drivers, notifier=Notifier({"NOTIFY_SOCKET": path, "WATCHDOG_USEC": "300000"}))
    blocked_at: list[float] = []

    def block_the_loop() -> None:
        assert five_pings.wait(60)
        blocked_at.append(time.monotonic())
        svc.loop.call_soon_threadsafe(time.sleep, 1.5)  # something hogs the loop for 1.5 s

    threads = [threading.Thread(target=listen), threading.Thread(target=block_the_loop)]
    for t in threads:
        t.start()
    try:
        with drivers:
            assert asyncio.run(svc.run()) == 0
    finally:
        done.set()
        for t in threads:
            t.join(timeout=5)
    gaps = np.diff(pings)
    # While the loop was blocked no ping came for longer than WatchdogSec (0.3 s): systemd would have killed
    # and restarted the daemon. Before and after, pings came.
    assert gaps.max() >= 1.0
    worst = int(gaps.argmax())
    assert pings[worst] <= blocked_at[0] + 0.5 and worst + 1 < len(pings)


class _SlowToOpenCamera:
    """Fails its first open (so the supervisor retries in its thread), then opens only when `release` is set."""

    def __init__(self) -> None:
        self.opens = 0
        self.opening, self.release, self.opened = threading.Event(), threading.Event(), threading.Event()
        self.closed_after_open = threading.Event()

    def open(self) -> None:
        self.opens += 1
        if self.opens == 1:
            raise OSError("not yet")
        self.opening.set()
        self.release.wait(10.0)
        self.opened.set()

    def read_into(self, out: np.ndarray) -> int | None:
        self.closed_after_open.wait(10.0)  # a capture thread idles until the camera is closed
        return None

    def close(self) -> None:
        if self.opened.is_set():
            self.closed_after_open.set()


def test_a_camera_still_opening_at_shutdown_is_closed_once_it_has_opened():
    # Cancelling the supervisor does not stop its thread in camera.open(); close() must wait for it, or the capture
    # it then starts would write into a ring that is gone, with the camera left open.
    from robotd.daemon.capture import CameraSupervisor
    from robotd.daemon.health import Counters

    cam = _SlowToOpenCamera()

    async def main() -> None:
        sup = CameraSupervisor(cam, Counters(), stall_timeout_s=1.0, on_frame=lambda seq: None,
                               on_change=lambda: None, on_end=lambda: None)  # fmt: skip
        with FrameRing(None, 4, 8, 8, create=True) as ring:
            sup.start(ring)  # the first open fails: run() retries it in its thread
            task = asyncio.create_task(sup.run())
            assert await asyncio.get_running_loop().run_in_executor(None, cam.opening.wait, 10.0)
            task.cancel()
            with contextlib.suppress(asyncio.CancelledError):
                await task
            closing = threading.Thread(target=sup.close)
            closing.start()
            closing.join(0.2)
            assert closing.is_alive()  # close() waits for the open (the old one returned at once)
            cam.release.set()
            closing.join(10.0)
            assert not closing.is_alive()
        assert cam.opened.is_set()
        assert cam.closed_after_open.is_set()

    asyncio.run(main())
