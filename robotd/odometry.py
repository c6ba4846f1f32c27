"""Odometry: the one object that the daemon, `robotd replay`, the benchmarks and the tests all drive.

It owns a flow estimator for one camera and turns each frame into a pose. Fusion with the wheel encoder joins
it here (issue 4), so every caller gets it at once; until then `source` is always "flow".
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from robotd.flow import FlowEstimator, FlowStep, KeyframeParams, make_estimator
from robotd.geometry import CameraModel


@dataclass(frozen=True)
class OdometryPose:
    t_ns: int
    x_m: float
    y_m: float
    yaw_rad: float
    vx_mps: float
    yaw_rate_rps: float
    cov: np.ndarray  # 3×3 (x, y, yaw)
    quality: float
    source: str  # "flow" | "fused" | "encoder"
    flow: FlowStep


class Odometry:
    """Pure: step(frame, t_ns) → OdometryPose. No hardware, threads, network or clocks inside."""

    def __init__(
        self, camera: CameraModel, *, estimator: str = "keyframe", params: KeyframeParams | None = None
    ) -> None:
        self.camera = camera
        self.estimator: FlowEstimator = make_estimator(estimator, camera, params)

    def reset(self) -> None:
        self.estimator.reset()

    def step(self, frame: np.ndarray, t_ns: int) -> OdometryPose:
        f = self.estimator.step(frame, t_ns)
        x, y, yaw = f.pose
        return OdometryPose(t_ns, x, y, yaw, f.velocity[0], f.velocity[2], f.cov, f.quality, "flow", f)
