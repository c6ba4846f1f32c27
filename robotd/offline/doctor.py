"""`robotd doctor`: every configured device opened in turn through the daemon's own drivers, one line per check.

Each line starts with a mark: ✔ passed, ✘ failed (followed by what to do), ! a warning that does not fail, – not
applicable to the configured drivers (skipped). The exit status is 0 when nothing failed, 69 (EX_UNAVAILABLE:
something needed is not there) when a check failed, 78 for an invalid configuration and 66 for a missing one, as
`check-config`. docs/doctor.md describes each check and what to do about each failure.

The devices come from robotd.daemon.drivers.build_drivers, as `robotd run` gets them; a device that will not build
is reported and replaced by its harmless stand-in (the LED on mock pins, no encoder, no IMU) so that the others are
still checked.
"""

from __future__ import annotations

import grp
import math
import os
import pwd
import queue
import stat
import sys
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, TextIO

import numpy as np

from robotd.config import Config
from robotd.errors import EXIT_OK, EXIT_UNAVAILABLE, ConfigError, RecordingError, RobotdError

PASS, FAIL, WARN, SKIP = "✔", "✘", "!", "–"

FPS_SHARE = 0.9  # the camera must deliver this share of the rate asked of it
LED_MOVES_MIN = 10.0  # grey levels the floor must brighten between LED off and on
SHARPNESS_MIN = 100.0  # below this the lens is out of focus or the floor too plain (docs/doctor.md)
TOO_DARK = 20.0  # mean grey below which focus cannot be judged
BIAS_WARN_DPS = 3.0  # a MEMS gyro's typical bias at power-on is 0.1-3 °/s
BIAS_MIN_SAMPLES = 100
INVALID_SHARE_MAX = 0.01  # invalid encoder codes tolerated (a contact bouncing between two codes)
SETTLE_FRAMES = 4  # picamera2 keeps 4 buffers: frames exposed before a duty change
MEAN_FRAMES = 3
LOOP_FRAMES_MAX = 90  # the illuminator's loop converges in a few frames; give up after this many
IN_BAND_FRAMES = 3
FIRST_FRAME_TIMEOUT_S = 5.0  # libcamera takes a moment to start streaming
FRAME_TIMEOUT_S = 1.0
# The installed unit, else the checkout's.
UNIT_FILES = (Path("/etc/systemd/system/robotd.service"),
              Path(__file__).resolve().parents[2] / "systemd/robotd.service")  # fmt: skip


@dataclass(frozen=True)
class Check:
    name: str
    mark: str
    detail: str
    todo: str = ""

    def line(self) -> str:
        return f"{self.mark} {self.name}: {self.detail}" + (f" → {self.todo}" if self.todo else "")


@dataclass
class Report:
    out: TextIO
    checks: list[Check] = field(default_factory=list)

    def add(self, name: str, mark: str, detail: str, todo: str = "") -> Check:
        c = Check(name, mark, " ".join(detail.split()), todo)
        self.checks.append(c)
        print(c.line(), file=self.out, flush=True)
        return c

    def ask(self, text: str) -> None:
        """A request to the person at the robot (turn the wheel, keep still): no mark, so it reads apart."""
        print(f"  … {text}", file=self.out, flush=True)

    @property
    def failed(self) -> list[Check]:
        return [c for c in self.checks if c.mark == FAIL]


def _say(e: BaseException) -> str:
    """A device's complaint as one sentence: robotd's own errors as they are, anything else with its type."""
    return str(e) if isinstance(e, RobotdError) else f"{type(e).__name__}: {e}"


# -- building the devices -----------------------------------------------------------------------------------------
def _device_of(e: BaseException) -> str | None:
    """Which device a build_drivers error is about, from the config key its sentence starts with."""
    if isinstance(e, RecordingError):
        return "camera"
    text = str(e)
    for device in ("illuminator", "camera", "encoder", "imu"):
        if text.startswith(device):
            return device
    return None


def _with(cfg: Config, section: str, **values: Any) -> Config:
    d = cfg.model_dump()
    d[section].update(values)
    return Config.model_validate(d)


STAND_INS = {  # what replaces a device that will not build, so that the others can still be checked
    "illuminator": ("illuminator", {"mock": True}),
    "encoder": ("encoder", {"driver": "none"}),
    "imu": ("imu", {"driver": "none"}),
}


def build_devices(cfg: Config, report: Report, *, pin_factory: Any = None) -> tuple[Any, set[str]]:
    """build_drivers(cfg), each device that will not build reported (✘) and stood in for; (Drivers or None when
    the camera itself will not build, the devices that failed)."""
    from robotd.daemon.drivers import build_drivers

    failed: set[str] = set()
    names = {"illuminator": "LED opens", "camera": "camera opens", "encoder": "encoder opens",
             "imu": "IMU answers WHO_AM_I"}  # fmt: skip
    for _ in range(len(names)):
        try:
            return build_drivers(cfg, pin_factory=pin_factory), failed
        except Exception as e:
            device = _device_of(e) or "camera"
            report.add(names[device], FAIL, _say(e), _camera_todo(cfg) if device == "camera" else "")
            failed.add(device)
            if device not in STAND_INS:
                return None, failed
            section, values = STAND_INS[device]
            cfg = _with(cfg, section, **values)
            if device == "encoder" and cfg.imu.driver == "serial":  # its $IMU lines come on the encoder's port
                cfg = _with(cfg, "imu", driver="none")
                failed.add("imu")
    return None, failed


# -- the camera and the LED ---------------------------------------------------------------------------------------
class CameraSilent(RuntimeError):
    pass


class FrameTap:
    """Reads the camera on its own thread, as the daemon's capture does, so that a camera that hangs cannot hang
    the doctor: next() waits with a timeout."""

    _END = object()

    def __init__(self, camera: Any) -> None:
        self.camera = camera
        self._frames: queue.Queue = queue.Queue()
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="doctor-camera", daemon=True)
        self.ended = False

    def start(self) -> None:
        self._thread.start()

    def _run(self) -> None:
        buf = np.empty((self.camera.height, self.camera.width), np.uint8)
        try:
            while not self._stop.is_set():
                t = self.camera.read_into(buf)
                if t is None:
                    break
                self._frames.put((int(t), buf.copy()))
        except Exception as e:  # a driver's failure reaches the doctor's thread as a value
            self._frames.put(e)
            return
        self._frames.put(self._END)

    def next(self, timeout_s: float = FRAME_TIMEOUT_S) -> tuple[int, np.ndarray] | None:
        """The next frame (t_ns, image); None once the camera has no more (a replay or simulated drive ended)."""
        if self.ended:
            return None
        try:
            item = self._frames.get(timeout=timeout_s)
        except queue.Empty:
            raise CameraSilent(f"no frame for {timeout_s:g} s") from None
        if item is self._END:
            self.ended = True
            return None
        if isinstance(item, Exception):
            self.ended = True
            raise item
        return item

    def drain(self) -> None:
        """Drops the frames already taken, so that the next ones are exposed after whatever changes now."""
        while True:
            try:
                item = self._frames.get_nowait()
            except queue.Empty:
                return
            if item is self._END or isinstance(item, Exception):
                self._frames.put(item)
                return

    def close(self) -> None:
        self._stop.set()
        try:
            self.camera.close()
        finally:
            self._thread.join(timeout=2.0)


def sharpness(image: np.ndarray) -> float:
    """Variance of the Laplacian at half resolution, the image scaled to a mean grey of 120 first, so that it
    measures detail rather than light; halving first keeps the sensor's noise from passing for detail."""
    import cv2

    f = image.astype(np.float32)
    m = float(f.mean())
    if m <= 0:
        return 0.0
    return float(cv2.Laplacian(cv2.pyrDown(f * (120.0 / m)), cv2.CV_32F).var())


def _mean_grey(tap: FrameTap, settle: int = SETTLE_FRAMES, n: int = MEAN_FRAMES) -> tuple[float, np.ndarray | None]:
    tap.drain()
    levels, last = [], None
    for _ in range(settle + n):
        got = tap.next()
        if got is None:
            break
        last = got[1]
        levels.append(float(last.mean()))
    if not levels:
        raise CameraSilent("the camera ended before the grey level could be measured")
    kept = levels[settle:] or levels[-1:]
    return sum(kept) / len(kept), last


def _camera_todo(cfg: Config) -> str:
    c = cfg.camera
    if c.driver == "picamera2":
        return ("check the ribbon cable (contacts towards the board's HDMI side), that `rpicam-hello --list-cameras` "
                "lists it and that no other program holds the camera")  # fmt: skip
    if c.driver == "replay":
        return "set camera.recording to a robotd recording"
    return "check camera.sim"


CAMERA_CHECKS = ("frame rate", "frame timestamps increase", "LED follows its duty", "LED band reachable",
                 "image sharpness")  # fmt: skip


def check_camera(report: Report, cfg: Config, drivers: Any, seconds: float, led_failed: bool) -> None:
    camera, led = drivers.camera, drivers.illuminator
    try:
        camera.open()
    except Exception as e:
        report.add("camera opens", FAIL, _say(e), _camera_todo(cfg))
        for name in CAMERA_CHECKS:
            report.add(name, SKIP, "skipped: the camera did not open")
        return
    report.add("camera opens", PASS, f"{cfg.camera.driver}, {camera.width}×{camera.height}")
    tap = FrameTap(camera)
    try:
        led.on()  # lit while the frames flow, as in the daemon
        tap.start()
        _frame_rate(report, cfg, tap, drivers.nominal_fps, seconds)
        _led_and_focus(report, cfg, tap, led, led_failed)
    finally:
        led.off()
        tap.close()


def _frame_rate(report: Report, cfg: Config, tap: FrameTap, asked_fps: float, seconds: float) -> None:
    t_ns: list[int] = []
    try:
        first = tap.next(FIRST_FRAME_TIMEOUT_S)
        if first is not None:
            t_ns.append(first[0])
            end = time.monotonic() + seconds
            while time.monotonic() < end:
                got = tap.next()
                if got is None:
                    break
                t_ns.append(got[0])
    except Exception as e:
        report.add("frame rate", FAIL, f"{_say(e)} after {len(t_ns)} frames", _camera_todo(cfg))
        report.add("frame timestamps increase", SKIP, "skipped: no frames to judge")
        return
    span_s = (t_ns[-1] - t_ns[0]) / 1e9 if len(t_ns) >= 2 else 0.0
    steps = np.diff(np.array(t_ns, dtype=np.int64))
    if span_s <= 0 or np.any(steps <= 0):
        report.add("frame rate", SKIP if len(t_ns) < 2 else FAIL, f"{len(t_ns)} frames, cannot be measured")
    else:
        fps = (len(t_ns) - 1) / span_s
        mark = PASS if fps >= FPS_SHARE * asked_fps else FAIL
        todo = "" if mark == PASS else (
            "the camera or this machine cannot keep up: lower camera.fps (the stock OV5647 driver gives 58.9 fps at "
            "640×480) or stop other load")  # fmt: skip
        report.add("frame rate", mark, f"{fps:.1f} fps over {span_s:.1f} s ({len(t_ns)} frames), asked {asked_fps:g}",
                   todo)  # fmt: skip
    if len(t_ns) < 2:
        report.add("frame timestamps increase", SKIP, "skipped: fewer than two frames")
    elif np.all(steps > 0):
        report.add("frame timestamps increase", PASS, f"{len(t_ns)} frames, steps {steps.min() / 1e6:.2f}–"
                   f"{steps.max() / 1e6:.2f} ms")  # fmt: skip
    else:
        k = int(np.argmax(steps <= 0))
        report.add("frame timestamps increase", FAIL, f"frame {k + 1}'s time is not after frame {k}'s "
                   f"({int(steps[k])} ns)",
                   "the camera's clock is broken: update the OS (libcamera) or report it")  # fmt: skip


def _led_and_focus(report: Report, cfg: Config, tap: FrameTap, led: Any, led_failed: bool) -> None:
    skip = None
    if cfg.camera.driver == "replay":
        skip = "replay: the LED cannot be judged (the frames were recorded)"
    elif led_failed:
        skip = "the LED did not open"
    elif cfg.illuminator.mock and cfg.camera.driver != "sim":
        skip = "illuminator.mock: true drives no LED"
    last: np.ndarray | None = None
    try:
        if skip is not None:
            report.add("LED follows its duty", SKIP, f"skipped: {skip}")
            report.add("LED band reachable", SKIP, f"skipped: {skip}")
            _, last = _mean_grey(tap, settle=0)
        else:
            last = _led_loop(report, cfg, tap, led)
    except Exception as e:
        report.add("LED follows its duty", FAIL, f"the camera stopped: {_say(e)}", _camera_todo(cfg))
    if last is None:
        report.add("image sharpness", SKIP, "skipped: no frame")
    elif float(last.mean()) < TOO_DARK:
        report.add("image sharpness", SKIP, f"skipped: the floor is too dark to judge (grey {last.mean():.0f})")
    else:
        s = sharpness(last)
        report.add("image sharpness", PASS if s >= SHARPNESS_MIN else FAIL,
                   f"{s:.0f} (variance of the Laplacian; in focus the simulator's floors give 220–2100, "
                   f"under {SHARPNESS_MIN:g} is out of focus or a plain floor)",
                   "" if s >= SHARPNESS_MIN else "turn the lens until the number peaks (run doctor again); "
                   "if it stays low, put the robot on a floor with texture")  # fmt: skip


def _led_loop(report: Report, cfg: Config, tap: FrameTap, led: Any) -> np.ndarray | None:
    """Grey level with the LED off, at start_duty, then after the daemon's own loop has run on the frames."""
    i = cfg.illuminator
    lo, hi = i.band
    led.off()
    grey_off, _ = _mean_grey(tap)
    led.on()
    grey_start, last = _mean_grey(tap)
    start_duty = led.duty
    tap.drain()
    in_band, grey = 0, grey_start
    for _ in range(LOOP_FRAMES_MAX):
        got = tap.next()
        if got is None:
            break
        last, grey = got[1], float(got[1].mean())
        in_band = in_band + 1 if lo <= grey <= hi else 0
        if in_band >= IN_BAND_FRAMES:
            break
        led.update(grey)
    duty = led.duty
    moved = max(grey_start, grey) - grey_off
    seen = f"grey {grey_off:.1f} with the LED off, {grey_start:.1f} at duty {start_duty:.2f}, {grey:.1f} at {duty:.2f}"
    if moved >= LED_MOVES_MIN:
        report.add("LED follows its duty", PASS, seen)
    else:
        report.add("LED follows its duty", FAIL, f"{seen}: the light does not follow the duty",
                   f"the LEDs give no light: check their supply, the MOSFET and its wire to GPIO {i.pin} "
                   "(illuminator.pin)")  # fmt: skip
    if in_band >= IN_BAND_FRAMES:
        report.add("LED band reachable", PASS, f"grey {grey:.1f} in [{lo:g}, {hi:g}] at duty {duty:.2f} "
                   f"(max_duty {i.max_duty:g})")  # fmt: skip
    elif grey < lo:
        report.add("LED band reachable", FAIL, f"grey {grey:.1f} at duty {duty:.2f} (max_duty {i.max_duty:g}) stays "
                   f"under the band [{lo:g}, {hi:g}]", "raise illuminator.max_duty if the LEDs stay cool, lower "
                   "illuminator.band, or lengthen camera.exposure_us / raise camera.analogue_gain")  # fmt: skip
    else:
        report.add("LED band reachable", FAIL, f"grey {grey:.1f} at duty {duty:.2f} stays over the band "
                   f"[{lo:g}, {hi:g}]", "shade the floor from daylight, shorten camera.exposure_us or lower "
                   "camera.analogue_gain, or raise illuminator.band")  # fmt: skip
    return last


# -- the IMU and the encoder --------------------------------------------------------------------------------------
def _collect(device: Any, seconds: float) -> list[Any]:
    got: list[Any] = []
    lock = threading.Lock()

    def keep(sample: Any) -> None:
        with lock:
            got.append(sample)

    device.start(keep)
    time.sleep(seconds)
    with lock:
        return list(got)


def check_imu(report: Report, cfg: Config, imu: Any, seconds: float, failed: bool) -> None:
    driver = cfg.imu.driver
    names = ("IMU answers WHO_AM_I", "IMU readings", "IMU bias at rest")
    if failed or imu is None:
        why = "the IMU did not open" if failed else (
            "imu.driver: none" if driver == "none" else "the recording has no imu.csv")  # fmt: skip
        for name in names[1:] if failed else names:
            report.add(name, SKIP, f"skipped: {why}")
        return
    chip = getattr(imu, "chip", None)
    if chip is not None:
        report.add(names[0], PASS, f"{chip} at 0x{imu.address:02X} on {imu.device}")
    else:
        report.add(names[0], SKIP, f"skipped: imu.driver: {driver} has no chip to ask")
    live = driver in ("i2c", "serial")
    if live:
        report.ask(f"keep the robot still for {seconds:g} s (the gyro's bias at rest)")
    try:
        samples = _collect(imu, seconds)
        problem = imu.problem
    except Exception as e:
        report.add(names[1], FAIL, _say(e))
        report.add(names[2], SKIP, "skipped: no readings")
        return
    finally:
        imu.close()
    if not samples:
        report.add(names[1], FAIL, f"no readings in {seconds:g} s" + (f": {problem}" if problem else ""),
                   "check the IMU's wiring and power (docs/imu.md)")  # fmt: skip
        report.add(names[2], SKIP, "skipped: no readings")
        return
    span_s = (samples[-1].t_ns - samples[0].t_ns) / 1e9
    rate = (len(samples) - 1) / span_s if span_s > 0 else float("nan")
    report.add(names[1], PASS if problem is None else FAIL, f"{len(samples)} in {seconds:g} s ({rate:.0f}/s)"
               + (f"; {problem}" if problem else ""), "" if problem is None else "docs/imu.md, faults")  # fmt: skip
    mean_dps = np.degrees(np.mean(np.array([s.gyro for s in samples], dtype=np.float64), axis=0))
    axes = f"x {mean_dps[0]:+.2f}, y {mean_dps[1]:+.2f}, z {mean_dps[2]:+.2f} °/s over {len(samples)} readings"
    if not live:
        report.add(names[2], SKIP, f"skipped: the {driver} robot is driving (mean rate {axes})")
    elif len(samples) < BIAS_MIN_SAMPLES:
        report.add(names[2], WARN, f"only {len(samples)} readings ({axes})", "run doctor with a longer --seconds")
    elif np.max(np.abs(mean_dps)) > BIAS_WARN_DPS:
        report.add(names[2], WARN, f"{axes}: over the typical {BIAS_WARN_DPS:g} °/s",
                   "the robot moved, or the chip is poor: keep it still and run again; the daemon learns the "
                   "bias at standstill, `robotd calibrate --imu` measures it")  # fmt: skip
    else:
        report.add(names[2], PASS, axes)


def check_encoder(report: Report, cfg: Config, encoder: Any, seconds: float, failed: bool) -> None:
    e = cfg.encoder
    names = ("encoder codes valid", "encoder turns")
    if failed or encoder is None:
        why = "the encoder did not open" if failed else (
            "encoder.driver: none" if e.driver == "none" else "the recording has no encoder.csv")  # fmt: skip
        for name in names:
            report.add(name, SKIP, f"skipped: {why}")
        return
    live = e.driver in ("gpio", "serial")
    if live:
        report.ask(f"turn the wheel by hand now, for {seconds:g} s")
    try:
        samples = _collect(encoder, seconds)
        stats, problem = encoder.stats, encoder.problem
    except Exception as ex:
        report.add(names[0], FAIL, _say(ex))
        report.add(names[1], SKIP, "skipped: no readings")
        return
    finally:
        encoder.close()
    where = {"gpio": f"the 8 wires on encoder.pins {e.pins}",
             "serial": f"the microcontroller on {e.port}"}.get(e.driver, "the recording")  # fmt: skip
    bad = stats.invalid + stats.bad_lines
    if not samples:
        report.add(names[0], FAIL, f"no readings in {seconds:g} s" + (f": {problem}" if problem else ""),
                   f"check {where}")  # fmt: skip
        report.add(names[1], SKIP, "skipped: no readings")
        return
    if bad > INVALID_SHARE_MAX * (len(samples) + bad):
        report.add(names[0], FAIL, f"{bad} invalid of {len(samples) + bad} readings",
                   f"check {where}: a wire off or in the wrong order reads codes the ACE-128 never gives")  # fmt: skip
    else:
        report.add(names[0], PASS, f"{len(samples)} readings, {bad} invalid")
    from robotd.estimator.wheel import WheelOdometer

    odo = WheelOdometer(e.wheel)
    counts = 0
    for s in samples:
        before = odo.count
        counts += abs(odo.update(s.position) - before)
    if counts > 0:
        report.add(names[1], PASS, f"{counts} counts ({counts * e.wheel.metres_per_count * 100:.1f} cm of wheel) "
                   f"in {seconds:g} s")  # fmt: skip
    else:
        report.add(names[1], FAIL, f"stayed at position {samples[0].position} for {seconds:g} s",
                   ("turn the wheel by hand while doctor watches; if it turned, " if live else "")
                   + "the encoder is stuck or its shaft coupling loose")  # fmt: skip


def check_live_devices(report: Report, cfg: Config, seconds: float) -> None:
    """The IMU and the encoder on the robot's own wiring, opened apart from a camera that did not build; the
    simulated and replayed ones share the camera's drive or recording, and wait for it."""
    from robotd.daemon.drivers import open_live_encoder, open_live_imu

    imu = encoder = None
    imu_failed = encoder_failed = False
    if cfg.imu.driver in ("i2c", "serial"):
        try:
            imu = open_live_imu(cfg)
        except Exception as e:
            report.add("IMU answers WHO_AM_I", FAIL, _say(e))
            imu_failed = True
    if cfg.encoder.driver in ("gpio", "serial"):
        try:
            encoder = open_live_encoder(cfg, imu)
        except Exception as e:
            report.add("encoder opens", FAIL, _say(e))
            encoder_failed = True
    try:
        if imu is not None or imu_failed or cfg.imu.driver == "none":
            check_imu(report, cfg, imu, seconds, imu_failed)
        else:
            for name in ("IMU answers WHO_AM_I", "IMU readings", "IMU bias at rest"):
                report.add(name, SKIP, f"skipped: imu.driver: {cfg.imu.driver} waits for the camera")
        if encoder is not None or encoder_failed or cfg.encoder.driver == "none":
            check_encoder(report, cfg, encoder, seconds, encoder_failed)
        else:
            for name in ("encoder codes valid", "encoder turns"):
                report.add(name, SKIP, f"skipped: encoder.driver: {cfg.encoder.driver} waits for the camera")
    finally:
        for device in (encoder, imu):
            if device is not None:
                device.close()


# -- zenoh, the control socket, the unit's user -------------------------------------------------------------------
def check_zenoh(report: Report, cfg: Config) -> None:
    from robotd.zenoh_config import describe, from_section

    try:
        import zenoh

        session = zenoh.open(from_section(cfg.zenoh))
    except ConfigError as e:
        report.add("zenoh opens", FAIL, str(e))
        return
    except Exception as e:
        report.add("zenoh opens", FAIL, f"cannot open a session: {describe(e)}",
                   "check zenoh.connect/listen endpoints and that the router is running")  # fmt: skip
        return
    try:
        zid = str(session.info.zid())
    finally:
        session.close()
    mode = cfg.zenoh.get("mode", "peer")
    report.add("zenoh opens", PASS, f"a {mode} session ({zid}), closed again")


@dataclass(frozen=True)
class Unit:
    """What the systemd unit says about the daemon's user and its directories."""

    path: Path | None
    user: str = "robotd"
    groups: tuple[str, ...] = ()
    runtime_directory: str | None = None

    @classmethod
    def read(cls, path: Path | None = None) -> Unit:
        for p in (path,) if path is not None else UNIT_FILES:
            if p is not None and p.is_file():
                keys: dict[str, str] = {}
                for line in p.read_text(encoding="utf-8").splitlines():
                    k, sep, v = line.strip().partition("=")
                    if sep and not k.startswith("#"):
                        keys[k.strip()] = v.strip()
                return cls(p, keys.get("User", "robotd"), tuple(keys.get("SupplementaryGroups", "").split()),
                           keys.get("RuntimeDirectory"))  # fmt: skip
        return cls(None)


def _writable_by(path: Path, user: pwd.struct_passwd | None) -> bool:
    if user is None:
        return os.access(path, os.W_OK | os.X_OK)
    st = path.stat()
    if user.pw_uid == 0:
        return True
    if st.st_uid == user.pw_uid:
        return bool(st.st_mode & stat.S_IWUSR and st.st_mode & stat.S_IXUSR)
    groups = {g.gr_gid for g in grp.getgrall() if user.pw_name in g.gr_mem} | {user.pw_gid}
    if st.st_gid in groups:
        return bool(st.st_mode & stat.S_IWGRP and st.st_mode & stat.S_IXGRP)
    return bool(st.st_mode & stat.S_IWOTH and st.st_mode & stat.S_IXOTH)


def _user(name: str) -> pwd.struct_passwd | None:
    try:
        return pwd.getpwnam(name)
    except KeyError:
        return None


def check_control_socket(report: Report, cfg: Config, unit: Unit) -> None:
    sock = cfg.control.socket
    if sock is None:
        report.add("control socket", SKIP, "skipped: control.socket: null")
        return
    d = Path(sock).parent
    if unit.runtime_directory and d == Path("/run") / unit.runtime_directory:
        report.add("control socket", PASS, f"{d} is made for the daemon by systemd (RuntimeDirectory= in {unit.path})")
        return
    user = _user(unit.user)
    who = unit.user if user is not None else "this user"
    if not d.is_dir():
        report.add("control socket", FAIL, f"{d} does not exist",
                   f"create it, writable by {who}, or set control.socket (null: no socket)")  # fmt: skip
    elif not _writable_by(d, user):
        report.add("control socket", FAIL, f"{d} is not writable by {who}",
                   f"chown {unit.user} {d}, or set control.socket")  # fmt: skip
    else:
        report.add("control socket", PASS, f"{d} is writable by {who}")


def needed_groups(cfg: Config) -> dict[str, str]:
    """The groups whose devices the configured drivers open, each with the config key that needs it."""
    need = {}
    if cfg.camera.driver == "picamera2":
        need["video"] = "camera.driver: picamera2"
    if not cfg.illuminator.mock:
        need["gpio"] = "the LED (illuminator.mock: false)"
    if cfg.encoder.driver == "gpio":
        need["gpio"] = "encoder.driver: gpio"
    if cfg.encoder.driver == "serial":
        need["dialout"] = f"encoder.driver: serial ({cfg.encoder.port})"
    if cfg.imu.driver == "i2c":
        need["i2c"] = f"imu.driver: i2c (/dev/i2c-{cfg.imu.bus})"
    return need


def check_groups(report: Report, cfg: Config, unit: Unit) -> None:
    need = needed_groups(cfg)
    if not need:
        report.add("unit's groups", SKIP, "skipped: the configured drivers open no device nodes (sim, replay, "
                   "mock pins)")  # fmt: skip
        return
    user = _user(unit.user)
    if user is None:
        report.add("unit's groups", FAIL, f"no user {unit.user} (User= in {unit.path or 'the unit'})",
                   f"sudo useradd --system --home /var/lib/robotd --groups {','.join(sorted(need))} "
                   f"{unit.user}")  # fmt: skip
        return
    missing_groups, without = [], []
    for g in sorted(set(need) | set(unit.groups)):
        try:
            gr = grp.getgrnam(g)
        except KeyError:
            missing_groups.append(g)
            continue
        if g in need and not (user.pw_name in gr.gr_mem or gr.gr_gid == user.pw_gid or g in unit.groups):
            without.append(g)
    if missing_groups:
        report.add("unit's groups", FAIL, f"no group {', '.join(missing_groups)} on this system",
                   "systemd will not start a unit whose SupplementaryGroups= names a group that does not exist: "
                   "create it (sudo groupadd) or take it out of the unit")  # fmt: skip
    elif without:
        report.add("unit's groups", FAIL, f"{unit.user} is not in {', '.join(without)}, which "
                   + "; ".join(need[g] for g in without) + " needs",
                   f"sudo usermod -aG {','.join(without)} {unit.user}")  # fmt: skip
    else:
        report.add("unit's groups", PASS, f"{unit.user} has {', '.join(sorted(need))}")


# -- the whole round ----------------------------------------------------------------------------------------------
def run(config: str | Path, seconds: float, out: TextIO, *, unit: Unit | None = None,
        pin_factory: Any = None) -> int:  # fmt: skip
    """Every check in turn, one line each on `out`; the exit status."""
    from robotd import config as config_mod

    report = Report(out)
    try:
        cfg = config_mod.load(config)
    except ConfigError as e:
        report.add("config valid", FAIL, str(e), "fix it; `robotd check-config` says the same")
        return e.exit_code
    led = "on mock pins" if cfg.illuminator.mock else f"on GPIO {cfg.illuminator.pin}"
    report.add("config valid", PASS, f"{config} (camera {cfg.camera.driver}, encoder {cfg.encoder.driver}, "
               f"imu {cfg.imu.driver}, LED {led})")  # fmt: skip
    drivers, failed = build_devices(cfg, report, pin_factory=pin_factory)
    if "illuminator" not in failed:  # built first, so it opened even when the camera did not
        mock = cfg.illuminator.mock
        report.add("LED opens", SKIP if mock and cfg.camera.driver != "sim" else PASS,
                   f"GPIO {cfg.illuminator.pin}" + (" on gpiozero's mock pins" if mock else ""))  # fmt: skip
    if drivers is None:
        for name in CAMERA_CHECKS:
            report.add(name, SKIP, "skipped: the camera's driver did not build")
        check_live_devices(report, cfg, seconds)
    else:
        with drivers:
            check_camera(report, cfg, drivers, seconds, "illuminator" in failed)
            check_imu(report, cfg, drivers.imu, seconds, "imu" in failed)
            check_encoder(report, cfg, drivers.encoder, seconds, "encoder" in failed)
    check_zenoh(report, cfg)
    unit = unit if unit is not None else Unit.read()
    check_control_socket(report, cfg, unit)
    check_groups(report, cfg, unit)
    bad = report.failed
    if bad:
        print(f"doctor: {len(bad)} of {len(report.checks)} checks failed: {', '.join(c.name for c in bad)}", file=out)
        return EXIT_UNAVAILABLE
    print(f"doctor: all {len(report.checks)} checks passed or do not apply; the robot is ready for "
          "`systemctl enable --now robotd`", file=out)  # fmt: skip
    return EXIT_OK


def main(args: Any) -> int:
    if not (args.seconds > 0 and math.isfinite(args.seconds)):
        from robotd.errors import UsageError

        raise UsageError(f"--seconds must be a positive number of seconds, not {args.seconds}")
    return run(args.config, args.seconds, sys.stdout)
