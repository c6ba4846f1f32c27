"""Translation-only estimators that average pixel displacements between consecutive frames.

Two of them, kept for comparison and offered as they are:
- `ksigma`, the method of the ARES paper (seeds/000): a central region of interest, Lucas–Kanade between
  consecutive frames, the μ ± kσ outlier filter with k = 1 on each displacement component, the mean of what
  survives, no rotation. Its summed pixel displacement is kept in `pixels`, as the paper's Table 4 reports it.
- `baseline`, the plain OpenCV recipe (the lk_track tutorial's parameters): Shi-Tomasi on the whole previous
  frame every frame, pyramidal LK, the mean displacement.
Both turn the mean pixel displacement into metres with the camera model at the region's centre.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from robotd.estimator.camera_model import CameraModel
from robotd.estimator.flow.base import FlowStep

ZERO3 = np.zeros((3, 3))


@dataclass(frozen=True)
class MeanFlowParams:
    roi_frac: float  # side of the central region of interest, as a share of the image
    k_sigma: float | None  # μ ± kσ filter width; None: no filter
    max_corners: int
    quality_level: float
    min_distance_px: float
    block_size: int
    window_px: int
    max_level: int


KSIGMA = MeanFlowParams(roi_frac=0.5, k_sigma=1.0, max_corners=100, quality_level=0.01, min_distance_px=5,
                        block_size=3, window_px=21, max_level=3)  # fmt: skip
BASELINE = MeanFlowParams(roi_frac=1.0, k_sigma=None, max_corners=100, quality_level=0.3, min_distance_px=7,
                          block_size=7, window_px=15, max_level=2)  # fmt: skip


def ksigma_filter(values: np.ndarray, k: float) -> np.ndarray:
    """The values inside μ ± kσ (σ the population standard deviation, as the paper's equation 10)."""
    mu, sigma = values.mean(), values.std()
    return values[np.abs(values - mu) <= k * sigma]


class MeanFlow:
    name = "meanflow"

    def __init__(self, camera: CameraModel, params: MeanFlowParams, name: str) -> None:
        self.camera = camera
        self.p = params
        self.name = name
        h, w = camera.height, camera.width
        rw, rh = int(w * params.roi_frac), int(h * params.roi_frac)
        self._x0, self._y0 = (w - rw) // 2, (h - rh) // 2
        self._mask = np.zeros((h, w), np.uint8)
        self._mask[self._y0 : self._y0 + rh, self._x0 : self._x0 + rw] = 255
        self._centre = np.array([[self._x0 + (rw - 1) / 2.0, self._y0 + (rh - 1) / 2.0]])
        self._centre_floor = camera.pixel_to_floor(self._centre)[0]
        self._crit = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 10, 0.03)
        self.reset()

    def reset(self) -> None:
        self._prev: np.ndarray | None = None
        self._t_ns: int | None = None
        self._x = self._y = 0.0
        self._vel = (0.0, 0.0, 0.0)
        self.pixels = np.zeros(2)  # summed mean displacement (image x, image y), as the paper's Table 4

    @property
    def position_m(self) -> tuple[float, float]:
        """Where the summed displacements put the robot (x, y), metres."""
        return self._x, self._y

    def step(self, frame: np.ndarray, t_ns: int) -> FlowStep:
        prev, t_prev = self._prev, self._t_ns
        self._prev, self._t_ns = frame.copy(), t_ns
        if prev is None or t_prev is None:
            return FlowStep(t_ns, (0.0, 0.0, 0.0), ZERO3, (0.0, 0.0, 0.0), ZERO3, self._vel, 0.0, False)
        p = self.p
        pts = cv2.goodFeaturesToTrack(prev, p.max_corners, p.quality_level, p.min_distance_px, mask=self._mask,
                                      blockSize=p.block_size)  # fmt: skip
        d = None
        if pts is not None and len(pts) >= 3:
            nxt, st, _ = cv2.calcOpticalFlowPyrLK(prev, frame, pts, None, winSize=(p.window_px, p.window_px),
                                                  maxLevel=p.max_level, criteria=self._crit)  # fmt: skip
            ok = st.ravel() == 1
            if np.count_nonzero(ok) >= 3:
                disp = (nxt - pts).reshape(-1, 2)[ok]
                if p.k_sigma is None:
                    d = disp.mean(axis=0)
                else:
                    dx = ksigma_filter(disp[:, 0], p.k_sigma)
                    dy = ksigma_filter(disp[:, 1], p.k_sigma)
                    d = np.array([dx.mean() if dx.size else 0.0, dy.mean() if dy.size else 0.0])
        if d is None:
            return FlowStep(t_ns, (self._x, self._y, 0.0), ZERO3, (0.0, 0.0, 0.0), ZERO3, self._vel, 0.0, False,
                            0, 0)  # fmt: skip
        self.pixels += d
        # The floor under the centre moved by floor(c + d) - floor(c); the robot moved the other way.
        moved = self.camera.pixel_to_floor(self._centre + d)[0] - self._centre_floor
        dx, dy = -float(moved[0]), -float(moved[1])
        self._x += dx
        self._y += dy
        dt = max((t_ns - t_prev) * 1e-9, 1e-6)
        self._vel = (dx / dt, dy / dt, 0.0)
        n = len(pts)
        return FlowStep(t_ns, (self._x, self._y, 0.0), ZERO3, (dx, dy, 0.0), ZERO3, self._vel, 1.0, True, n, n)
