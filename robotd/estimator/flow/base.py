"""What every flow estimator gives per frame, and the interface they share."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol

import numpy as np

Pose2 = tuple[float, float, float]


@dataclass(frozen=True)
class FlowStep:
    """One frame's result. pose is the base frame in the odometry frame (x, y, yaw), starting at zero."""

    t_ns: int
    pose: Pose2
    cov: np.ndarray  # 3×3 covariance of pose (x, y, yaw)
    delta: Pose2  # motion since the previous frame, in the previous base frame
    delta_cov: np.ndarray  # 3×3 covariance of delta
    velocity: Pose2  # (vx, vy, yaw rate) in the base frame, m/s and rad/s
    quality: float  # 0 (no information) … 1 (many consistent tracks, small residuals)
    valid: bool  # False when this frame gave no flow measurement and the pose was predicted
    tracked: int = 0
    inliers: int = 0
    keyframe: bool = False  # this frame is the keyframe of the frames that follow
    # The measurement itself: the pose relative to the keyframe it was made against, and its covariance
    # (None when the estimator has no such measurement, as the translation-only ones).
    rel: Pose2 = (0.0, 0.0, 0.0)
    rel_cov: np.ndarray | None = None


class FlowEstimator(Protocol):
    name: str

    def step(self, frame: np.ndarray, t_ns: int) -> FlowStep: ...

    def reset(self) -> None: ...
