"""The daemon's health: counters kept by the other parts, turned into a messages.Health once a period.

Each counter has one writer (the capture thread, the worker supervisor, the camera supervisor, the encoder
and IMU callbacks); the reporter only reads them. A part that misbehaves reports (state, reason) through a problem
source; the first source with a problem decides the state, so a failed worker outranks a stalled camera. An
encoder or IMU whose driver reports a problem (a port or bus that went away) makes an otherwise "ok" daemon
"degraded", the estimate going on without it. The frame rate is judged against the rate asked of the camera
(nominal_fps: picamera2's after the clamp to its sensor mode's maximum, a replay's recorded one), so a stock
camera asked for more than it can give is not "degraded" for delivering its most.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any, Protocol

import numpy as np

from robotd import __version__
from robotd.hardware.encoder import Encoder
from robotd.hardware.illuminator import Illuminator
from robotd.hardware.imu import Imu
from robotd.messages import Health, Mounts, Status

Problem = tuple[str, str]  # (health state, reason)
ProblemSource = Callable[[], Problem | None]


class HealthSink(Protocol):
    """Where health goes: the publisher's two methods that the reporter uses."""

    def publish_health(self, payload: str) -> None: ...

    def set_status(self, payload: str) -> None: ...


@dataclass
class Counters:
    frames_captured: int = 0
    frames_processed: int = 0
    # The capture thread counts frames it could not hand over, the worker supervisor the frames the worker lost
    # (overwritten in the ring, or in flight when it died).
    dropped_at_capture: int = 0
    dropped_in_worker: int = 0
    worker_restarts: int = 0
    camera_restarts: int = 0
    encoder_samples: int = 0
    imu_samples: int = 0
    slip_events: int = 0
    grey_level: float = 0.0
    flow_scale: float = 1.0
    gyro_bias_rps: float | None = None  # the filter's, from the worker's latest result
    started_ns: int = field(default_factory=time.monotonic_ns)

    @property
    def frames_dropped(self) -> int:
        return self.dropped_at_capture + self.dropped_in_worker


class LatencyWindow:
    """When each pose was published and how late it was, in arrays allocated once: nothing per frame."""

    def __init__(self, capacity: int = 4096) -> None:  # more than a second of frames at any camera rate
        self._t_ns = np.zeros(capacity, np.int64)
        self._ms = np.zeros(capacity, np.float64)
        self._n = 0

    def add(self, now_ns: int, latency_ms: float) -> None:
        i = self._n % len(self._t_ns)
        self._t_ns[i] = now_ns
        self._ms[i] = latency_ms
        self._n += 1

    def last_second(self, now_ns: int) -> np.ndarray:
        """The latencies (ms) of the poses published in the second before now_ns."""
        k = min(self._n, len(self._t_ns))
        t, ms = self._t_ns[:k], self._ms[:k]
        return ms[t >= now_ns - 1_000_000_000]


class HealthReporter:
    """Builds Health from the counters and the parts' problems; publish() sends it and refreshes the Status."""

    def __init__(self, *, robot_id: str, config: dict[str, Any], counters: Counters, window: LatencyWindow,
                 nominal_fps: float | Callable[[], float], illuminator: Illuminator, encoder: Encoder | None,
                 imu: Imu | None = None, problems: Sequence[ProblemSource] = (),
                 finished: Callable[[], bool] = lambda: False, mounts: Mounts | None = None) -> None:  # fmt: skip
        self.robot_id = robot_id
        self._config = config  # the effective configuration, as the status query shows it
        self._mounts = mounts
        self.counters = counters
        self.window = window
        # A callable is asked at every judgement: the rate a camera asks may be learnt only once it opens.
        self._nominal_fps = nominal_fps if callable(nominal_fps) else (lambda: nominal_fps)
        self._illuminator = illuminator
        self._encoder = encoder
        self._imu = imu
        self._problems = list(problems)
        self._finished = finished  # a replay that has ended is not "degraded" for its lack of frames
        self.sink: HealthSink | None = None
        self.last: Health | None = None

    @property
    def nominal_fps(self) -> float:
        return self._nominal_fps()

    def health(self, state: str | None = None) -> Health:
        now = time.monotonic_ns()
        lat = self.window.last_second(now)
        fps = float(len(lat))
        if not len(lat):
            lat = np.zeros(1)
        reason = ""
        if state is None:
            state = "ok"
            problem = next((p for p in (source() for source in self._problems) if p is not None), None)
            if problem is not None:
                state, reason = problem
            elif fps < 0.5 * (nominal := self.nominal_fps) and not self._finished():
                state, reason = "degraded", (f"{fps:.0f} frames a second, under half of the "
                                             f"{nominal:.1f} asked of the camera")  # fmt: skip
        enc = self._encoder.stats if self._encoder is not None else None
        if state == "ok" and self._encoder is not None and self._encoder.problem is not None:
            state, reason = "degraded", f"encoder: {self._encoder.problem}"
        imu = self._imu
        if state == "ok" and imu is not None and imu.problem is not None:
            state, reason = "degraded", f"imu: {imu.problem}"
        c = self.counters
        bias = c.gyro_bias_rps
        return Health(
            state=state,  # type: ignore[arg-type]
            t_ns=now,
            fps=fps,
            frames_dropped=c.frames_dropped,
            worker_restarts=c.worker_restarts,
            latency_ms_p50=round(float(np.percentile(lat, 50)), 3),
            latency_ms_p99=round(float(np.percentile(lat, 99)), 3),
            led_duty=round(self._illuminator.duty, 4),
            encoder_invalid=(enc.invalid + enc.bad_lines) if enc else 0,
            encoder_bad_lines=enc.bad_lines if enc else 0,
            encoder_lost_lines=enc.lost_lines if enc else 0,
            encoder_reconnects=enc.reconnects if enc else 0,
            uptime_s=round((now - c.started_ns) / 1e9, 3),
            frames=c.frames_processed,
            encoder_samples=c.encoder_samples,
            imu_samples=c.imu_samples,
            imu_errors=imu.stats.invalid if imu is not None else 0,
            gyro_bias_rps=None if bias is None else round(bias, 7),
            slip_events=c.slip_events,
            grey_level=round(c.grey_level, 2),
            flow_scale=round(c.flow_scale, 5),
            camera_restarts=c.camera_restarts,
            reason=reason,
        )

    def publish(self, state: str | None = None) -> Health:
        """Publishes the health now (and makes it the status query's answer); a no-op result before a sink."""
        h = self.health(state)
        self.last = h
        if self.sink is not None:
            self.sink.publish_health(h.model_dump_json())
            self.set_status(h)
        return h

    def set_status(self, health: Health | None) -> None:
        if self.sink is not None:
            status = Status(robot_id=self.robot_id, version=__version__, health=health, config=self._config,
                            mounts=self._mounts)  # fmt: skip
            self.sink.set_status(status.model_dump_json())
