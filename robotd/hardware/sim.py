"""Simulated hardware: a camera that renders the simulator's floor on the fly and the wheel encoder of the
same drive, on the daemon's CLOCK_MONOTONIC time line. Needs the `sim` extra (scikit-image).

Frames are rendered when due (at most `fps`); a renderer slower than that simply delivers fewer frames, each
stamped with its true capture time, as a slow camera would.
"""

from __future__ import annotations

import time

import numpy as np

from robotd.hardware.encoder import EncoderThread
from robotd.sim.simulate import SimSpec, build, encoder_positions


class SimRig:
    """One simulated drive shared by the camera and the encoder; the drive starts when the camera opens."""

    def __init__(self, spec: SimSpec) -> None:
        self.spec = spec
        self.drive, self.renderer = build(spec)
        self.camera_model = spec.camera_model()
        self.mono_t0_ns = 0

    def camera(self) -> SimCamera:
        return SimCamera(self)

    def encoder(self, rate_hz: float = 500.0) -> SimEncoder:
        return SimEncoder(self, rate_hz)


class SimCamera:
    def __init__(self, rig: SimRig) -> None:
        self.rig = rig
        self.width, self.height = rig.spec.width, rig.spec.height
        self._k = 0
        self.closed = False

    @property
    def mono_t0_ns(self) -> int:
        return self.rig.mono_t0_ns

    def open(self) -> None:
        self.rig.mono_t0_ns = time.monotonic_ns()
        self._k = 0

    def read_into(self, out: np.ndarray) -> int | None:
        rig = self.rig
        period_ns = int(1e9 / rig.spec.fps)
        due = rig.mono_t0_ns + self._k * period_ns
        now = time.monotonic_ns()
        if due > now:
            time.sleep((due - now) / 1e9)
        else:
            self._k = (now - rig.mono_t0_ns) // period_ns  # late: skip to the frame that is due now
            due = rig.mono_t0_ns + self._k * period_ns
        t = (due - rig.mono_t0_ns) / 1e9
        if t > rig.drive.duration_s:
            return None
        np.copyto(out, rig.renderer.render(t))
        self._k += 1
        return due

    def close(self) -> None:
        self.closed = True


class SimEncoder(EncoderThread):
    name = "encoder-sim"

    def __init__(self, rig: SimRig, rate_hz: float) -> None:
        super().__init__()
        self.rig = rig
        self._period = 1.0 / rate_hz

    def _run(self) -> None:
        rig = self.rig
        while not self._stop.wait(self._period):
            now = time.monotonic_ns()
            t = (now - rig.mono_t0_ns) / 1e9
            if t > rig.drive.duration_s:
                return
            self._emit(now, int(encoder_positions(rig.drive, np.array([t]), rig.spec)[0]))
