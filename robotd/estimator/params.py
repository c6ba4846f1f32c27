"""The estimator's parameters: one declaration each, which the config's `estimator:` section uses as it is.

Pydantic models (frozen, unknown keys rejected) so that config.yaml validates them with their bounds, and plain
attribute access on the hot path. No OpenCV here: `robotd check-config` loads this without it.
"""

from __future__ import annotations

import math
from typing import Literal, get_args

from pydantic import BaseModel, ConfigDict, Field

# The flow estimators: keyframe (default), ksigma (the ARES paper's method), baseline (plain OpenCV).
EstimatorName = Literal["keyframe", "ksigma", "baseline"]
ESTIMATORS: tuple[str, ...] = get_args(EstimatorName)


class _Params(BaseModel):
    model_config = ConfigDict(frozen=True, extra="forbid")


class KeyframeParams(_Params):
    """The default flow estimator (robotd/estimator/flow/keyframe.py)."""

    max_features: int = Field(64, ge=8, le=500)
    min_inliers: int = Field(10, ge=3, description="a frame with fewer consistent tracks gives no measurement")
    renew_below: float = Field(0.5, gt=0, lt=1, description="new keyframe when inliers fall below this share…")
    renew_min: int = Field(16, ge=3, description="…or below this count")
    # LK windows do not rotate: renew before the templates turn too far.
    max_keyframe_yaw_rad: float = Field(0.15, gt=0, le=0.6)
    # …and do not stretch: perspective and distortion deform a template as it crosses the image, so renew after
    # this share of the image's short side of travel.
    max_travel_frac: float = Field(0.15, gt=0, le=1)
    window_px: int = Field(9, ge=5, le=41)
    quality_level: float = Field(0.01, gt=0, lt=1)
    fb_threshold_px: float = Field(0.3, gt=0, description="forward–backward disagreement that rejects a track")
    ransac_threshold_px: float = Field(0.8, gt=0)
    recovery_levels: int = Field(3, ge=0, le=6, description="pyramid levels when tracking from the prediction fails")
    lk_iterations: int = Field(12, ge=1, le=100)
    lk_epsilon_px: float = Field(0.01, gt=0)
    sigma_floor_px: float = Field(0.03, gt=0, description="the smallest per-point noise the covariance assumes")
    # Detect only where a pixel covers at most this × the finest footprint.
    footprint_ratio: float = Field(1.3, ge=1)
    detect_retry_frames: int = Field(4, ge=0, description="on a blank floor, look for features this seldom")
    velocity_smoothing: float = Field(0.3, ge=0, lt=1, description="weight of the old velocity per frame")
    flat_field: bool = Field(True, description="divide out the fixed illumination pattern (LED hot spot, vignetting)")


class FusionParams(_Params):
    """The wheel fusion's noise model (robotd/estimator/fusion.py). Measure your own robot's."""

    accel_sigma: float = Field(1.0, gt=0, description="m/s², forward acceleration as process noise")
    # 1/m per √m driven: how fast the steering may change while the flow sees it…
    curvature_sigma: float = Field(2.0, gt=0)
    # …and while it does not: the steering is held. At least this loosely; more when it was changing.
    dropout_curvature_sigma: float = Field(0.005, gt=0)
    # The chassis model's errors (tyre scrub sideways, heading). While the floor is seen they are set well above
    # the flow's per-frame errors: every frame's fit is against the same keyframe, so its errors are nearly the
    # same from frame to frame, and a tight model would average them as if they were independent. Through a
    # dropout the model is all there is, and a held steering wheel on a floor without slip is good to these.
    lateral_sigma: float = Field(0.005, gt=0, description="m/√s")
    yaw_sigma: float = Field(0.005, gt=0, description="rad/√s")
    dropout_lateral_sigma: float = Field(0.0005, gt=0)
    dropout_yaw_sigma: float = Field(0.0005, gt=0)
    # m/√s: how far the wheel's distance may creep from the floor's (tyres, small slip).
    wheel_sigma: float = Field(0.001, gt=0)
    # chi-square, one degree of freedom: 5σ (a backstop; the window below comes first).
    slip_gate: float = Field(25.0, gt=0)
    slip_window_s: float = Field(0.15, gt=0, description="wheel and floor distances are compared over this long…")
    slip_tol_m: float = Field(0.004, ge=0, description="…and may differ by this (two counts and a half)…")
    slip_tol_frac: float = Field(0.1, ge=0, description="…plus this share of the distance, before it is a slip")
    slip_hold_s: float = Field(0.25, ge=0, description="the wheel stays distrusted this long after a disagreement")
    min_flow_quality: float = Field(0.3, ge=0, le=1, description="below this a flow step is a dropout")
    # chi-square, three degrees of freedom: 99.9 %; applied to weak fits only.
    flow_gate: float = Field(16.3, gt=0)
    # A strong fit is the floor's word; the wheel is what gets gated.
    flow_gate_below_quality: float = Field(0.6, ge=0, le=1)
    flow_gate_patience: int = Field(5, ge=0, description="after this many rejections in a row the flow is believed")
    # A dropout that leaves the heading less sure than this re-anchors.
    reanchor_yaw_sigma: float = Field(math.radians(2.0), gt=0)
    flow_cov_floor_m: float = Field(2e-6, gt=0, description="the smallest per-axis flow standard deviation believed")
    # The flow's unmodelled error: this share of each keyframe's travel, and this many radians per metre of it.
    flow_scale_sigma: float = Field(0.001, ge=0)
    flow_yaw_sigma_per_m: float = Field(0.005, ge=0)
