"""Odometry: the one object that the daemon, `robotd replay`, the benchmarks and the tests all drive.

It owns a flow estimator for one camera and, when the wheel encoder is there, the EKF that fuses the two
(robotd/fusion.py). step(frame, t_ns, encoder_samples) → pose; nothing else goes in or out.
"""

from __future__ import annotations

import math
from collections import deque
from collections.abc import Iterable
from dataclasses import dataclass

import numpy as np

from robotd.estimator import scale
from robotd.estimator.camera_model import CameraModel
from robotd.estimator.flow import FlowEstimator, FlowStep, KeyframeParams, make_estimator
from robotd.estimator.fusion import LAG_S, Ekf, FusionParams, K, SteeringMemory
from robotd.estimator.imu import ImuSample
from robotd.estimator.scale import ScaleEstimator
from robotd.estimator.wheel import ROBOT_WHEEL, WheelEncoder, WheelOdometer

WHEEL_SPEED_WINDOW_S = 0.05  # the wheel's own speed, which carries its latest reading forward to the frame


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
    slip: bool = False


class Odometry:
    """Pure: step(frame, t_ns, encoder_samples) → OdometryPose. No hardware, threads, network or clocks inside.

    encoder_samples are (t_ns, absolute position) pairs as read, in time order, each given once (with the
    frame it arrived before). With `fusion` on (there is a wheel) the EKF runs from the first frame.
    """

    def __init__(
        self,
        camera: CameraModel,
        *,
        estimator: str = "keyframe",
        params: KeyframeParams | None = None,
        fusion: bool = True,
        wheel: WheelEncoder = ROBOT_WHEEL,
        fusion_params: FusionParams | None = None,
        online_scale: bool = False,
        imu_rotation: np.ndarray | None = None,
    ) -> None:
        self.camera = camera
        self.online_scale = online_scale
        self.estimator: FlowEstimator = make_estimator(estimator, camera, params)
        self.fusion = fusion
        self.wheel = wheel
        self._fusion_params = fusion_params
        # v_base = imu_rotation @ v_imu; None: no IMU (imu samples given to step() are then ignored).
        self.imu_rotation = None if imu_rotation is None else np.asarray(imu_rotation, dtype=np.float64)
        self.reset()

    def reset(self) -> None:
        self.estimator.reset()
        self._ekf: Ekf | None = None
        self._odometer = WheelOdometer(self.wheel)
        self._pending: deque[tuple[int, int]] = deque()
        self._wheel_track: deque[tuple[int, float]] = deque()  # (t_ns, distance) over WHEEL_SPEED_WINDOW_S
        self._t_ns: int | None = None
        self._seed = (0.0, 0.0)
        self._floor_path = 0.0
        self._floor_path_scaled = 0.0
        self._last_flow_pose: tuple[float, float, float] | None = None
        self._scale = ScaleEstimator()
        self._steering = SteeringMemory()
        self._travel = 0.0  # signed distance by the filter's speed, for the steering memory

    @property
    def flow_scale(self) -> float:
        """The flow's scale error as the wheel sees it (applied to the flow only with online_scale)."""
        return self._scale.scale

    @property
    def slip_events(self) -> int:
        return self._ekf.slip_events if self._ekf is not None else 0

    def seed_velocity(self, vx: float, yaw_rate: float) -> None:
        """Starts from a known motion instead of standing still: used when the daemon restarts a worker."""
        if hasattr(self.estimator, "seed_velocity"):
            self.estimator.seed_velocity(vx, 0.0, yaw_rate)
        self._seed = (vx, yaw_rate)

    @property
    def gyro_bias_rps(self) -> float | None:
        """The gyro's yaw-rate bias as the filter has learnt it (None without an IMU)."""
        return None

    def step(self, frame: np.ndarray, t_ns: int, encoder_samples: Iterable[tuple[int, int]] = (),
             imu_samples: Iterable[ImuSample] = ()) -> OdometryPose:  # fmt: skip
        f = self.estimator.step(frame, t_ns)
        if self.fusion:
            self._pending.extend(encoder_samples)
        # Translation-only estimators (ksigma, baseline) have no measurement to fuse: flow alone.
        if not self.fusion or (f.rel_cov is None and f.valid):
            x, y, yaw = f.pose
            return OdometryPose(t_ns, x, y, yaw, f.velocity[0], f.velocity[2], f.cov, f.quality, "flow", f)
        if self._ekf is None:
            self._ekf = Ekf(self._fusion_params, self._odometer.metres_per_count)
            self._ekf.seed(*self._seed)
        ekf = self._ekf
        flow_ok = f.valid and f.rel_cov is not None and f.quality >= ekf.p.min_flow_quality
        # Told before the prediction: this frame's motion is predicted with the steering held or tracked.
        if flow_ok:
            ekf.flow_seen()
        else:
            ekf.flow_lost(self._steering.held())
        dt = (t_ns - self._t_ns) * 1e-9 if self._t_ns is not None else 0.0
        ekf.predict(dt)
        self._t_ns = t_ns
        gain = self._scale.scale if self.online_scale else 1.0
        if flow_ok:
            rel, rel_cov = f.rel, f.rel_cov
            if gain != 1.0:
                g = np.array([gain, gain, 1.0])
                rel, rel_cov = (rel[0] * gain, rel[1] * gain, rel[2]), rel_cov * np.outer(g, g)
            ekf.update_flow(rel, rel_cov, f.quality)
        if flow_ok and self._last_flow_pose is not None:
            # Distance along the heading by the flow alone: the floor's word, for the slip check and the scale.
            (x0, y0, _), (x1, y1, th) = self._last_flow_pose, f.pose
            step = (x1 - x0) * math.cos(th) + (y1 - y0) * math.sin(th)
            self._floor_path += step
            self._floor_path_scaled += step * gain  # increments: a new scale must not look like a slip
        self._last_flow_pose = f.pose if flow_ok else None
        self._travel += float(ekf.x[3]) * dt
        if flow_ok:
            # The fused heading and distance, not the flow's own: those would put a dropout's guess into the line.
            self._steering.add(self._travel, ekf.pose[2], f.quality)
        if flow_ok and f.quality >= scale.MIN_QUALITY and abs(ekf.x[K]) < scale.MAX_CURVATURE and not ekf.slip:
            self._scale.floor_seen(t_ns, self._floor_path)
        else:
            self._scale.interrupt()
        wheel_ok = self._use_encoder(ekf, t_ns, self._floor_path_scaled if flow_ok else None)
        if f.keyframe:
            ekf.clone()
        source = "fused" if flow_ok and wheel_ok else ("flow" if flow_ok else "encoder")
        x, y, yaw = ekf.pose
        quality = f.quality if flow_ok else 0.0
        return OdometryPose(t_ns, x, y, yaw, float(ekf.x[3]), ekf.yaw_rate, ekf.pose_cov, quality, source, f,
                            ekf.slip)  # fmt: skip

    def _use_encoder(self, ekf: Ekf, t_ns: int, floor_path_m: float | None) -> bool:
        """Feeds the samples old enough to be certain to have arrived; True if the wheel was believed."""
        horizon = t_ns - int(LAG_S * 1e9)
        last_t = None
        track = self._wheel_track
        while self._pending and self._pending[0][0] <= horizon:
            t, pos = self._pending.popleft()
            self._odometer.update(pos)
            last_t = t
            track.append((t, self._odometer.distance_m))
        if last_t is None:
            return False
        while track[0][0] < last_t - int(WHEEL_SPEED_WINDOW_S * 1e9):
            track.popleft()
        distance = self._odometer.distance_m
        span_s = (last_t - track[0][0]) * 1e-9
        if span_s >= 0.5 * WHEEL_SPEED_WINDOW_S:
            speed = (distance - track[0][1]) / span_s
            # A count's quantisation at each end of the window (σ of the difference: a count / √6), and what
            # the speed may have changed since the window's middle.
            speed_sigma = self._odometer.metres_per_count / (span_s * math.sqrt(6)) + ekf.p.accel_sigma * span_s / 4
        else:  # too few samples yet (or a gap): the filter's own speed, loosely
            speed, speed_sigma = float(ekf.x[3]), 0.5
        self._scale.wheel_seen(last_t, distance)
        return ekf.update_encoder(distance, (t_ns - last_t) * 1e-9, t_ns * 1e-9, floor_path_m, speed, speed_sigma)
