"""`robotd doctor` against the sim and replay drivers: a healthy robot passes, each fault gives its ✘ line."""

from __future__ import annotations

import io
import math
import subprocess
import sys
from pathlib import Path

import pytest
import yaml

from robotd.config import load, parse
from robotd.errors import EXIT_CONFIG, EXIT_NOINPUT, EXIT_OK, EXIT_UNAVAILABLE
from robotd.loopback import loopback_config
from robotd.offline import doctor, doctor_devices, doctor_system
from robotd.offline.doctor_camera import SHARPNESS_MIN, sharpness
from robotd.offline.doctor_report import FAIL, PASS, SKIP, WARN, Report
from robotd.offline.doctor_system import Unit
from tests.test_imu_drivers import FakeChip, FakeI2c  # at collection: pytest rewrites it once, no thread running

SECONDS = 0.6
NO_UNIT = Unit(None, user="robotd-doctor-test-nobody")


def sim_config(tmp_path: Path, *, faults=(), **sections) -> Path:
    doc = {
        "camera": {"driver": "sim", "fps": 30,
                   "sim": {"scenario": "patrol", "all_effects": False, "faults": list(faults)}},
        "encoder": {"driver": "sim", "poll_hz": 200},
        "imu": {"driver": "sim"},
        "illuminator": {"mock": True},
        "control": {"socket": str(tmp_path / "control.sock")},
        "zenoh": loopback_config(),
    }  # fmt: skip
    for k, v in sections.items():
        doc[k] = {**doc.get(k, {}), **v}
    path = tmp_path / "config.yaml"
    path.write_text(yaml.safe_dump(doc))
    return path


def run_doctor(config: Path, seconds: float = SECONDS) -> tuple[int, dict[str, tuple[str, str]]]:
    out = io.StringIO()
    code = doctor.run(config, seconds, out, unit=NO_UNIT)
    return code, checks_of(out.getvalue())


def checks_of(text: str) -> dict[str, tuple[str, str]]:
    """{check name: (mark, the rest of its line)} from doctor's output."""
    found = {}
    for line in text.splitlines():
        if line[:1] in (PASS, FAIL, WARN, SKIP):
            name, _, rest = line[2:].partition(": ")
            found[name] = (line[0], rest)
    return found


def test_a_healthy_simulated_robot_passes_every_check_as_a_real_process(tmp_path):
    robotd = Path(sys.executable).with_name("robotd")
    out = subprocess.run([str(robotd), "doctor", "--config", str(sim_config(tmp_path)), "--seconds", str(SECONDS)],
                         capture_output=True, text=True, timeout=60)  # fmt: skip
    assert out.returncode == EXIT_OK, out.stdout + out.stderr
    checks = checks_of(out.stdout)
    assert {m for m, _ in checks.values()} <= {PASS, SKIP}, out.stdout
    for name in ("config valid", "camera opens", "frame rate", "frame timestamps increase", "LED follows its duty",
                 "LED band reachable", "image sharpness", "IMU readings", "encoder codes valid", "encoder turns",
                 "zenoh opens", "control socket"):  # fmt: skip
        assert checks[name][0] == PASS, name
    # What does not apply to simulated devices is skipped, not failed.
    for name in ("IMU answers WHO_AM_I", "IMU bias at rest", "unit's groups"):
        assert checks[name][0] == SKIP, name
    assert "Traceback" not in out.stderr


def test_a_dead_led_fails_because_the_grey_level_does_not_follow_the_duty(tmp_path):
    code, checks = run_doctor(sim_config(tmp_path, faults=["dead_led"]))
    assert code == EXIT_UNAVAILABLE
    mark, text = checks["LED follows its duty"]
    assert mark == FAIL and "does not follow the duty" in text and "MOSFET" in text
    assert checks["LED band reachable"][0] == FAIL
    assert checks["image sharpness"][0] == SKIP  # too dark to judge
    assert checks["encoder turns"][0] == PASS and checks["frame rate"][0] == PASS  # the rest still works


def test_a_stuck_encoder_fails_encoder_turns(tmp_path):
    code, checks = run_doctor(sim_config(tmp_path, faults=["stuck_encoder"]))
    assert code == EXIT_UNAVAILABLE
    assert checks["encoder codes valid"][0] == PASS  # its codes are valid, they just never change
    mark, text = checks["encoder turns"]
    assert mark == FAIL and text.startswith("stayed at position") and "stuck" in text
    assert checks["LED follows its duty"][0] == PASS


def test_an_absent_i2c_imu_fails_who_am_i_and_the_other_devices_are_still_checked(tmp_path):
    code, checks = run_doctor(sim_config(tmp_path, imu={"driver": "i2c", "bus": 99}))
    assert code == EXIT_UNAVAILABLE
    mark, text = checks["IMU answers WHO_AM_I"]
    assert mark == FAIL and "/dev/i2c-99 does not exist" in text and "imu.bus" in text
    assert checks["IMU readings"][0] == SKIP and checks["IMU bias at rest"][0] == SKIP
    assert checks["camera opens"][0] == PASS and checks["encoder turns"][0] == PASS


def test_a_band_out_of_reach_under_max_duty_fails(tmp_path):
    code, checks = run_doctor(sim_config(tmp_path, illuminator={"max_duty": 0.5}))  # the sim's floor: 75 at 0.5
    assert code == EXIT_UNAVAILABLE
    mark, text = checks["LED band reachable"]
    assert mark == FAIL and "stays under the band [100, 140]" in text and "max_duty 0.5" in text
    assert checks["LED follows its duty"][0] == PASS


def test_a_missing_camera_recording_fails_camera_opens(tmp_path):
    cfg = tmp_path / "config.yaml"
    cfg.write_text(yaml.safe_dump({"camera": {"driver": "replay", "recording": str(tmp_path / "gone")},
                                   "encoder": {"driver": "replay"}, "illuminator": {"mock": True},
                                   "control": {"socket": None}, "zenoh": loopback_config()}))  # fmt: skip
    code, checks = run_doctor(cfg)
    assert code == EXIT_UNAVAILABLE
    mark, text = checks["camera opens"]
    assert mark == FAIL and "no such recording" in text and "camera.recording" in text
    assert checks["frame rate"][0] == SKIP and checks["zenoh opens"][0] == PASS


def test_replay_cannot_judge_the_led_and_passes_the_rest(tmp_path, short_drive):
    cfg = tmp_path / "config.yaml"
    cfg.write_text(yaml.safe_dump({"camera": {"driver": "replay", "recording": str(short_drive), "replay_loops": 20},
                                   "encoder": {"driver": "replay"}, "illuminator": {"mock": True},
                                   "control": {"socket": None}, "zenoh": loopback_config()}))  # fmt: skip
    code, checks = run_doctor(cfg)
    assert code == EXIT_OK, checks
    mark, text = checks["LED follows its duty"]
    assert mark == SKIP and "replay: the LED cannot be judged" in text
    assert checks["image sharpness"][0] == PASS  # the recorded floor is in focus
    assert checks["encoder turns"][0] == PASS and checks["IMU readings"][0] == SKIP


def test_an_invalid_or_missing_config_is_one_line_with_check_configs_exit_codes(tmp_path):
    bad = tmp_path / "bad.yaml"
    bad.write_text("camera: {driver: nonsense}\n")
    assert run_doctor(bad)[0] == EXIT_CONFIG
    code, checks = run_doctor(tmp_path / "absent.yaml")
    assert code == EXIT_NOINPUT and checks["config valid"][0] == FAIL


def test_zenoh_that_cannot_connect_and_a_socket_directory_that_is_not_there_fail(tmp_path):
    from robotd.loopback import free_port

    cfg = sim_config(tmp_path, zenoh=loopback_config(mode="client", connect=free_port()),
                     control={"socket": str(tmp_path / "not-there" / "control.sock")})  # fmt: skip
    report = Report(io.StringIO())
    c = load(cfg)
    doctor_system.check_zenoh(report, c)
    doctor_system.check_control_socket(report, c, NO_UNIT)
    zenoh_check, socket_check = report.checks
    assert zenoh_check.mark == FAIL and "router" in zenoh_check.todo
    assert socket_check.mark == FAIL and "does not exist" in socket_check.detail


def test_the_units_runtime_directory_is_made_by_systemd():
    report = Report(io.StringIO())
    cfg = parse({"control": {"socket": "/run/robotd/control.sock"}})
    doctor_system.check_control_socket(report, cfg, Unit(Path("robotd.service"), runtime_directory="robotd"))
    assert report.checks[0].mark == PASS and "RuntimeDirectory" in report.checks[0].detail


def test_groups_follow_the_configured_drivers_and_the_units_user():
    robot = parse({"camera": {"driver": "picamera2"}, "encoder": {"driver": "serial"}, "imu": {"driver": "i2c"}})
    assert set(doctor_system.needed_groups(robot)) == {"video", "gpio", "dialout", "i2c"}
    sim = parse({"camera": {"driver": "sim"}, "encoder": {"driver": "sim"}, "illuminator": {"mock": True}})
    assert doctor_system.needed_groups(sim) == {}
    report = Report(io.StringIO())
    doctor_system.check_groups(report, robot, NO_UNIT)
    (c,) = report.checks
    assert c.mark == FAIL and "no user" in c.detail and "useradd" in c.todo


def test_the_shipped_unit_names_its_user_groups_and_runtime_directory():
    unit = Unit.read(Path(__file__).resolve().parents[1] / "systemd/robotd.service")
    assert unit.user == "robotd" and unit.runtime_directory == "robotd"
    assert set(unit.groups) == {"video", "gpio", "dialout", "i2c"}


class StillImu:
    """A live IMU at rest with a given bias: its readings arrive as soon as it is started."""

    chip, address, device, problem, closed = "MPU-6050", 0x68, "/dev/i2c-1", None, False

    def __init__(self, bias_dps: float, n: int = 300) -> None:
        self.bias, self.n = math.radians(bias_dps), n

    def start(self, callback) -> None:
        from robotd.estimator.imu import ImuSample

        for k in range(self.n):
            callback(ImuSample(k * 5_000_000, (0.001 * (-1) ** k, 0.0, self.bias), (0.0, 0.0, 9.81)))

    def close(self) -> None:
        self.closed = True


@pytest.mark.parametrize(("bias_dps", "mark"), [(0.4, PASS), (4.0, WARN)])
def test_the_gyro_bias_at_rest_warns_over_three_degrees_a_second(bias_dps, mark):
    report = Report(io.StringIO())
    imu = StillImu(bias_dps)
    doctor_devices.check_imu(report, parse({"imu": {"driver": "i2c"}}), imu, 0.01, failed=False)
    checks = {c.name: c for c in report.checks}
    assert checks["IMU answers WHO_AM_I"].mark == PASS and "MPU-6050 at 0x68" in checks["IMU answers WHO_AM_I"].detail
    assert checks["IMU readings"].mark == PASS
    bias = checks["IMU bias at rest"]
    assert bias.mark == mark and f"z {bias_dps:+.2f} °/s" in bias.detail
    assert imu.closed


def test_sharpness_falls_with_defocus_under_the_threshold():
    import cv2

    from robotd.hardware.sim import SimRig
    from robotd.sim.simulate import SimSpec

    frame = SimRig(SimSpec("straight-1m", textures=("camera",))).renderer.render(0.5)
    sharp = sharpness(frame)
    blurred = sharpness(cv2.GaussianBlur(frame, (0, 0), 3.0))
    assert sharp > SHARPNESS_MIN > blurred
    assert sharpness(frame // 2) == pytest.approx(sharp, rel=0.1)  # detail, not light


def test_the_simulated_camera_follows_the_led_and_the_daemons_loop_brings_it_into_the_band():
    import numpy as np

    from robotd.daemon.drivers import build_drivers
    from robotd.hardware.sim import light_at

    cfg = parse({"camera": {"driver": "sim", "fps": 60, "sim": {"scenario": "straight-1m", "all_effects": False}},
                 "encoder": {"driver": "none"}, "illuminator": {"mock": True}})  # fmt: skip
    with build_drivers(cfg) as d:
        led, cam = d.illuminator, d.camera
        buf = np.empty((cam.height, cam.width), np.uint8)
        cam.open()
        cam.read_into(buf)
        dark = float(buf.mean())
        led.on()
        cam.read_into(buf)
        lit = float(buf.mean())
        assert lit / dark == pytest.approx(light_at(cfg.illuminator.start_duty) / light_at(0.0), rel=0.05)
        lo, hi = cfg.illuminator.band
        for _ in range(30):  # the daemon's loop, one step per frame
            cam.read_into(buf)
            led.update(float(buf.mean()))
        assert lo <= float(buf.mean()) <= hi and led.duty <= cfg.illuminator.max_duty


# -- the robot's own drivers: picamera2 (a stand-in module), the LED and the ACE-128 on gpiozero's MockFactory pins --
class BenchCamera:
    """picamera2's Picamera2 as robotd uses it, over a textured floor lit by the LED on the mock pin: the frames'
    brightness is the pin's duty (plus a little ambient light), 30 frames a second, SensorTimestamp on
    CLOCK_MONOTONIC."""

    factory = None  # the MockFactory whose LED pin lights the floor
    sensor_modes = ({"size": (640, 480), "fps": 58.92, "bit_depth": 10},)

    def __init__(self):
        import numpy as np

        rng = np.random.default_rng(3)
        self.floor = np.clip(rng.normal(0.5, 0.2, (240, 320)), 0, 1)
        self.next_ns = 0

    def create_video_configuration(self, **kw):
        return kw

    def configure(self, cfg):
        pass

    def start(self):
        import time

        self.next_ns = time.monotonic_ns()

    def captured_request(self):
        import contextlib
        import time

        import numpy as np

        cam = self
        delay = (cam.next_ns - time.monotonic_ns()) / 1e9
        if delay > 0:
            time.sleep(delay)
        t_ns, cam.next_ns = cam.next_ns, cam.next_ns + 33_333_333
        duty = float(self.factory.pin(18).state)
        y = np.clip(self.floor * 300.0 * (0.05 + duty), 0, 255).astype(np.uint8)

        class Request:
            def make_array(self, name):
                return np.vstack([y, np.zeros((120, 320), np.uint8)])  # the Y plane, U and V below

            def get_metadata(self):
                return {"SensorTimestamp": t_ns}

        return contextlib.nullcontext(Request())

    def stop(self):
        pass

    def close(self):
        pass


PINS = [5, 6, 12, 13, 16, 19, 20, 26]


@pytest.fixture
def bench_robot(monkeypatch, tmp_path):
    """A config for the robot's own drivers, with picamera2 and the pins faked; yields (config, factory)."""
    import importlib.machinery
    import types

    from gpiozero import Device
    from gpiozero.pins.mock import MockFactory, MockPWMPin

    module = types.ModuleType("picamera2")
    module.__spec__ = importlib.machinery.ModuleSpec("picamera2", None)
    module.Picamera2 = BenchCamera
    monkeypatch.setitem(sys.modules, "picamera2", module)
    factory = MockFactory(pin_class=MockPWMPin)
    monkeypatch.setattr(Device, "pin_factory", factory)
    monkeypatch.setattr(BenchCamera, "factory", factory)
    doc = {"camera": {"driver": "picamera2", "fps": 30, "sensor_size": [640, 480]},
           "encoder": {"driver": "gpio", "pins": PINS, "poll_hz": 500},
           "illuminator": {"pin": 18, "band": [100, 140], "max_duty": 0.8, "start_duty": 0.3},
           "control": {"socket": None}, "zenoh": loopback_config()}  # fmt: skip
    path = tmp_path / "config.yaml"
    path.write_text(yaml.safe_dump(doc))
    yield path, factory
    Device.pin_factory = None


def turning_wheel(factory, *, broken_contact: int | None = None):
    """A hand turning the wheel on the ACE-128's mock pins (contacts close to ground: a closed one reads low), one
    position every 5 ms, until the returned event is set."""
    import threading

    from robotd.hardware import ace128

    stop = threading.Event()

    def turn() -> None:
        position = 0
        while not stop.wait(0.005):
            reading = ace128.encode(position)
            if broken_contact is not None:
                reading &= ~(1 << broken_contact)  # that wire is off: its contact never reads closed
            for k, pin in enumerate(PINS):
                (factory.pin(pin).drive_low if reading >> k & 1 else factory.pin(pin).drive_high)()
            position += 1

    threading.Thread(target=turn, daemon=True).start()
    return stop


def test_the_robots_own_drivers_pass_on_a_bench_with_the_wheel_turned(bench_robot):
    config, factory = bench_robot
    stop = turning_wheel(factory)
    try:
        out = io.StringIO()
        code = doctor.run(config, SECONDS, out, unit=NO_UNIT, pin_factory=factory)
    finally:
        stop.set()
    checks = checks_of(out.getvalue())
    for name in ("LED opens", "camera opens", "frame rate", "frame timestamps increase", "LED follows its duty",
                 "LED band reachable", "image sharpness", "encoder codes valid", "encoder turns",
                 "zenoh opens"):  # fmt: skip
        assert checks[name][0] == PASS, (name, out.getvalue())
    assert "asked 30" in checks["frame rate"][1]
    # Off the robot there is no robotd user: the one failure, naming the groups these drivers need.
    assert checks["unit's groups"][0] == FAIL and code == EXIT_UNAVAILABLE
    assert "--groups gpio,video" in out.getvalue()
    assert factory.pin(18).state == 0.0  # the LED is left dark


def test_a_wire_off_the_encoder_gives_invalid_codes(bench_robot):
    config, factory = bench_robot
    stop = turning_wheel(factory, broken_contact=2)
    try:
        code, checks = run_doctor(config)
    finally:
        stop.set()
    mark, text = checks["encoder codes valid"]
    assert mark == FAIL and "invalid of" in text and code == EXIT_UNAVAILABLE


def test_without_picamera2_the_encoder_on_the_robots_wiring_is_still_checked(bench_robot, monkeypatch):
    config, factory = bench_robot
    monkeypatch.setitem(sys.modules, "picamera2", None)  # not installed: imports of it fail
    stop = turning_wheel(factory)
    try:
        code, checks = run_doctor(config)
    finally:
        stop.set()
    mark, text = checks["camera opens"]
    assert mark == FAIL and "picamera2 is not installed" in text and code == EXIT_UNAVAILABLE
    assert checks["frame rate"][0] == SKIP
    assert checks["LED opens"][0] == PASS and checks["encoder turns"][0] == PASS


def test_a_serial_encoder_and_the_imu_on_its_port_are_watched_together(tmp_path):
    """The microcontroller's $ACE and $IMU lines on a pty: the IMU's window needs the encoder's thread running."""
    import os
    import pwd
    import threading

    from robotd.hardware.encoder import format_imu_line, format_line

    master, slave = os.openpty()
    stop = threading.Event()

    def microcontroller() -> None:  # a wheel turned by hand, a gyro at rest with a 0.5 °/s bias on z
        k = 0
        while not stop.wait(0.004):
            os.write(master, format_line(k % 65536, (k // 4) % 128))
            os.write(master, format_imu_line(k % 65536, (0.0, 0.0, math.radians(0.5)), (0.0, 0.0, 9.81)))
            k += 1

    config = sim_config(tmp_path, encoder={"driver": "serial", "port": os.ttyname(slave)}, imu={"driver": "serial"})
    import grp

    try:
        grp.getgrnam("dialout")
    except KeyError:
        os.close(master)
        os.close(slave)
        pytest.skip("this system has no dialout group")
    # The unit's user (this one) gets dialout for the serial port from the unit's SupplementaryGroups=.
    unit = Unit(None, user=pwd.getpwuid(os.getuid()).pw_name, groups=("dialout",))
    out = io.StringIO()
    writer = threading.Thread(target=microcontroller, daemon=True)
    writer.start()
    try:
        code = doctor.run(config, SECONDS, out, unit=unit)
    finally:
        stop.set()
        writer.join(timeout=5)  # before its descriptor closes: a write to a closed (or reused) fd otherwise
        os.close(master)
        os.close(slave)
    checks = checks_of(out.getvalue())
    assert code == EXIT_OK, out.getvalue()
    assert checks["unit's groups"][0] == PASS and "dialout" in checks["unit's groups"][1]
    assert checks["IMU answers WHO_AM_I"][0] == SKIP  # the microcontroller reads the chip
    assert checks["IMU readings"][0] == PASS
    mark, text = checks["IMU bias at rest"]
    assert mark == PASS and "z +0.50 °/s" in text
    assert checks["encoder codes valid"][0] == PASS and checks["encoder turns"][0] == PASS


def test_an_i2c_imu_answers_who_am_i_and_its_bias_at_rest_is_measured(tmp_path, monkeypatch):
    """The I²C driver itself, through build_drivers, on the fake smbus2 bus of tests/test_imu_drivers.py: an
    MPU-6050 at 0x68 whose gyro reads 131 counts on z at rest (2 °/s at ±500 °/s)."""
    from robotd.hardware import imu_i2c

    chip = FakeChip("mpu", 0x68)
    chip.live = True  # its outputs move by a count, as a measuring chip's do: not frozen
    chip.set_raw((0, 0, 131), (0, 0, 8192))
    world = FakeI2c({0x68: chip})
    monkeypatch.setattr(imu_i2c, "_smbus2", lambda: world.factory)
    code, checks = run_doctor(sim_config(tmp_path, imu={"driver": "i2c", "bus": 1}))
    mark, text = checks["IMU answers WHO_AM_I"]
    assert mark == PASS and text == "MPU-6050 at 0x68 on /dev/i2c-1"
    assert checks["IMU readings"][0] == PASS
    mark, text = checks["IMU bias at rest"]
    assert mark == PASS and "z +2.00 °/s" in text
    assert checks["unit's groups"][0] == FAIL and "--groups i2c" in checks["unit's groups"][1]  # no robotd user here
    assert code == EXIT_UNAVAILABLE


def test_seconds_must_be_positive(tmp_path, capsys):
    from robotd.cli import main
    from robotd.errors import EXIT_USAGE

    assert main(["doctor", "--config", str(sim_config(tmp_path)), "--seconds", "0"]) == EXIT_USAGE
    assert capsys.readouterr().err.strip() == "robotd doctor: --seconds must be a positive number of seconds, not 0.0"


def test_a_camera_that_stalls_fails_the_frame_rate_and_the_frame_checks_wait(tmp_path):
    stall = [{"at_s": 0.2, "kind": "stall", "duration_s": 5.0}]  # the camera.faults drill
    code, checks = run_doctor(sim_config(tmp_path, camera={"faults": stall}))
    assert code == EXIT_UNAVAILABLE
    mark, text = checks["frame rate"]
    assert mark == FAIL and "no frame for 1 s" in text and "ribbon" not in text  # a sim camera: no cable to check
    assert checks["LED follows its duty"][0] == SKIP and checks["image sharpness"][0] == SKIP
    assert checks["encoder turns"][0] == PASS  # the drive goes on without the frames


def test_the_encoder_s_stamps_are_checked_against_its_configured_latency():
    # A serial encoder on a pty (no low-latency mode there): its latency left at 0 is a warning that says how to
    # measure it; set, it passes. The GPIO encoder stamps its own reads; a replay's stamps are the recording's.
    import os

    from robotd.hardware.encoder import SerialAce128

    master, slave = os.openpty()
    enc = SerialAce128(os.ttyname(slave))
    enc.start(lambda sample: None)
    try:
        assert enc.connected.wait(5)
        for latency, mark in ((0.0, WARN), (0.012, PASS)):
            report = Report(io.StringIO())
            cfg = parse({"encoder": {"driver": "serial", "port": os.ttyname(slave), "latency_s": latency}})
            doctor_devices.check_encoder_stamps(report, cfg, enc)
            (check,) = report.checks
            assert check.mark == mark and "no low-latency mode" in check.detail, check.line()
            assert ("robotd calibrate" in check.todo) == (mark == WARN)
        assert "12.0 ms" in check.detail
    finally:
        enc.close()
        os.close(master)
        os.close(slave)
    for driver, mark in (("gpio", PASS), ("replay", SKIP)):
        report = Report(io.StringIO())
        doctor_devices.check_encoder_stamps(report, parse({"encoder": {"driver": driver}}), None)
        assert report.checks[0].mark == mark
    # A port that never opened is not said to lack low-latency mode: nothing is known of it.
    report = Report(io.StringIO())
    never = SerialAce128("/dev/robotd-test-no-such-port")
    doctor_devices.check_encoder_stamps(report, parse({"encoder": {"driver": "serial", "port": never.port}}), never)
    (check,) = report.checks
    assert check.mark == WARN and "the port did not open" in check.detail and "low-latency" not in check.detail
