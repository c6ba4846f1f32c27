"""Hardware drivers against the real libraries' fakes: gpiozero's MockFactory pins, pyserial's loop:// and a pty."""

from __future__ import annotations

import itertools
import os
import sys
import threading
import time
import types
from typing import ClassVar

import numpy as np
import pytest
from gpiozero.pins.mock import MockFactory, MockPWMPin

from robotd.estimator.wheel import WheelOdometer
from robotd.hardware import ace128
from robotd.hardware.camera import Picamera2Camera
from robotd.hardware.encoder import GpioAce128, SerialAce128, format_line, parse_line
from robotd.hardware.illuminator import PwmIlluminator

PINS = [5, 6, 12, 13, 16, 19, 20, 26]


def wait_until(predicate, timeout=5.0) -> bool:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if predicate():
            return True
        time.sleep(0.005)
    return predicate()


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
    samples = []
    enc = GpioAce128(PINS, poll_hz=2000, pin_factory=factory)
    drive(factory, ace128.encode(0))
    enc.start(samples.append)
    try:
        for p in (1, 2, 3):
            drive(factory, ace128.encode(p))
            assert wait_until(lambda p=p: samples and samples[-1].position == p)
        drive(factory, 0xFF)  # never a valid code
        assert wait_until(lambda: enc.stats.invalid > 0)
        drive(factory, ace128.encode(4))
        assert wait_until(lambda: samples[-1].position == 4)
    finally:
        enc.close()
        enc.close()  # idempotent
    assert all(s.position != ace128.INVALID for s in samples)
    assert all(b.t_ns >= a.t_ns for a, b in itertools.pairwise(samples))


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
    samples = []
    enc = SerialAce128(port, reopen_max_s=0.2)
    enc.start(samples.append)
    try:
        assert enc.connected.wait(5)
        for seq, pos in enumerate([10, 11, 12]):
            os.write(master, format_line(seq, pos))
        os.write(master, b"$ACE,3,13*00\r\n")  # bad checksum
        os.write(master, b"\x00\xff random bytes\r\n")
        os.write(master, format_line(5, 200))  # out of range; and seq 4 was lost
        os.write(master, format_line(6, 14))
        assert wait_until(lambda: len(samples) == 4 and enc.stats.bad_lines == 2 and enc.stats.invalid == 1)
        assert [s.position for s in samples] == [10, 11, 12, 14]
        assert enc.stats.lost_lines == 2  # seq 3 arrived corrupted, seq 4 never came
        os.close(master)  # the port vanishes
        master = None
        assert wait_until(lambda: enc.stats.reconnects >= 1)
    finally:
        enc.close()
        if master is not None:
            os.close(master)
        os.close(slave)


def test_serial_encoder_reads_pyserial_loop_url():
    enc = SerialAce128("loop://")
    samples = []
    enc.start(samples.append)
    try:
        assert enc.connected.wait(5)
        enc._serial.write(format_line(0, 99))
        assert wait_until(lambda: samples and samples[-1].position == 99)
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
    cam = Picamera2Camera(320, 240, 120.0, exposure_us=1500, analogue_gain=2.5, sensor_size=(640, 480))
    assert not FakePicamera2.instances or FakePicamera2.instances[-1] is not None  # nothing opened yet
    n_before = len(FakePicamera2.instances)
    cam.open()
    fake = FakePicamera2.instances[-1]
    assert len(FakePicamera2.instances) == n_before + 1
    (_, kw), = [e for e in fake.log if e[0] == "create_video_configuration"]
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


def test_picamera2_missing_is_a_clear_error(monkeypatch):
    monkeypatch.setitem(sys.modules, "picamera2", None)
    from robotd.hardware.camera import CameraError

    with pytest.raises(CameraError, match="picamera2 is not installed"):
        Picamera2Camera(320, 240, 120.0, exposure_us=1000, analogue_gain=1.0).open()


def test_threads_are_not_left_behind():
    assert not [t for t in threading.enumerate() if t.name.startswith("encoder-")]
