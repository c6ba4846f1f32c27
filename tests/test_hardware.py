"""Hardware drivers against the real libraries' fakes: gpiozero's MockFactory pins, pyserial's loop:// and a pty."""

from __future__ import annotations

import importlib.machinery
import itertools
import logging
import os
import sys
import threading
import time
import types
from pathlib import Path
from typing import ClassVar

import numpy as np
import pytest
import yaml
from gpiozero.pins.mock import MockFactory, MockPWMPin

from robotd.estimator.wheel import WheelOdometer
from robotd.hardware import ace128
from robotd.hardware.camera import Picamera2Camera
from robotd.hardware.encoder import GpioAce128, SerialAce128, format_line, parse_line
from robotd.hardware.illuminator import PwmIlluminator
from tests.callbacks import Samples

PINS = [5, 6, 12, 13, 16, 19, 20, 26]


def wait_until(predicate, timeout=30.0) -> bool:
    """For a driver's counters, which no callback announces: checked each time the driver's thread could have
    moved on (the stop event's wait gives the others the core)."""
    nudge = threading.Event()
    deadline = time.monotonic() + timeout
    while not predicate():
        if time.monotonic() > deadline:
            return False
        nudge.wait(0.002)
    return True


# -- ACE-128 -------------------------------------------------------------------------------------------------
def test_ace128_round_trips_every_position():
    for p in range(128):
        assert ace128.decode(ace128.encode(p)) == p


def test_ace128_codes_are_distinct_and_change_one_contact_at_a_time():
    codes = [ace128.encode(p) for p in range(128)]
    assert len(set(codes)) == 128
    for p in range(128):
        assert bin(codes[p] ^ codes[(p + 1) % 128]).count("1") == 1


def test_ace128_rejects_every_other_code():
    valid = {ace128.encode(p) for p in range(128)}
    invalid = [c for c in range(256) if c not in valid]
    assert len(invalid) == 128
    assert all(ace128.decode(c) == ace128.INVALID for c in invalid)


def test_ace128_matches_the_data_sheet_first_rows():
    # Bourns' table, positions 0–5, contacts P8…P1 as a byte.
    assert [ace128.encode(p) for p in range(6)] == [0x7F, 0x3F, 0x3E, 0x3A, 0x38, 0xB8]


def test_odometer_unwraps_forward_and_back():
    odo = WheelOdometer()
    for p in [120, 126, 2, 10, 3, 125]:
        odo.update(p)
    assert odo.count == 125 - 120 - 0  # +6 +4 +8 -7 -6 = +5
    assert odo.distance_m == pytest.approx(5 * np.pi * 0.058 / 128)


# -- GPIO encoder with gpiozero's own mock pins ---------------------------------------------------------------
def drive(factory: MockFactory, reading: int) -> None:
    for k, pin in enumerate(PINS):
        # Contacts close to ground through pull-ups: a closed contact (bit 1) reads low.
        (factory.pin(pin).drive_low if reading >> k & 1 else factory.pin(pin).drive_high)()


def test_gpio_encoder_decodes_and_counts_invalid_codes():
    factory = MockFactory()
    samples = Samples()
    enc = GpioAce128(PINS, poll_hz=2000, pin_factory=factory)
    drive(factory, ace128.encode(0))
    enc.start(samples)
    try:
        for p in (1, 2, 3):
            drive(factory, ace128.encode(p))
            assert samples.wait_for(lambda s, p=p: s and s[-1].position == p)
        drive(factory, 0xFF)  # never a valid code
        assert wait_until(lambda: enc.stats.invalid > 0)
        drive(factory, ace128.encode(4))
        assert samples.wait_for(lambda s: s[-1].position == 4)
    finally:
        enc.close()
        enc.close()  # idempotent
    assert all(s.position != ace128.INVALID for s in samples.items)
    assert all(b.t_ns >= a.t_ns for a, b in itertools.pairwise(samples.items))


# -- serial encoder -------------------------------------------------------------------------------------------
def test_line_protocol_round_trip_and_checksum():
    line = format_line(7, 42)
    assert line.startswith(b"$ACE,7,42*") and line.endswith(b"\r\n")
    assert parse_line(line) == (7, 42)
    assert parse_line(line.replace(b"42", b"43")) is None  # checksum no longer matches
    assert parse_line(b"garbage\n") is None
    assert parse_line(b"$ACE,1,2*zz\r\n") is None


def test_serial_encoder_over_a_pty_counts_bad_lines_and_survives_the_port_vanishing():
    master, slave = os.openpty()
    port = os.ttyname(slave)
    samples = Samples()
    enc = SerialAce128(port, reopen_max_s=0.2)
    enc.start(samples)
    try:
        assert enc.connected.wait(5)
        for seq, pos in enumerate([10, 11, 12]):
            os.write(master, format_line(seq, pos))
        os.write(master, b"$ACE,3,13*00\r\n")  # bad checksum
        os.write(master, b"\x00\xff random bytes\r\n")
        os.write(master, format_line(5, 200))  # out of range; and seq 4 was lost
        os.write(master, format_line(6, 14))
        # Lines are read in order: the sample of the last good line comes after every bad one was counted.
        assert samples.wait_for(lambda s: len(s) == 4)
        assert enc.stats.bad_lines == 2 and enc.stats.invalid == 1
        assert [s.position for s in samples.items] == [10, 11, 12, 14]
        assert enc.stats.lost_lines == 2  # seq 3 arrived corrupted, seq 4 never came
        os.close(master)  # the port vanishes
        master = None
        assert wait_until(lambda: enc.stats.reconnects >= 1)
    finally:
        enc.close()
        if master is not None:
            os.close(master)
        os.close(slave)


def _read_on_a_pty(position: int) -> tuple[bool | None, str]:
    """A serial encoder on a fresh pty reads a line there: (its low_latency, the pty's name)."""
    master, slave = os.openpty()
    enc = SerialAce128(os.ttyname(slave))
    samples = Samples()
    enc.start(samples)
    try:
        assert enc.connected.wait(5)
        os.write(master, format_line(0, position))
        assert samples.wait_for(lambda s: s and s[-1].position == position)
        return enc.low_latency, os.ttyname(slave)
    finally:
        enc.close()
        os.close(master)
        os.close(slave)


def test_serial_encoder_asks_for_low_latency_where_the_driver_has_it(monkeypatch):
    from serial import serialposix

    # A pty has no ASYNC_LOW_LATENCY (TIOCGSERIAL fails: pyserial raises ValueError): the port is read all the same.
    assert _read_on_a_pty(17)[0] is False
    # Where the driver takes it (an FTDI or CDC adapter on Linux), pyserial's own call is made on the open port.
    asked = []
    monkeypatch.setattr(serialposix.Serial, "set_low_latency_mode", lambda self, on: asked.append((self.port, on)))
    low_latency, port = _read_on_a_pty(19)
    assert low_latency is True and asked == [(port, True)]
    # On macOS and the BSDs pyserial's own method raises NotImplementedError: read all the same, not a dead thread.
    monkeypatch.setattr(
        serialposix.Serial, "set_low_latency_mode", serialposix.PlatformSpecificBase.set_low_latency_mode
    )
    assert _read_on_a_pty(23)[0] is False


def test_serial_encoder_reads_pyserial_loop_url():
    enc = SerialAce128("loop://")
    samples = Samples()
    enc.start(samples)
    try:
        assert enc.connected.wait(5) and enc.low_latency is False  # loop:// has no such mode
        enc._serial.write(format_line(0, 99))
        assert samples.wait_for(lambda s: s and s[-1].position == 99)
    finally:
        enc.close()


# -- illuminator with mock PWM pins ---------------------------------------------------------------------------
def test_illuminator_loop_holds_the_band_under_its_ceiling_and_ends_dark():
    factory = MockFactory(pin_class=MockPWMPin)
    led = PwmIlluminator(18, band=(100, 140), max_duty=0.6, start_duty=0.3, pin_factory=factory)
    pin = factory.pin(18)
    assert pin.state == 0.0  # off until asked
    led.on()
    assert pin.state == pytest.approx(0.3)
    for _ in range(50):
        led.update(40.0)  # far too dark
    assert pin.state == pytest.approx(0.6)  # the heat ceiling
    before = pin.state
    led.update(120.0)  # inside the band: leave it alone
    assert pin.state == before
    for _ in range(200):
        led.update(250.0)
    assert 0.0 < pin.state < 0.1
    led.close()
    assert pin.state == 0.0
    led.close()


def test_an_illuminator_switched_off_stays_off_while_dark_frames_still_arrive():
    # At shutdown the LED goes off first while frames in flight still reach the loop: none may light it again.
    factory = MockFactory(pin_class=MockPWMPin)
    with PwmIlluminator(18, band=(100, 140), start_duty=0.5, pin_factory=factory) as led:
        led.update(10.0)
        assert factory.pin(18).state == 0.0  # not on yet: the loop does not light it
        led.on()
        led.off()
        for _ in range(20):
            led.update(10.0)  # the dark frames of an LED that is off
        assert factory.pin(18).state == 0.0
        led.on()
        led.update(10.0)
        assert factory.pin(18).state > 0.5  # on again, the loop works again


# -- picamera2 driver against a stand-in module that records its calls ----------------------------------------
class FakeRequest:
    def __init__(self, log, h, w):
        self.log, self.h, self.w = log, h, w

    def make_array(self, name):
        self.log.append(("make_array", name))
        yuv = np.zeros((self.h * 3 // 2, self.w + 32), np.uint8)  # padded rows, U and V below Y
        yuv[: self.h, : self.w] = 77
        return yuv

    def get_metadata(self):
        return {"SensorTimestamp": 123_456_789}


class FakePicamera2:
    instances: ClassVar[list] = []

    def __init__(self):
        self.log = []
        FakePicamera2.instances.append(self)

    def create_video_configuration(self, **kw):
        self.log.append(("create_video_configuration", kw))
        return {"config": kw}

    def configure(self, cfg):
        self.log.append(("configure", cfg))

    def start(self):
        self.log.append(("start",))

    def captured_request(self):
        log, h, w = self.log, self.h, self.w

        class Ctx:
            def __enter__(self):
                log.append(("acquire",))
                return FakeRequest(log, h, w)

            def __exit__(self, *exc):
                log.append(("release",))

        return Ctx()

    def stop(self):
        self.log.append(("stop",))

    def close(self):
        self.log.append(("close",))


def test_picamera2_driver_configures_yuv_fixed_exposure_and_releases_buffers(monkeypatch):
    module = types.ModuleType("picamera2")
    module.Picamera2 = FakePicamera2
    monkeypatch.setitem(sys.modules, "picamera2", module)
    FakePicamera2.h, FakePicamera2.w = 240, 320
    n_before = len(FakePicamera2.instances)
    cam = Picamera2Camera(320, 240, 120.0, exposure_us=1500, analogue_gain=2.5, sensor_size=(640, 480))
    assert len(FakePicamera2.instances) == n_before  # constructing the driver opens nothing; open() does
    cam.open()
    fake = FakePicamera2.instances[-1]
    assert len(FakePicamera2.instances) == n_before + 1
    ((_, kw),) = [e for e in fake.log if e[0] == "create_video_configuration"]
    assert kw["main"] == {"size": (320, 240), "format": "YUV420"}
    assert kw["sensor"] == {"output_size": (640, 480)}
    assert kw["controls"]["AeEnable"] is False
    assert kw["controls"]["ExposureTime"] == 1500 and kw["controls"]["AnalogueGain"] == 2.5
    assert kw["controls"]["FrameDurationLimits"] == (8333, 8333)
    out = np.zeros((240, 320), np.uint8)
    assert cam.read_into(out) == 123_456_789
    assert (out == 77).all()
    assert fake.log[-3:] == [("acquire",), ("make_array", "main"), ("release",)]
    cam.close()
    cam.close()
    assert fake.log[-2:] == [("stop",), ("close",)]
    # With a rolling shutter's readout configured, the first row's SensorTimestamp is moved to the middle row's.
    shutter = Picamera2Camera(320, 240, 120.0, exposure_us=1500, analogue_gain=2.5, readout_s=0.012)
    shutter.open()
    assert shutter.read_into(out) == 123_456_789 + 6_000_000
    shutter.close()


# picamera2's sensor_modes for the stock OV5647 driver (libcamera on Raspberry Pi OS Bookworm), the keys it has.
STOCK_OV5647_MODES = [
    {"size": (640, 480), "fps": 58.92, "bit_depth": 10, "crop_limits": (16, 0, 2560, 1920)},
    {"size": (1296, 972), "fps": 46.34, "bit_depth": 10, "crop_limits": (0, 0, 2592, 1944)},
    {"size": (1920, 1080), "fps": 32.81, "bit_depth": 10, "crop_limits": (348, 434, 1928, 1080)},
    {"size": (2592, 1944), "fps": 15.63, "bit_depth": 10, "crop_limits": (0, 0, 2592, 1944)},
]


class FakeStockOv5647(FakePicamera2):
    sensor_modes = STOCK_OV5647_MODES


@pytest.fixture
def stock_picamera2(monkeypatch):
    module = types.ModuleType("picamera2")
    module.__spec__ = importlib.machinery.ModuleSpec("picamera2", None)  # found, as the daemon looks for it
    module.Picamera2 = FakeStockOv5647
    monkeypatch.setitem(sys.modules, "picamera2", module)
    FakePicamera2.h, FakePicamera2.w = 240, 320


def _frame_duration_us(fake) -> tuple[int, int]:
    ((_, kw),) = [e for e in fake.log if e[0] == "create_video_configuration"]
    return kw["controls"]["FrameDurationLimits"]


def test_picamera2_asks_an_unreachable_rate_at_the_sensor_modes_maximum_and_says_so(stock_picamera2, caplog):
    cam = Picamera2Camera(320, 240, 120.0, exposure_us=1500, analogue_gain=2.0, sensor_size=(640, 480))
    with caplog.at_level(logging.WARNING, logger="robotd.hardware.camera"):
        cam.open()
    assert cam.asked_fps == 58.92 and cam.fps == 120.0
    assert _frame_duration_us(FakePicamera2.instances[-1]) == (16972, 16972)  # 1 / 58.92 fps
    (line,) = [r.getMessage() for r in caplog.records]
    assert "camera.fps 120.00" in line and "640×480 sensor mode" in line and "58.92" in line
    cam.close()
    caplog.clear()
    cam.open()  # a restart after a fault asks the same, without saying it again
    assert _frame_duration_us(FakePicamera2.instances[-1]) == (16972, 16972) and not caplog.records
    cam.close()


@pytest.mark.parametrize(("fps", "sensor_size", "asked"), [
    (58.92, (640, 480), 58.92),  # the default: what the mode gives, no clamp
    (30.0, (640, 480), 30.0),  # slower than the mode: as asked
    (60.0, (1920, 1080), 32.81),  # another mode, its own maximum
    (120.0, None, 58.92),  # no mode named: the fastest any mode gives
    (120.0, (800, 600), 120.0),  # no such mode: libcamera picks one, the rate is asked as configured
])  # fmt: skip
def test_picamera2_rate_is_clamped_to_the_named_modes_maximum(stock_picamera2, fps, sensor_size, asked):
    cam = Picamera2Camera(320, 240, fps, exposure_us=1000, analogue_gain=1.0, sensor_size=sensor_size)
    assert cam.probe() == pytest.approx(asked)
    assert FakePicamera2.instances[-1].log[-1] == ("close",)  # probing leaves the camera free for open()
    cam.open()
    assert _frame_duration_us(FakePicamera2.instances[-1])[0] == round(1e6 / asked)
    cam.close()


def test_the_daemon_judges_the_frame_rate_against_the_rate_asked_of_the_camera(stock_picamera2):
    from gpiozero.pins.mock import MockFactory, MockPWMPin

    from robotd.config import parse
    from robotd.daemon.drivers import build_drivers
    from robotd.daemon.health import Counters, HealthReporter, LatencyWindow

    cfg = parse({"camera": {"fps": 120.0}, "encoder": {"driver": "none"}, "illuminator": {"mock": True}})
    with build_drivers(cfg, pin_factory=MockFactory(pin_class=MockPWMPin)) as drivers:
        assert drivers.nominal_fps == 58.92  # the clamp, known before the camera is first opened for frames
        window = LatencyWindow()
        health = HealthReporter(robot_id="r", config={}, counters=Counters(), window=window,
                                nominal_fps=drivers.nominal_fps, illuminator=drivers.illuminator,
                                encoder=None)  # fmt: skip
        now = time.monotonic_ns()
        for k in range(40):  # 40 frames in the last second: under half of 120, not of 58.92
            window.add(now - k * 20_000_000, 1.0)
        assert health.health().state == "ok"
        health.window = window = LatencyWindow()
        for k in range(25):  # 25 is under half of what was asked
            window.add(now - k * 40_000_000, 1.0)
        h = health.health()
        assert h.state == "degraded" and "under half of the 58.9 asked of the camera" in h.reason


def test_the_daemon_warns_of_pwm_stripes_and_of_a_readout_left_for_another_sensor_mode(stock_picamera2, caplog):
    from gpiozero.pins.mock import MockFactory, MockPWMPin

    from robotd.config import parse
    from robotd.daemon.drivers import build_drivers
    from robotd.hardware.illuminator import MIN_DUTY, pwm_banding, worst_pwm_banding

    # A whole number of the LED's PWM periods gives every row of the rolling shutter the same on-time; half a
    # period more or less does not (at duty 0.5: 67 % between rows for 1.5 periods, 40 % for 2.5).
    assert pwm_banding(0.002, 1000.0) == 0.0 and pwm_banding(0.001, 1000.0) == 0.0
    assert pwm_banding(0.0015, 1000.0) == pytest.approx(2 / 3, abs=0.01)
    assert pwm_banding(0.0025, 1000.0) == pytest.approx(0.4, abs=0.01)
    assert pwm_banding(0.0015, 20000.0) < 0.05  # 30 periods: a fast PWM hardly bands

    def warnings(**camera) -> list[str]:
        caplog.clear()
        cfg = parse({"camera": camera, "encoder": {"driver": "none"}, "illuminator": {"mock": True}})
        with (
            caplog.at_level(logging.WARNING, logger="robotd"),
            build_drivers(cfg, pin_factory=MockFactory(pin_class=MockPWMPin)),
        ):
            pass
        return [r.getMessage() for r in caplog.records if r.name == "robotd.daemon.drivers"]

    assert warnings() == []  # the shipped settings: 2000 µs at 1 kHz, 640×480 with its own readout
    (stripes,) = warnings(exposure_us=1500)
    assert "1.50 periods" in stripes and "67 %" in stripes
    # A twentieth of a period off whole bands 5 % at duty 0.5, but 49 % at the loop's floor (a bright floor).
    assert pwm_banding(0.00205, 1000.0) < 0.05
    assert worst_pwm_banding(0.00205, 1000.0, 0.8) == (pytest.approx(0.49, abs=0.01), MIN_DUTY)
    (stripes,) = warnings(exposure_us=2050)
    assert "2.05 periods" in stripes and "49 %" in stripes and f"duty {MIN_DUTY:g}" in stripes
    (readout,) = warnings(sensor_size=[1296, 972])
    assert "readout_s is the OV5647 640x480 mode's" in readout
    assert warnings(sensor_size=[1296, 972], calibration={"readout_s": 0.02}) == []  # set for the mode: no warning
    # With no sensor_size libcamera picks the mode: another one for an output beyond 640x480.
    assert warnings(sensor_size=None) == []
    (readout,) = warnings(sensor_size=None, width=1296, height=972)
    assert "sensor_size the one libcamera picks" in readout

    # The shipped config.yaml writes the 640x480 readout out: a user who edits only sensor_size is warned too.
    shipped = yaml.safe_load((Path(__file__).parents[1] / "config.yaml").read_text())
    shipped_camera = {**shipped["camera"], "driver": "picamera2", "sensor_size": [1296, 972]}
    (readout,) = warnings(**shipped_camera)
    assert "sensor_size 1296x972's" in readout


def test_picamera2_missing_is_a_clear_error(monkeypatch):
    monkeypatch.setitem(sys.modules, "picamera2", None)
    from robotd.hardware.camera import CameraError

    with pytest.raises(CameraError, match="picamera2 is not installed"):
        Picamera2Camera(320, 240, 120.0, exposure_us=1000, analogue_gain=1.0).open()


def test_closing_an_encoder_joins_its_thread():
    # Each driver kind, started and closed here: whatever ran before, none of the threads it started survives.
    from robotd.hardware.encoder import Encoder, ReplayEncoder

    factory = MockFactory()
    gpio = GpioAce128(PINS, poll_hz=500, pin_factory=factory)
    drive(factory, ace128.encode(0))  # after the inputs exist: creating them pulls the pins up
    now = time.monotonic_ns()
    drivers = [
        gpio,
        SerialAce128("loop://"),
        ReplayEncoder([now, now + 60 * 10**9], [0, 1], rec_t0_ns=now, origin=time.monotonic_ns),  # 2nd: in 60 s
    ]
    for enc in drivers:
        assert isinstance(enc, Encoder)
        before = set(threading.enumerate())
        samples = Samples()
        enc.start(samples)
        mine = [t for t in threading.enumerate() if t not in before]
        assert [t.name for t in mine] == [enc.name]
        if isinstance(enc, SerialAce128):
            assert enc.connected.wait(30)  # it runs (a quiet line gives no sample)
        else:
            assert samples.wait_for(lambda s: s)  # it runs
        enc.close()
        assert enc.closed and not any(t.is_alive() for t in mine)
        enc.close()  # idempotent


def test_the_drivers_meet_their_protocols():
    from robotd.hardware.camera import Camera, ReplayCamera
    from robotd.hardware.illuminator import Illuminator
    from robotd.hardware.imu import Imu, ImuSample, ScriptedImu

    assert isinstance(Picamera2Camera(320, 240, 60.0, exposure_us=1000, analogue_gain=1.0), Camera)
    assert isinstance(ReplayCamera(np.zeros((2, 4, 4), np.uint8), np.array([0, 1])), Camera)
    led = PwmIlluminator(18, pin_factory=MockFactory(pin_class=MockPWMPin))
    assert isinstance(led, Illuminator)
    led.close()
    imu = ScriptedImu()
    assert isinstance(imu, Imu)
    got = []
    imu.start(got.append)
    imu.inject(ImuSample(1, (0.0, 0.0, 0.1), (0.0, 0.0, 9.81)))
    imu.close()
    imu.inject(ImuSample(2, (0.0, 0.0, 0.1), (0.0, 0.0, 9.81)))  # after close: nothing
    assert [s.t_ns for s in got] == [1] and imu.stats.samples == 1
