"""`robotd doctor`'s camera checks: it opens, delivers the asked rate with increasing timestamps, the LED moves the
floor's grey level and the daemon's own loop reaches the band, and the image is sharp."""

from __future__ import annotations

import queue
import threading
import time
from typing import Any

import numpy as np

from robotd.config import Config
from robotd.offline.doctor_report import FAIL, PASS, SKIP, Report, say

FPS_SHARE = 0.9  # the camera must deliver this share of the rate asked of it
LED_MOVES_MIN = 10.0  # grey levels the floor must brighten between LED off and on
SHARPNESS_MIN = 100.0  # below this the lens is out of focus or the floor too plain (docs/doctor.md)
TOO_DARK = 20.0  # mean grey below which focus cannot be judged
SETTLE_FRAMES = 4  # picamera2 keeps 4 buffers: frames exposed before a duty change
MEAN_FRAMES = 3
LOOP_FRAMES_MAX = 90  # the illuminator's loop converges in a few frames; give up after this many
IN_BAND_FRAMES = 3
FIRST_FRAME_TIMEOUT_S = 5.0  # libcamera takes a moment to start streaming
FRAME_TIMEOUT_S = 1.0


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


def camera_todo(cfg: Config) -> str:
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
        report.add("camera opens", FAIL, say(e), camera_todo(cfg))
        for name in CAMERA_CHECKS:
            report.add(name, SKIP, "skipped: the camera did not open")
        return
    report.add("camera opens", PASS, f"{cfg.camera.driver}, {camera.width}×{camera.height}")
    tap = FrameTap(camera)
    try:
        led.on()  # lit while the frames flow, as in the daemon
        tap.start()
        if _frame_rate(report, cfg, tap, drivers.nominal_fps, seconds):
            _led_and_focus(report, cfg, tap, led, led_failed)
        else:
            for name in CAMERA_CHECKS[2:]:
                report.add(name, SKIP, "skipped: no frames")
    finally:
        report.release("LED", led.off)
        report.release("camera", tap.close)


def _frame_rate(report: Report, cfg: Config, tap: FrameTap, asked_fps: float, seconds: float) -> bool:
    """The rate and the timestamps' order over `seconds` of frames; whether frames still flow."""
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
        report.add("frame rate", FAIL, f"{say(e)} after {len(t_ns)} frames", camera_todo(cfg))
        report.add("frame timestamps increase", SKIP, "skipped: no frames to judge")
        return False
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
    return not tap.ended


def _led_and_focus(report: Report, cfg: Config, tap: FrameTap, led: Any, led_failed: bool) -> None:
    skip = None
    if cfg.camera.driver == "replay":
        skip = "replay: the LED cannot be judged (the frames were recorded)"
    elif led_failed:
        skip = "the LED did not open"
    elif cfg.illuminator.mock and cfg.camera.driver != "sim":
        skip = "illuminator.mock: true drives no LED"
    last: np.ndarray | None = None
    if skip is not None:
        report.add("LED follows its duty", SKIP, f"skipped: {skip}")
        report.add("LED band reachable", SKIP, f"skipped: {skip}")
    try:
        last = _mean_grey(tap, settle=0)[1] if skip is not None else _led_loop(report, cfg, tap, led)
    except Exception as e:
        report.add("image sharpness" if skip is not None else "LED follows its duty", FAIL,
                   f"the camera stopped: {say(e)}", camera_todo(cfg))  # fmt: skip
        if skip is None:
            report.add("LED band reachable", SKIP, "skipped: no frames")
            report.add("image sharpness", SKIP, "skipped: no frames")
        return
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
    recent: list[float] = []  # the loop's last frames, to tell one that swings across the band
    for _ in range(LOOP_FRAMES_MAX):
        got = tap.next()
        if got is None:
            break
        last, grey = got[1], float(got[1].mean())
        recent = [*recent[-9:], grey]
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
    elif recent and min(recent) < lo and max(recent) > hi:
        report.add("LED band reachable", FAIL, f"the loop did not settle: grey swung from {min(recent):.1f} to "
                   f"{max(recent):.1f} across the band [{lo:g}, {hi:g}] (duty now {duty:.2f})",
                   "the frames answer the duty too late for the loop's gain: report it with this line; a wider "
                   "illuminator.band calms it")  # fmt: skip
    elif grey < lo:
        report.add("LED band reachable", FAIL, f"grey {grey:.1f} at duty {duty:.2f} (max_duty {i.max_duty:g}) stays "
                   f"under the band [{lo:g}, {hi:g}]", "raise illuminator.max_duty if the LEDs stay cool, lower "
                   "illuminator.band, or lengthen camera.exposure_us / raise camera.analogue_gain")  # fmt: skip
    else:
        report.add("LED band reachable", FAIL, f"grey {grey:.1f} at duty {duty:.2f} stays over the band "
                   f"[{lo:g}, {hi:g}]", "shade the floor from daylight, shorten camera.exposure_us or lower "
                   "camera.analogue_gain, or raise illuminator.band")  # fmt: skip
    return last
