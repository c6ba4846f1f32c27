"""Simulated hardware: a camera that renders the simulator's floor on the fly, and the wheel encoder and the
IMU of the same drive, on the daemon's CLOCK_MONOTONIC time line. Needs the `sim` extra (scikit-image).

Frames are rendered when due (at most `fps`); a renderer slower than that simply delivers fewer frames, each
stamped with its true capture time, as a slow camera would. The IMU's samples are the simulator's own
(robotd/sim/imu.py, drawn once when the rig is built, exactly as `robotd simulate --imu` writes them), each
handed on when its time comes.

The floor is lit by the LEDs, plus a little ambient light leaking under the chassis: the simulated camera's grey
level is proportional to AMBIENT_LIGHT + (1 - AMBIENT_LIGHT) · duty / NOMINAL_DUTY, with the duty the LED's pin
is driven at (PWM averages to a light proportional to it). At duty 0.5, the default start_duty, frames are exactly
as `robotd simulate` renders them (the floors' mean grey ≈ 75), and the illuminator's loop lifts them into its
default band (100–140) at duty ≈ 0.7 (≈ 118 at the default max_duty 0.8). With the LED off they are ≈ 4.

Drills (camera.sim.faults, docs/doctor.md), for practice and for the tests of `robotd doctor`: `dead_led` leaves
the floor at the ambient light whatever the duty (a burnt-out LED string, a broken MOSFET or wire), `stuck_encoder`
reports the wheel's first position for ever (a seized encoder, a loose shaft coupling).
"""

from __future__ import annotations

import time
from collections.abc import Callable, Iterable

import numpy as np

from robotd.estimator.imu import ImuSample
from robotd.hardware.encoder import EncoderThread
from robotd.hardware.imu_playback import ImuThread
from robotd.sim.imu import ImuSamples, sample_imu
from robotd.sim.simulate import SimSpec, _substream, build, encoder_positions
from robotd.sim.trajectory import make_drive

AMBIENT_LIGHT = 0.05  # the floor's light with the LED off, as a share of its light at NOMINAL_DUTY
NOMINAL_DUTY = 0.5  # the duty at which the floor is as bright as the renderer's own brightness
FAULTS = ("dead_led", "stuck_encoder")


def light_at(duty: float) -> float:
    """The floor's light at an LED duty, relative to the renderer's brightness."""
    return AMBIENT_LIGHT + (1.0 - AMBIENT_LIGHT) * max(0.0, duty) / NOMINAL_DUTY


class SimRig:
    """One simulated drive shared by the camera, the encoder and (with spec.imu) the IMU; the drive starts when
    the camera opens. `faults` are drills from FAULTS."""

    def __init__(self, spec: SimSpec, faults: Iterable[str] = ()) -> None:
        self.spec = spec
        self.faults = frozenset(faults)
        if unknown := self.faults - set(FAULTS):
            raise ValueError(f"unknown simulated faults {sorted(unknown)}; known: {', '.join(FAULTS)}")
        motion = spec.chassis_motion(make_drive(spec.scenario, speed_scale=spec.speed_scale))
        self.drive, self.renderer = build(spec, motion)
        self.camera_model = spec.camera_model()
        # The simulator's IMU from its own seeded stream, as simulate() draws it: a live run and a recording of
        # the same spec hold the same readings.
        self.imu_samples: ImuSamples | None = None
        if spec.imu is not None:
            self.imu_samples = sample_imu(self.drive, spec.imu, motion, seed=_substream(spec.seed, 2))
        self.mono_t0_ns = 0

    def camera(self, duty: Callable[[], float] | None = None) -> SimCamera:
        """The camera; `duty()` is the LED's duty when a frame is taken (None: lit as `robotd simulate` renders)."""
        return SimCamera(self, duty)

    def encoder(self, rate_hz: float = 500.0) -> SimEncoder:
        return SimEncoder(self, rate_hz)

    def imu(self) -> SimImu:
        if self.imu_samples is None:
            raise ValueError("this simulated drive has no IMU (SimSpec.imu is None)")
        return SimImu(self)


class SimCamera:
    def __init__(self, rig: SimRig, duty: Callable[[], float] | None = None) -> None:
        self.rig = rig
        self._duty = duty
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
        np.copyto(out, rig.renderer.render(t, self._light()))
        self._k += 1
        return due

    def _light(self) -> float:
        if self._duty is None:
            return 1.0
        return AMBIENT_LIGHT if "dead_led" in self.rig.faults else light_at(self._duty())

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
        stuck = "stuck_encoder" in rig.faults
        first: int | None = None
        while not self._stop.wait(self._period):
            now = time.monotonic_ns()
            t = (now - rig.mono_t0_ns) / 1e9
            if t > rig.drive.duration_s:
                return
            position = int(encoder_positions(rig.drive, np.array([t]), rig.spec)[0])
            if stuck:
                first = position if first is None else first
                position = first
            self._emit(now, position)


class SimImu(ImuThread):
    """The simulated drive's IMU: each of its samples handed on when due, stamped on CLOCK_MONOTONIC from the
    camera's start (a late thread hands the overdue ones on at once, as a chip's FIFO would). A camera that
    reopens restarts the drive, and the IMU follows it from the sample due then."""

    name = "imu-sim"

    def __init__(self, rig: SimRig) -> None:
        super().__init__()
        assert rig.imu_samples is not None
        self.rig = rig
        s = rig.imu_samples
        offset_ns = np.round(s.stamp_s * 1e9).astype(np.int64)
        k = np.arange(len(offset_ns))
        self._offset_ns = (np.maximum.accumulate(offset_ns - k) + k).tolist()  # strictly increasing, as simulate()'s
        self._gyro = [tuple(g) for g in s.gyro.tolist()]
        self._accel = [tuple(a) for a in s.accel.tolist()]

    def _run(self) -> None:
        rig, offsets = self.rig, self._offset_ns
        while rig.mono_t0_ns == 0:  # the drive has not started: the camera has not opened yet
            if self._stop.wait(0.01):
                return
        t0 = rig.mono_t0_ns
        i = 0
        while i < len(offsets):
            if rig.mono_t0_ns != t0:  # the camera reopened: the drive starts again from now
                t0 = rig.mono_t0_ns
                i = int(np.searchsorted(offsets, time.monotonic_ns() - t0))
                continue
            if not self._wait_until(t0 + offsets[i]):
                return
            if rig.mono_t0_ns != t0:
                continue
            self._emit(ImuSample(t0 + offsets[i], self._gyro[i], self._accel[i]))
            i += 1
