"""Online scale: how far the wheel says the robot went against how far the floor's flow says, on straight,
well-seen, slip-free stretches. Their ratio is the flow's scale error — the camera height the flow's metres
rest on changes with load and tyres, while the wheel's circumference does not — so it is what the flow's
distances are multiplied by when online scale is on (estimator.online_scale; off by default).

The ratio is taken over whole windows of floor travelled, with the flow's distance read at the wheel sample's
own time (the samples arrive some milliseconds late), smoothed, and bounded.
"""

from __future__ import annotations

import bisect
from collections import deque

WINDOW_M = 0.25  # of floor per ratio: 0.7 mm of quantisation is then 0.3 %
MAX_CURVATURE = 0.3  # 1/m: straight enough that the wheel's arc and the centre's are the same length
MIN_QUALITY = 0.3  # of the flow's fit: any fit the filter uses
GAIN = 0.25  # of each new ratio in the estimate
BOUNDS = (0.85, 1.18)  # ±15 % or so of camera height: beyond that, recalibrate (robotd calibrate)


class ScaleEstimator:
    def __init__(self) -> None:
        self.scale = 1.0
        self.windows = 0
        self._floor: deque[tuple[int, float]] = deque()  # (t_ns, flow distance) of recent frames
        self._start: tuple[float, float] | None = None  # (wheel, floor) distances where the window began

    def floor_seen(self, t_ns: int, floor_path_m: float) -> None:
        self._floor.append((t_ns, floor_path_m))
        while len(self._floor) > 64:
            self._floor.popleft()

    def interrupt(self) -> None:
        """A turn, a slip, a dropout: the window starts again once the stretch is good."""
        self._start = None
        self._floor.clear()

    def wheel_seen(self, t_ns: int, wheel_m: float) -> None:
        floor = self._floor_at(t_ns)
        if floor is None:
            return
        if self._start is None:
            self._start = (wheel_m, floor)
            return
        dw, df = wheel_m - self._start[0], floor - self._start[1]
        if abs(df) < WINDOW_M:
            return
        self._start = (wheel_m, floor)
        if dw * df <= 0:
            return
        ratio = dw / df
        if not BOUNDS[0] <= ratio <= BOUNDS[1]:
            return  # not a scale error: a slip the detector missed, or a stretch gone wrong
        self.scale += GAIN * (ratio - self.scale) if self.windows else ratio - self.scale
        self.scale = min(BOUNDS[1], max(BOUNDS[0], self.scale))
        self.windows += 1

    def _floor_at(self, t_ns: int) -> float | None:
        f = self._floor
        if len(f) < 2 or not f[0][0] <= t_ns <= f[-1][0]:
            return None
        i = bisect.bisect_left([t for t, _ in f], t_ns)
        if f[i][0] == t_ns or i == 0:
            return f[i][1]
        (t0, d0), (t1, d1) = f[i - 1], f[i]
        return d0 + (d1 - d0) * (t_ns - t0) / (t1 - t0)
