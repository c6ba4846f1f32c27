"""Camera drivers behind one small interface: open(), read_into(out) → t_ns or None at the end, close().

read_into copies the frame straight into the caller's buffer (a shared-memory ring slot), so the driver can
release its own buffer at once. The timestamp is the capture time of the frame on CLOCK_MONOTONIC (the
sensor's, not the arrival time); replay keeps the recording's own times.
"""

from __future__ import annotations

import contextlib
import logging
import time
from typing import Any, Protocol, runtime_checkable

import numpy as np

log = logging.getLogger(__name__)


@runtime_checkable
class Camera(Protocol):
    """A camera driver: open() may be called again after close() (the daemon restarts a camera that fails)."""

    width: int
    height: int

    def open(self) -> None: ...

    def read_into(self, out: np.ndarray) -> int | None: ...

    def close(self) -> None: ...


class CameraError(RuntimeError):
    """The camera cannot be opened or has stopped delivering frames."""


def replay_period_ns(t_ns: list[int]) -> int:
    """How long one pass of a looped replay lasts: the recording's span plus one frame interval."""
    if len(t_ns) < 2:
        return 1_000_000
    return t_ns[-1] - t_ns[0] + (t_ns[-1] - t_ns[0]) // (len(t_ns) - 1)


class ReplayCamera:
    """A recording's frames, paced in real time by their timestamps (from open() on).

    Frames of a memory-mapped recording are read from the file straight into the caller's buffer rather than
    through the mapping, so the daemon's resident memory stays what it would be with a real camera instead of
    growing with every page of the recording it has touched.
    """

    def __init__(self, frames: np.ndarray, t_ns: np.ndarray, *, realtime: bool = True, loops: int = 1,
                 monotonic: bool = False) -> None:  # fmt: skip
        self._frames, self._t = frames, [int(t) for t in t_ns]
        self.height, self.width = frames.shape[1:]
        self.realtime = realtime
        # Played `loops` times (soak tests), each pass's times shifted by one period so they keep increasing.
        self.loops = loops
        self.period_ns = replay_period_ns(self._t)
        # The recording's own times (replayed with its encoder.csv), or CLOCK_MONOTONIC's, like a live camera's
        # (replayed beside a live encoder, whose samples carry that clock).
        self.monotonic = monotonic
        self._i = 0
        self.mono_t0_ns = 0
        self._file = None
        self.closed = False

    def open(self) -> None:
        now = time.monotonic_ns()
        if self._i == 0:
            self.mono_t0_ns = now
        else:  # reopened after a fault: go on from the next frame, due now
            self.mono_t0_ns = now - (self._time_of(self._i) - self._t[0])
        self.closed = False
        path = getattr(self._frames, "filename", None)
        if path is not None and self._frames.flags.c_contiguous:
            self._file = open(path, "rb", buffering=0)  # noqa: SIM115 - closed in close()

    def _time_of(self, k: int) -> int:
        """The recording's time of the k-th frame played, each pass shifted by one period."""
        n = len(self._t)
        return self._t[k % n] + (k // n) * self.period_ns

    def read_into(self, out: np.ndarray) -> int | None:
        n = len(self._t)
        if self._i >= n * self.loops:
            return None
        i = self._i % n
        t = self._time_of(self._i)
        if self.realtime:
            delay = (self.mono_t0_ns + (t - self._t[0]) - time.monotonic_ns()) / 1e9
            if delay > 0:
                time.sleep(delay)
        if self._file is not None and out.flags.c_contiguous:
            size = self.height * self.width
            self._file.seek(self._frames.offset + i * size)
            if self._file.readinto(memoryview(out).cast("B")) != size:
                raise CameraError(f"{self._file.name}: frame {i} is truncated")
        else:
            np.copyto(out, self._frames[i])
        self._i += 1
        return t + (self.mono_t0_ns - self._t[0]) if self.monotonic else t

    def close(self) -> None:
        self.closed = True
        if self._file is not None:
            self._file.close()
            self._file = None


def fastest_rate(sensor_modes: list[dict[str, Any]], sensor_size: tuple[int, int] | None) -> float | None:
    """The highest frame rate among picamera2's `sensor_modes` of that size (of any size when None); None when
    no mode has that size (libcamera then picks the nearest, whose rate is its own business)."""
    rates = [float(m["fps"]) for m in sensor_modes
             if m.get("fps") and (sensor_size is None or tuple(m.get("size", ())) == tuple(sensor_size))]  # fmt: skip
    return max(rates) if rates else None


class Picamera2Camera:
    """The OV5647 through picamera2 (Raspberry Pi OS only; imported when opened, never before).

    The Y plane of a YUV420 stream at the configured size, fixed exposure and analogue gain (auto-exposure
    off, so it does not fight the illuminator's loop), the frame rate through FrameDurationLimits, and the
    request's SensorTimestamp (moved from the first row to the middle one by half the readout). Requests are
    released as soon as the frame is copied out.

    A rate the sensor mode cannot deliver (the stock driver's 640×480 mode tops out at 58.92 fps; the QVGA
    120 fps of the data sheet was never implemented) is asked at the mode's maximum instead, with a log line:
    `asked_fps` is the rate asked of the camera, which the daemon's health judges the frames against.
    """

    def __init__(
        self,
        width: int,
        height: int,
        fps: float,
        *,
        exposure_us: int,
        analogue_gain: float,
        sensor_size: tuple[int, int] | None = None,
        buffer_count: int = 4,
        readout_s: float = 0.0,
    ) -> None:
        self.width, self.height, self.fps = width, height, fps
        # libcamera's SensorTimestamp is the first row's ("the time when the first row of the image sensor active
        # array is exposed"); the camera model times rows from the middle one (CameraModel.row_time_offsets_s), as
        # the simulator stamps its frames. Half the rolling shutter's readout moves the one to the other. Whether
        # the first row's stamp is its exposure's start (libcamera's words) or its readout's (the frame-start
        # interrupt) differs by the exposure (±exposure/2 about its middle): that, and any other offset between the
        # camera's clock and the wheel's or the IMU's, is in the latencies `robotd calibrate` measures.
        self.stamp_offset_ns = round(readout_s / 2 * 1e9)
        self.asked_fps = fps  # fps, or the sensor mode's maximum once the camera has told it
        self._modes_read = False  # listing them configures every mode: once (probe or first open) is enough
        self.exposure_us, self.analogue_gain = exposure_us, analogue_gain
        self.sensor_size = sensor_size
        self.buffer_count = buffer_count
        self._cam: Any = None
        self.closed = False

    NOT_INSTALLED = ("picamera2 is not installed; on Raspberry Pi OS install python3-picamera2 (robotd's `pi` "
                     "extra), elsewhere use the replay or sim camera driver")  # fmt: skip

    @staticmethod
    def installed() -> bool:
        """Whether picamera2 can be imported here, found without importing it (that would start libcamera)."""
        import importlib.util

        try:
            return importlib.util.find_spec("picamera2") is not None
        except ValueError:  # sys.modules["picamera2"] is None: imports of it are blocked
            return False

    def _clamp_rate(self, cam: Any) -> None:
        """asked_fps from the configured rate and the sensor mode's maximum, which picamera2 reports; learnt
        once, so a restarted camera neither lists the modes again nor repeats the warning."""
        if self._modes_read:
            return
        try:
            modes = list(cam.sensor_modes)
        except Exception as e:  # an old picamera2, a driver that lists no modes: ask for the rate as configured
            log.debug("camera: no sensor modes (%s); asking %.2f fps as configured", e, self.fps)
            return
        self._modes_read = True
        top = fastest_rate(modes, self.sensor_size)
        if top is None:
            log.warning("camera: no sensor mode is %s (picamera2 lists %s); asking %.2f fps as configured",
                        self.sensor_size, [tuple(m.get("size", ())) for m in modes], self.fps)  # fmt: skip
            return
        asked = min(self.fps, top)
        if asked < self.fps:
            size = self.sensor_size
            where = f"the {size[0]}×{size[1]} sensor mode" if size else "the fastest sensor mode"
            log.warning("camera: camera.fps %.2f is more than %s delivers; asking its maximum, %.2f fps",
                        self.fps, where, top)  # fmt: skip
        self.asked_fps = asked

    def probe(self) -> float:
        """Opens the camera just long enough to learn the rate it will be asked (asked_fps), and returns it; the
        configured rate if the camera cannot be opened now (open() will say why, and retries)."""
        try:
            from picamera2 import Picamera2

            cam = Picamera2()
        except Exception as e:
            log.debug("camera: cannot probe its sensor modes (%s)", e)
            return self.asked_fps
        try:
            self._clamp_rate(cam)
        finally:
            with contextlib.suppress(Exception):
                cam.close()
        return self.asked_fps

    def open(self) -> None:
        try:
            from picamera2 import Picamera2
        except ImportError as e:
            raise CameraError(self.NOT_INSTALLED) from e
        cam = None
        try:
            cam = Picamera2()
            self._clamp_rate(cam)  # before configure(): picamera2 lists the modes by configuring each
            frame_us = round(1e6 / self.asked_fps)
            sensor = {"output_size": self.sensor_size} if self.sensor_size else {}
            config = cam.create_video_configuration(
                main={"size": (self.width, self.height), "format": "YUV420"},
                sensor=sensor,
                controls={
                    "FrameDurationLimits": (frame_us, frame_us),
                    "AeEnable": False,
                    "ExposureTime": int(self.exposure_us),
                    "AnalogueGain": float(self.analogue_gain),
                },
                buffer_count=self.buffer_count,
            )
            cam.configure(config)
            cam.start()
        except Exception as e:  # libcamera reports busy or missing cameras as assorted errors
            if cam is not None:  # it holds the camera even when configure or start failed: every retry would be busy
                with contextlib.suppress(Exception):
                    cam.close()
            raise CameraError(f"cannot open the camera: {e}") from e
        self._cam = cam
        self.closed = False

    def read_into(self, out: np.ndarray) -> int | None:
        if self._cam is None:
            raise CameraError("the camera is not open")
        with self._cam.captured_request() as request:
            # YUV420 is one buffer, the Y plane first; rows may be padded beyond the width.
            y = request.make_array("main")
            np.copyto(out, y[: self.height, : self.width])
            t_ns = int(request.get_metadata()["SensorTimestamp"]) + self.stamp_offset_ns
        return t_ns

    def close(self) -> None:
        self.closed = True  # open() may start it again (after a fault)
        if self._cam is not None:
            try:
                self._cam.stop()
            finally:
                self._cam.close()
                self._cam = None
