"""The estimator's parameters: one declaration each, which the config's `estimator:` section uses as it is.

Pydantic models (frozen, unknown keys rejected) so that config.yaml validates them with their bounds, and plain
attribute access on the hot path. No OpenCV here: `robotd check-config` loads this without it.
"""

from __future__ import annotations

from typing import Literal, get_args

from pydantic import BaseModel, ConfigDict, Field, field_validator

# The flow estimators: keyframe (default), ksigma (the ARES paper's method), baseline (plain OpenCV).
EstimatorName = Literal["keyframe", "ksigma", "baseline"]
ESTIMATORS: tuple[str, ...] = get_args(EstimatorName)


class _Params(BaseModel):
    model_config = ConfigDict(frozen=True, extra="forbid")


class KeyframeParams(_Params):
    """The default flow estimator (robotd/estimator/flow/keyframe.py)."""

    # Features detected on each keyframe, and all tracked on the frame that becomes the next keyframe (the only
    # frame whose error stays in the chain); the other frames track only the strongest between_features.
    max_features: int = Field(128, ge=8, le=500)
    between_features: int = Field(24, ge=3, le=500)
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
    # Least squares weights each inlier by 1 / (fb² + fb_weight_px²), fb its forward–backward disagreement, and
    # then once more by 1 / (1 + (residual / robust_px)²) (0: not).
    fb_weight_px: float = Field(0.1, gt=0)
    robust_px: float = Field(0.25, ge=0)
    recovery_levels: int = Field(3, ge=0, le=6, description="pyramid levels when tracking from the prediction fails")
    lk_iterations: int = Field(12, ge=1, le=100)
    lk_epsilon_px: float = Field(0.01, gt=0)
    sigma_floor_px: float = Field(0.03, gt=0, description="the smallest per-point noise the covariance assumes")
    # Detect only where a pixel covers at most this × the finest footprint.
    footprint_ratio: float = Field(1.3, ge=1)
    detect_retry_frames: int = Field(4, ge=0, description="on a blank floor, look for features this seldom")
    velocity_smoothing: float = Field(0.3, ge=0, lt=1, description="weight of the old velocity per frame")
    # The chassis' lean curls the fits (robotd/estimator/flow/curl.py): the false turn per (lateral acceleration ×
    # travel) is learnt from what each renewal's tilt left in its residuals, from zero with this prior (rad per m/s²
    # per m; 0: off; a lean of 0.5° per m/s² seen from 0.2 m is about 0.03), a renewal's estimate being this noisy.
    curl_gain_sigma: float = Field(0.01, ge=0)
    curl_turn_sigma_rad: float = Field(0.0008, gt=0)
    # Translation-only LK lands off a template that perspective, distortion, the shutter and the turn have deformed
    # since the keyframe, or whose light has changed: the first-order bias of both, known from the template and the
    # camera model, is taken off (flow/deform.py).
    deformation_bias: bool = Field(True, description="correct the tracks for their templates' deformation and light")
    flat_field: bool = Field(True, description="divide out the fixed illumination pattern (LED hot spot, vignetting)")

    @field_validator("window_px")
    @classmethod
    def _odd_window(cls, v: int) -> int:
        # LK centres a window on its point; an even one sits half a pixel off, and the templates' bias terms
        # (flow/deform.py) are taken about the point.
        if v % 2 == 0:
            raise ValueError("must be odd (a window centred on its point)")
        return v


class FusionParams(_Params):
    """The fusion's noise model (robotd/estimator/fusion.py). Measure your own robot's."""

    # The flow's unmodelled error, on top of each fit's own covariance: what accumulates along the chain (each
    # keyframe's template warped by perspective, the flat field's remainder, the fit's bias), as a random walk per
    # √m of travel, and what does not (the chassis' pitch and bounce shift the floor seen by millimetres and give
    # it back), published but never chained.
    flow_cov_floor_m: float = Field(2e-6, gt=0, description="the smallest per-axis flow standard deviation believed")
    flow_walk_m: float = Field(0.0001, ge=0, description="m per √m of travel")
    flow_yaw_walk_rad: float = Field(0.0003, ge=0, description="rad per √m of travel")
    # …and a heading walk that grows with the floor's motion a frame beyond flow_motion_free_m (blur, the tracks'
    # longer search): its variance per metre of travel is flow_yaw_motion_rad² per metre of that excess motion.
    flow_yaw_motion_rad: float = Field(0.02, ge=0, description="rad per √m of travel per √m of motion a frame")
    flow_motion_free_m: float = Field(0.003, ge=0, description="m a frame of motion that adds no heading walk")
    flow_weak_quality: float = Field(0.2, ge=0, le=1, description="a fit below this quality: covariance × (this/q)²")
    view_sigma_m: float = Field(0.0001, ge=0, description="m: the view's offset by the chassis' pitch and bounce")
    view_sigma_rad: float = Field(0.0001, ge=0, description="rad: the same for the heading")
    # The chassis pitches with acceleration and shifts the floor the camera sees by about its height × the pitch
    # (1° per m/s² and a few tenths of bounce on a small robot's tyres): what the wheel's scale check allows for.
    pitch_per_accel_rad: float = Field(0.0175, ge=0, description="rad per m/s² of forward acceleration")
    # While the IMU sees the chassis pitch (speeding up, braking), the flow's scale follows the pitch and the wheel
    # carries the distance in proportion (robotd/estimator/fusion.py, _with_wheel). False: the flow's distance only.
    wheel_under_pitch: bool = Field(True, description="the wheel's distance weighs in while the chassis pitches")
    # With an IMU: the pitch and roll move the floor the camera sees (CameraModel.view_shift_per_tilt: 4.3 mm at 1°
    # of pitch for a camera 15° ahead, 3.5 mm at 1° of roll), and the chain's pose with it until they come back;
    # the published pose takes it out.
    view_from_tilt: bool = Field(True, description="the pose corrected for the view's shift by the chassis' tilt")
    # Where the chassis pitches and rolls about, above the rear axle's centre: the camera's height when not given
    # (the simulator's chassis). A chassis on stiff tyres without suspension tilts nearer the floor, where the
    # camera moves with the tilt and its view shifts less (docs/estimator.md).
    tilt_pivot_height_m: float | None = Field(None, ge=0, description="m above the floor; null: the camera's height")
    pitch_sigma_rad: float = Field(0.005, ge=0, description="rad: bounce and an uneven floor")
    # After a dropout longer than a few frames the floor's fits are chained again only after this many in a row
    # of at least this quality: the first fits of a returning floor crowd into its textured edge.
    return_quality: float = Field(0.6, ge=0, le=1)
    return_frames: int = Field(3, ge=0, le=100)
    # Dead reckoning through a dropout: the wheel's distance…
    wheel_scale_sigma: float = Field(0.005, ge=0, description="the wheel's circumference known to this share")
    accel_sigma: float = Field(1.0, gt=0, description="m/s²: how far the wheel's speed may change between samples")
    dropout_lateral_sigma: float = Field(0.001, gt=0, description="m/√m sideways (tyre scrub) while dead reckoning")
    # …and, without a gyro, the steering held: its heading error and how far a held steering may wander (1/m per
    # √m; more if it was changing).
    dropout_yaw_sigma: float = Field(0.001, gt=0, description="rad/√m")
    dropout_curvature_sigma: float = Field(0.005, gt=0)
    # The gyro (yaw rate): white noise (the data sheets' rate noise density: MPU-6050 0.005 °/s/√Hz, LSM6DS3
    # 0.007, with margin), what the bias may be before it is learnt and how fast it wanders, and the scale error.
    gyro_noise_rps_rthz: float = Field(1.5e-4, gt=0, description="rad/s/√Hz")
    # Until a standstill the flow confirmed has told the bias, one far beyond this prior is taken (up to 25 °/s; a
    # reading steady over the segment, the flow seeing no turn): an uncalibrated MEMS gyro's zero-rate output is
    # specified to ±20 °/s (MPU-6050).
    gyro_bias_sigma_rps: float = Field(0.01, gt=0, description="rad/s (0.57 °/s) before any calibration")
    # The bias wanders most while the chip warms up after power-on (an MPU-6050's zero-rate output moves by ±20 °/s
    # over its temperature range: a few tenths of a °/s a minute as a robot warms); 5e-5, its in-run stability,
    # let a bias drifting 0.3 °/s a minute carry the blank stretches 0.16-0.20 % off (0.10-0.16 at 2e-4), and shut
    # later standstills out of the gate. The price: a creep the wheel does not count (1-2 mrad/s of turn) is taken
    # into the bias more (2.1 mrad/s: 2.0 mrad/s of bias at 2e-4, 0.1 at 5e-5).
    gyro_bias_walk_rps_rts: float = Field(2e-4, ge=0, description="rad/s per √s")
    # An uncalibrated MPU-6050's sensitivity is specified to ±3 % (±2 % more over temperature): at 0.01 a gyro 2.5 %
    # off lost to the flow on 13 of 30 tuning drives, at 0.02 on 4, and a calibrated one's drives are as at 0.01.
    gyro_scale_sigma: float = Field(0.02, ge=0)
    # The gyro's calibration the filter starts from (measured = gyro_scale · true + gyro_bias_rps). Its one home in
    # the config is the imu section (imu.gyro_bias_rps, imu.gyro_scale), which Config.fusion_params() puts here: not
    # a key of estimator.fusion, and left out of its dumps.
    gyro_bias_rps: float = Field(0.0, ge=-0.5, le=0.5, exclude=True)
    gyro_scale: float = Field(1.0, ge=0.5, le=1.5, exclude=True)
    gyro_segment_s: float = Field(0.25, gt=0, description="a standstill teaches the gyro its bias over this long")
    # How late the IMU's samples are stamped after the motion they describe (its low-pass filter, the age of a
    # polled sample): where the fusion starts (imu.latency_s, its one home, as the calibration's) and how sure
    # that is; it goes on learning it from the renewals (fusion.py, GyroLatency). Sigma 0: held as configured.
    gyro_latency_s: float = Field(0.0, ge=-0.05, le=0.05, exclude=True)
    gyro_latency_sigma_s: float = Field(0.005, ge=0, description="s")
    # How late the encoder's samples are stamped after the wheel was read (a microcontroller's line: the
    # transmission, a USB adapter's latency timer). Its one home is encoder.latency_s; Odometry moves every sample's
    # stamp back by it. Not learnt: its only witness, the wheel short by L·Δv where the speed changes, is what the
    # chassis' pitch does to the flow there too (docs/estimator.md, "The encoder's latency").
    encoder_latency_s: float = Field(0.0, ge=-0.05, le=0.05, exclude=True)
    # What the view adds to the flow's chain heading and takes back (the body leaning in a turn, bouncing): the
    # gyro's filter takes it for a Gauss-Markov offset with this time constant, not for the gyro's error. Its size
    # follows the chassis' motion the IMU sees: flow_view_min_rad + flow_view_per_tilt_s × the roll and pitch
    # rate (rms over the last half second), at most flow_view_yaw_rad.
    flow_view_yaw_rad: float = Field(0.005, gt=0, description="rad, at most")
    flow_view_min_rad: float = Field(0.002, gt=0, description="rad, a still chassis")
    flow_view_per_tilt_s: float = Field(0.08, ge=0, description="rad per rad/s of roll and pitch rate")
    flow_view_tau_s: float = Field(0.3, gt=0, description="s")
    # Slip: wheel and floor distances are compared over slip_window_s and may differ by slip_tol_m plus
    # slip_tol_frac of the distance; the wheel stays distrusted slip_hold_s after a disagreement.
    slip_window_s: float = Field(0.15, gt=0)
    slip_tol_m: float = Field(0.004, ge=0, description="two counts and a half")
    slip_tol_frac: float = Field(0.1, ge=0)
    slip_hold_s: float = Field(0.25, ge=0)
