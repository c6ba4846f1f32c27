"""IMU drivers that play samples instead of reading a chip: a recording's imu.csv (ReplayImu) and, through
ImuThread, the simulated drive's IMU (robotd/hardware/sim.py's SimImu).

Both meet the Imu Protocol of robotd/hardware/imu.py: a thread of their own that hands each ImuSample to a
callback on the time line of the frames they play beside, and an idempotent close().
"""

from __future__ import annotations

import time
from collections.abc import Callable

import numpy as np

from robotd.estimator.imu import ImuSample
from robotd.hardware.driver_thread import DriverThread
from robotd.hardware.imu import ImuStats


class ImuThread(DriverThread):
    """An IMU driver's thread (its life is DriverThread's): _run() calls _emit for each sample until _stop is
    set."""

    name = "imu"

    def __init__(self) -> None:
        super().__init__()
        self.stats = ImuStats()

    def _emit(self, sample: ImuSample) -> None:
        self.stats.samples += 1
        if self._callback is not None:
            self._callback(sample)

    def _wait_until(self, due_ns: int) -> bool:
        """Sleeps until CLOCK_MONOTONIC reaches due_ns (never wakes before it); False if close() came first."""
        while (delay := due_ns - time.monotonic_ns()) > 0:
            if self._stop.wait(delay / 1e9):
                return False
        return not self._stop.is_set()


class ReplayImu(ImuThread):
    """A recording's imu.csv played in real time, in step with the replay camera (and encoder) beside it.

    origin() gives the CLOCK_MONOTONIC time at which the replay began (the replay camera's, read when the IMU
    starts, after the camera has opened). loops and period_ns are the replay camera's: each pass is shifted by
    one period, and a pass ends one period after its first frame or its first sample, whichever is earlier
    (a recording's samples may begin before its first frame): a later sample is left to the next pass, whose
    first samples take over there, so times keep increasing, as ReplayEncoder does. Samples carry the
    recording's own times, or with monotonic=True (a replay camera whose frames are stamped on CLOCK_MONOTONIC,
    beside a live encoder) those times moved onto CLOCK_MONOTONIC as the frames are.
    """

    name = "imu-replay"

    def __init__(self, t_ns: np.ndarray, gyro: np.ndarray, accel: np.ndarray, *, rec_t0_ns: int,
                 origin: Callable[[], int], loops: int = 1, period_ns: int = 0,
                 monotonic: bool = False) -> None:  # fmt: skip
        super().__init__()
        self._t = [int(t) for t in t_ns]
        self._gyro = [tuple(g) for g in np.asarray(gyro, np.float64).tolist()]
        self._accel = [tuple(a) for a in np.asarray(accel, np.float64).tolist()]
        self._rec_t0, self._origin = rec_t0_ns, origin
        self._loops, self._period = loops, period_ns
        self._monotonic = monotonic

    def _run(self) -> None:
        mono_t0 = self._origin()
        to_clock = mono_t0 - self._rec_t0 if self._monotonic else 0
        start = min(self._rec_t0, self._t[0]) if self._t else self._rec_t0  # where a pass begins
        for k in range(self._loops):
            shift = k * self._period
            for t, g, a in zip(self._t, self._gyro, self._accel, strict=True):
                if k < self._loops - 1 and t - start >= self._period:
                    break  # the next pass's first sample is due before it: that pass starts there
                if not self._wait_until(mono_t0 + (t + shift - self._rec_t0)):
                    return
                self._emit(ImuSample(t + shift + to_clock, g, a))
