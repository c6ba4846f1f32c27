"""Odometry: the one object that the daemon, `robotd replay`, the benchmarks and the tests all drive.

It owns a flow estimator for one camera and, when the wheel encoder is there, the fusion of the flow with the wheel
and the gyro (robotd/estimator/fusion.py). step(frame, t_ns, encoder_samples, imu_samples) → pose; nothing else goes
in or out.
"""

from __future__ import annotations

import math
from collections import deque
from collections.abc import Iterable
from dataclasses import dataclass

import numpy as np

from robotd.estimator.camera_model import CameraModel
from robotd.estimator.flow import FlowEstimator, FlowStep, KeyframeParams, make_estimator
from robotd.estimator.fusion import LAG_S, Fusion, FusionParams, WheelSinceKeyframe
from robotd.estimator.imu import ImuSample
from robotd.estimator.scale import FloorTrack, ScaleEstimator
from robotd.estimator.wheel import ROBOT_WHEEL, WheelEncoder, WheelOdometer

WHEEL_SPEED_WINDOW_S = 0.05  # the wheel's own speed, which carries its latest reading forward to the frame
GYRO_GAP_NS = 100_000_000  # IMU samples further apart than this are a gap, not a rate to integrate over
STILL_NS = 150_000_000  # no count for this long (and no speed): standing still
TILT_MEAN_S = 2.5  # the roll and pitch rates' slow mean (their bias and a slope's slow change) over this long…
TILT_MS_S = 0.5  # …and how much they move about it, over this long
# The chassis' pitch about its slow mean, from the pitch rate integrated with this leak: a pitch held longer than
# this (a slope) is the floor's, which the camera sees tilted with it; one that comes and goes with speeding up
# and braking is the suspension's, which moves the floor the camera sees.
PITCH_HP_S = 1.0
# …and averaged over this long: a bounce (2 Hz or so) scales the flow up and down by turns, which the chain averages
# out; a pitch held for as long as the chassis speeds up or brakes it keeps.
PITCH_LP_S = 0.25
# The view's sideways shift per radian of roll is learnt (ViewGain) about the geometry's prior, this sure of it: a
# pivot anywhere from the floor to twice the camera's height.
ROLL_VIEW_PRIOR_M = 0.1


class ViewGain:
    """A gain learnt by weighted least squares from a prior (prior_sigma sure of it): the view's shift per radian of
    a tilt, from each frame's tilt change and the step it shows. The steps' noise is followed as they come, never
    below noise_m (standing still it would collapse, and the next glitch would count for everything); a step more
    than GATE_SIGMAS off the fit is left out."""

    NOISE_RATE = 0.01  # a frame's share in the noise's running mean
    GATE_SIGMAS = 4.0

    def __init__(self, prior: float, noise_m: float, prior_sigma: float) -> None:
        self.prior = self.gain = prior
        self._floor = self._noise = noise_m * noise_m
        self._sxx, self._sxy = 1.0 / prior_sigma**2, prior / prior_sigma**2  # the prior, as a pseudo-observation

    def update(self, tilt_step: float, shift_m: float) -> float:
        r = shift_m - self.gain * tilt_step
        if r * r > self.GATE_SIGMAS**2 * (self._noise + tilt_step * tilt_step / self._sxx):  # (the gain's own doubt)
            return self.gain
        self._noise = max(self._floor, self._noise + self.NOISE_RATE * (r * r - self._noise))
        self._sxx += tilt_step * tilt_step / self._noise
        self._sxy += tilt_step * shift_m / self._noise
        self.gain = self._sxy / self._sxx
        return self.gain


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
    source: str  # "flow" | "fused" | "encoder" | "encoder+gyro" (the floor unseen, the gyro carrying the heading)
    flow: FlowStep
    slip: bool = False


class Odometry:
    """Pure: step(frame, t_ns, encoder_samples, imu_samples) → OdometryPose. No hardware, threads, network or clocks.

    encoder_samples are (t_ns, absolute position) pairs as read, in time order, each given once (with the
    frame it arrived before); imu_samples likewise (ImuSample, in the IMU's own axes; imu_rotation turns them into
    the base frame). With `fusion` on (there is a wheel) the fusion runs from the first frame; the gyro joins it
    when imu_rotation is given.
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
        online_scale: bool = True,
        imu_rotation: np.ndarray | None = None,
    ) -> None:
        self.camera = camera
        self.online_scale = online_scale
        self.estimator: FlowEstimator = make_estimator(estimator, camera, params)
        self.fusion = fusion
        self.wheel = wheel
        self._fusion_params = fusion_params or FusionParams()
        self._encoder_latency_ns = round(self._fusion_params.encoder_latency_s * 1e9)
        # v_base = imu_rotation @ v_imu; None: no IMU (imu samples given to step() are then ignored).
        self.imu_rotation = None if imu_rotation is None else np.asarray(imu_rotation, dtype=np.float64)
        self._yaw_axis = None if self.imu_rotation is None else self.imu_rotation[2].copy()  # ω_z = row 2 · ω_imu
        # The same row as Python floats: the per-sample dot product on numpy scalars costs several times more.
        self._yaw_row = None if self._yaw_axis is None else tuple(float(v) for v in self._yaw_axis)
        # …and rows 0 and 1: the chassis' roll and pitch rates, how much it bounces (fusion.py's view offset).
        self._tilt_rows = (
            None
            if self.imu_rotation is None
            else (tuple(float(v) for v in self.imu_rotation[0]), tuple(float(v) for v in self.imu_rotation[1]))
        )
        self.reset()

    def reset(self) -> None:
        self.estimator.reset()
        # The camera's place ahead of the axle: the wheel's scale applies to the camera's motion, not to the
        # swing of that lever in a turn (fusion.py, lever_m).
        lever = (self.camera.mount.x_m, self.camera.mount.y_m)
        self._fusion = Fusion(self._fusion_params, self.wheel.metres_per_count, gyro=self._yaw_axis is not None,
                              lever_m=lever)  # fmt: skip
        # The flow's scale follows the chassis' pitch; it pitches about a point above the rear axle, at the camera's
        # height unless told (fusion.py, _with_wheel).
        pivot_z = self._fusion_params.tilt_pivot_height_m
        pivot = (0.0, 0.0, self.camera.mount.height_m if pivot_z is None else pivot_z)
        self._fusion.pitch_scale = self._fusion.slip.scale_per_rad = self.camera.scale_per_pitch(pivot)
        tilt = self.camera.view_shift_per_tilt(pivot).tolist()
        (self._view_roll_x, self._view_pitch_x), (self._view_roll_y, self._view_pitch_y) = tilt
        self._fusion.slip.view_shift_m = self.camera.view_shift_per_pitch(pivot)
        # The roll's sideways gain is learnt from the flow's sideways steps (_learn_roll_view: 0.03-0.2 mm a frame of
        # noise on the tuning drives). The pitch's stays the geometry's: its only witness is the wheel, whose counts
        # (1 mm a frame) and extrapolation to the frame (which follows the acceleration, as the pitch does) biased it.
        self._roll_view = ViewGain(self._view_roll_y, noise_m=1e-4, prior_sigma=ROLL_VIEW_PRIOR_M)
        self._roll_prev = 0.0
        self._roll_turned = 0.0  # the roll rate about its mean, integrated without a leak (for the gain's steps)
        self._pitch_turned = 0.0  # …and the pitch's (for the gyro latency's fit)
        self._tilt_turned_prev = (0.0, 0.0)  # both at the last frame
        self._tilt_rate = (0.0, 0.0)  # the roll and pitch rates about their means at the latest IMU sample
        self._pitch = 0.0  # the chassis' pitch about its slow mean, rad (PITCH_HP_S)
        self._roll = 0.0  # …and its roll, alike
        self._pitch_held = 0.0  # _pitch averaged over PITCH_LP_S
        self._view_shift = (0.0, 0.0)  # the view's shift by the tilt at the last frame seen (odometry frame)…
        self._view_baked = (0.0, 0.0)  # …and what dropouts left of it in the chain
        self._view_lost = False  # frames not chained since the last that was
        self._wheel_kf: float | None = None  # the wheel's distance at the flow's keyframe
        self._odometer = WheelOdometer(self.wheel)
        self._pending: deque[tuple[int, int]] = deque()
        self._wheel_track: deque[tuple[int, float]] = deque()  # (t_ns, distance) over WHEEL_SPEED_WINDOW_S
        self._wheel_now: float | None = None  # the wheel's distance carried to the last frame
        self._wheel_moved_t: int | None = None  # when the wheel's count last changed (None: not yet)
        self._wheel_speed = 0.0
        self._speed_t: int | None = None
        self._wheel_accel = 0.0  # m/s², smoothed
        self._gyro_last: tuple[int, float] | None = None  # (t_ns, yaw rate) of the latest IMU sample
        self._gyro_carry = 0.0  # the turn credited to the last frame between its latest sample and its own time
        self._tilt_mean = [0.0, 0.0]  # roll and pitch rate, slow means (rad/s)
        self._tilt_ms = 0.0  # …and their mean square about them
        # Standing, the roll and pitch rates are their biases alone: summed since the standstill's last segment (the
        # gyro's, FusionParams.gyro_segment_s), (roll·s, pitch·s, s); None while driving (_track_tilt).
        self._tilt_still: list[float] | None = None
        self._tilt_bias_seen = False  # a standstill segment has told the biases
        self._t_ns: int | None = None
        self._floor_path = 0.0  # the flow's own distance along the heading, unscaled (for λ)…
        self._floor_scaled = 0.0  # …and scaled as it was chained (for slip: a new λ must not look like one)
        self._scale_wheel: tuple[int, float] | None = None  # the latest wheel sample used, for λ
        self._heading = 0.0  # the fused heading, unwrapped (for the windows' curvature)
        self._floor_track = FloorTrack()  # the scaled floor path of recent trusted frames
        self._last_rel: tuple[float, float, float] | None = None
        self._scale = ScaleEstimator(self.wheel.metres_per_count)
        self._lam = 1.0

    @property
    def flow_scale(self) -> float:
        """The flow's scale as the wheel sees it (the λ measured; applied with online_scale once significant)."""
        return self._scale.scale

    @property
    def slip_events(self) -> int:
        return self._fusion.slip.events

    @property
    def gyro_bias_rps(self) -> float | None:
        """The gyro's yaw-rate bias as the filter has learnt it (None without an IMU)."""
        g = self._fusion.gyro
        return None if g is None or not self.fusion else g.bias

    @property
    def gyro_latency_s(self) -> float | None:
        """How late the IMU stamps its readings, as the filter has learnt it (GyroLatency's estimate; None without
        an IMU): what imu.latency_s could say."""
        g = self._fusion.gyro
        return None if g is None or not self.fusion else g.latency.estimate

    def seed_velocity(self, vx: float, yaw_rate: float) -> None:
        """Starts from a known motion instead of standing still: used when the daemon restarts a worker."""
        if hasattr(self.estimator, "seed_velocity"):
            self.estimator.seed_velocity(vx, 0.0, yaw_rate)

    def step(self, frame: np.ndarray, t_ns: int, encoder_samples: Iterable[tuple[int, int]] = (),
             imu_samples: Iterable[ImuSample] = ()) -> OdometryPose:  # fmt: skip
        f = self.estimator.step(frame, t_ns)
        # Translation-only estimators (ksigma, baseline) have no keyframe fit to chain: flow alone.
        if not self.fusion or (f.rel_cov is None and f.valid):
            x, y, yaw = f.pose
            return OdometryPose(t_ns, x, y, yaw, f.velocity[0], f.velocity[2], f.cov, f.quality, "flow", f)
        if self._encoder_latency_ns:
            # Stamped late by a known latency: each sample is the wheel as it was that long before its stamp.
            encoder_samples = [(t - self._encoder_latency_ns, pos) for t, pos in encoder_samples]
        self._pending.extend(encoder_samples)
        gyro_turn = self._integrate_gyro(imu_samples, t_ns)  # None: no gyro, or it has gone quiet
        fu = self._fusion
        dt = (t_ns - self._t_ns) * 1e-9 if self._t_ns is not None else 0.0
        self._t_ns = t_ns
        ds = self._advance_wheel(t_ns)
        still = self._wheel_still(t_ns)
        if not still:
            self._tilt_still = None
        elif self._tilt_still is None:
            self._tilt_still = [0.0, 0.0, 0.0]  # from the next IMU sample on
        if gyro_turn is not None:
            turned = (self._roll_turned, self._pitch_turned)
            step = (turned[0] - self._tilt_turned_prev[0], turned[1] - self._tilt_turned_prev[1])
            self._tilt_turned_prev = turned
            fu.gyro_frame(gyro_turn, dt, still, math.sqrt(self._tilt_ms), self._gyro_last[1], step,
                          f.delta[2] if f.valid else None)  # fmt: skip
        elif self._yaw_axis is not None:  # an IMU whose readings stopped (without one there is nothing to restart)
            fu.gyro_interrupted()
        trusted = f.rel_cov is not None and fu.trusts(f.valid, f.quality)
        if trusted:
            wheel = pitch = None
            if fu.slip.slipping:
                self._wheel_kf = None  # what it spun stays out until the next keyframe
            if self._tilt_rows is not None and gyro_turn is not None:
                pitch = self._pitch_held
                if self._wheel_kf is not None and self._wheel_now is not None:
                    offset = self._scale.wheel_offset_at(self._lam)
                    wheel = WheelSinceKeyframe(self._wheel_now - self._wheel_kf, *offset)
            chain_turn = fu.floor_seen(f.rel, f.rel_cov, f.keyframe, self._lam, wheel, pitch)
            fu.yaw_rate = f.velocity[2]
            vx = f.velocity[0] * self._lam
            step = 0.0
            if self._last_rel is not None:
                # Distance along the heading by the flow alone: the floor's word, for slip and the scale.
                (x0, y0, _), (x1, y1, th) = self._last_rel, f.rel
                step = (x1 - x0) * math.cos(th) + (y1 - y0) * math.sin(th)
            self._floor_path += step
            self._floor_scaled += step * self._lam
            self._last_rel = (0.0, 0.0, 0.0) if f.keyframe else f.rel
            fu.memory.add(self._floor_path, fu.pose[2], f.quality)
            self._heading += chain_turn
        else:
            fu.floor_lost(ds, dt, gyro_turn, still, f.keyframe, self._scale.wheel_offset_at(self._lam))
            vx = self._wheel_speed
            self._last_rel = (0.0, 0.0, 0.0) if f.keyframe else None
        if f.keyframe and not fu.slip.slipping:
            self._wheel_kf = self._wheel_now
        elif (self._wheel_kf is None and self._wheel_now is not None and still and self._wheel_moved_t is None
              and f.rel is not None and math.hypot(f.rel[0], f.rel[1]) < self.wheel.metres_per_count):  # fmt: skip
            # The start: the wheel's first readings come LAG_S after the first keyframe, which neither it nor the
            # flow has left (a worker restarted on the move has: it waits for the next keyframe).
            self._wheel_kf = self._wheel_now
        wheel_ok = self._wheel_now is not None
        slipping = self._check_slip(t_ns, trusted)
        self._learn_scale(t_ns, trusted, slipping)
        if trusted:
            source = "fused" if wheel_ok and not slipping else "flow"
        else:
            source = "encoder+gyro" if gyro_turn is not None and fu.gyro_usable else "encoder"
        x, y, yaw = fu.pose
        if self._tilt_rows is not None and self._fusion_params.view_from_tilt:
            tilt, turned = self._tilt_at(t_ns)
            if gyro_turn is not None:
                self._learn_roll_view(turned, f.delta if trusted and f.valid and not still else None)
            x, y = self._untilted(x, y, yaw, tilt, trusted, gyro_turn is not None)
        # Published: the chain's covariance, the view's offset, and the scale's: λ's uncertainty stretches the
        # path about its start.
        cov = fu.pose_cov + fu.view_cov
        if self.online_scale:
            # var·(x, y)ᵀ(x, y) from floats (the same products np.outer forms, without its array round trip).
            v = self._scale.applied_var
            xy = x * y
            cov[:2, :2] += ((v * (x * x), v * xy), (v * xy, v * (y * y)))
        quality = f.quality if trusted else 0.0
        return OdometryPose(t_ns, x, y, yaw, vx, fu.yaw_rate, cov, quality, source, f, slipping)

    def _tilt_at(self, t_ns: int) -> tuple[tuple[float, float], float]:
        """The band-passed roll and pitch carried from the latest IMU sample to the frame's time at their rates
        (a frame falls between samples: uncarried, a frame's tilt step is 0.95 correlated with the true one, and a
        gain learnt from them came out 8 % short); and the roll integrated without the band-pass's leak, alike (a
        held roll that the leak lets go is no change of the view)."""
        h = 0.0 if self._gyro_last is None else (t_ns - self._gyro_last[0]) * 1e-9
        rate_r, rate_p = self._tilt_rate
        return (self._roll + rate_r * h, self._pitch + rate_p * h), self._roll_turned + rate_r * h

    def _learn_roll_view(self, roll: float, delta: tuple[float, float, float] | None) -> None:
        """The view's sideways shift per radian of roll, learnt from the flow's step since the last frame: a
        car-like base does not move sideways, so the flow's sideways step, less what the arc of a turn puts there
        (the step along × tan(half the turn)), is the roll's doing and noise. The pivot is a guess: the simulator's
        chassis rolls about a point at the camera's height, as the prior has it; a small car's roll centre sits
        nearer the floor, where the camera moves with the roll and its view hardly shifts. Standing still (the
        steps are then the noise alone) it is not taught."""
        step = roll - self._roll_prev
        self._roll_prev = roll
        if delta is None:
            return
        sideways = delta[1] - delta[0] * math.tan(0.5 * delta[2])
        self._view_roll_y = self._roll_view.update(step, sideways)

    def _untilted(self, x: float, y: float, yaw: float, tilt: tuple[float, float], trusted: bool,
                  tilt_fresh: bool) -> tuple[float, float]:  # fmt: skip
        """The chain's position less the view's shift by the chassis' tilt. The chain's pose is where the tilted view
        puts it: a nose-down pitch turns a downward camera's view back (the floor seems to have come forward), a
        roll to the right turns it left, by the shift of the tilt now, since the chain telescopes. A dead reckoning
        carries the shift of the last frame seen; the floor's first fit after it is chained from the keyframe the
        returning floor gives, at the tilt of then: the difference stays in the chain, and is taken out for good.
        While the IMU's readings stop, the last shift is held."""
        if trusted and tilt_fresh:
            roll, pitch = tilt
            dx = self._view_roll_x * roll + self._view_pitch_x * pitch
            dy = self._view_roll_y * roll + self._view_pitch_y * pitch
            c, s = math.cos(yaw), math.sin(yaw)
            now = (c * dx - s * dy, s * dx + c * dy)  # in the odometry frame
            if self._view_lost:
                held = self._view_shift
                self._view_baked = (self._view_baked[0] + held[0] - now[0], self._view_baked[1] + held[1] - now[1])
                self._view_lost = False
            self._view_shift = now
        elif not trusted:
            self._view_lost = True
        return x - self._view_shift[0] - self._view_baked[0], y - self._view_shift[1] - self._view_baked[1]

    # -- inputs ----------------------------------------------------------------------------------------------------
    def _integrate_gyro(self, samples: Iterable[ImuSample], t_ns: int) -> float | None:
        """The base frame's yaw rate integrated since the last frame (trapezoids between sample times); None
        without an IMU, or when its latest sample is older than GYRO_GAP_NS (a bus gone, a port down): the
        dead reckoning then holds the steering instead, and the calibration waits."""
        if self._yaw_row is None:
            return None
        a = self._yaw_row
        turn = 0.0
        last = self._gyro_last
        for smp in samples:
            if last is not None and smp.t_ns <= last[0]:
                continue  # not newer than what was integrated already
            g = smp.gyro
            wz = a[0] * g[0] + a[1] * g[1] + a[2] * g[2]
            if last is not None and smp.t_ns - last[0] <= GYRO_GAP_NS:
                h = (smp.t_ns - last[0]) * 1e-9
                turn += 0.5 * (wz + last[1]) * h
                if self._t_ns is not None:  # samples queued before the first frame tell no tilt of the drive
                    self._track_tilt(g, h)
            else:
                if last is not None:
                    self._gyro_carry = 0.0  # a gap: what was held past the last frame is not taken back either
                if self._t_ns is not None:
                    # The IMU's first sample, or the first after a gap: its rate held back to the last frame (taken
                    # back, for a sample older than it), as the latest is held on to this one, so that the frame's
                    # turn spans the frame's interval (without it such a frame read short by up to a sample period:
                    # the first standstill's bias 1.6 % low).
                    turn += wz * (smp.t_ns - self._t_ns) * 1e-9
            last = (smp.t_ns, wz)
        if last is None or t_ns - last[0] > GYRO_GAP_NS:
            # Gone quiet (or its samples delayed): the next sample starts afresh, held back to the last frame, not
            # joined by trapezoids to this stale one (whose share past it the frame before already counted).
            self._gyro_last = None
            self._gyro_carry = 0.0
            return None
        self._gyro_last = last
        # To the frame's own time, not to its latest sample (up to a sample period off, 5 ms at 200 Hz: a turn at
        # 1 rad/s is then 5 mrad off the chain's over the same frames): the latest rate held to the frame (or
        # taken back, for samples newer than it), and last frame's such share taken off again.
        held = last[1] * (t_ns - last[0]) * 1e-9
        if self._t_ns is None:
            # The first frame is the pose's origin: what the gyro turned before it (in the daemon, every sample since
            # the IMU started) is not a turn of the path, and over dt = 0 it would read as a rate without end. The
            # next frame's turn starts at this frame's time.
            self._gyro_carry = held
            return 0.0
        turn += held - self._gyro_carry
        self._gyro_carry = held
        return turn

    def _track_tilt(self, g: tuple[float, float, float], h: float) -> None:
        """The chassis' roll and pitch rates about their slow mean (their biases), as a mean square over
        TILT_MS_S."""
        (r0, r1, r2), (p0, p1, p2) = self._tilt_rows
        wx = r0 * g[0] + r1 * g[1] + r2 * g[2]
        wy = p0 * g[0] + p1 * g[1] + p2 * g[2]
        m = self._tilt_mean
        u = min(1.0, h / TILT_MEAN_S)
        m[0] += u * (wx - m[0])
        m[1] += u * (wy - m[1])
        mx, my = m
        st = self._tilt_still
        if st is not None:
            # A bias learnt by the slow mean alone (2.5 s) drifts the band-passed tilt by up to the bias × 1 s
            # meanwhile (0.5 °/s: 9 mrad, 2 mm of the view). Standing, the rates are their biases: a standstill
            # segment's mean becomes the slow mean, and until the first one is complete the rates are taken about
            # their mean so far. (Not after: the wheel still reads a standstill for its lag and first count's worth
            # of a start, while the chassis pitches back.)
            st[0] += wx * h
            st[1] += wy * h
            st[2] += h
            if not self._tilt_bias_seen:
                mx, my = st[0] / st[2], st[1] / st[2]
            if st[2] >= self._fusion_params.gyro_segment_s:
                m[0], m[1] = st[0] / st[2], st[1] / st[2]
                self._tilt_still = [0.0, 0.0, 0.0]
                self._tilt_bias_seen = True
        self._tilt_ms += min(1.0, h / TILT_MS_S) * ((wx - mx) ** 2 + (wy - my) ** 2 - self._tilt_ms)
        leak = min(1.0, h / PITCH_HP_S)
        self._pitch += (wy - my) * h - self._pitch * leak
        self._roll += (wx - mx) * h - self._roll * leak
        self._tilt_rate = (wx - mx, wy - my)
        self._roll_turned += (wx - mx) * h
        self._pitch_turned += (wy - my) * h
        self._pitch_held += min(1.0, h / PITCH_LP_S) * (self._pitch - self._pitch_held)

    def _advance_wheel(self, t_ns: int) -> float:
        """Feeds the samples old enough to be certain to have arrived; the wheel's distance since the last frame."""
        horizon = t_ns - int(LAG_S * 1e9)
        last_t = None
        track, pending, odometer = self._wheel_track, self._pending, self._odometer
        while pending and pending[0][0] <= horizon:
            t, pos = pending.popleft()
            before = odometer.count  # the distance changes exactly when the count does
            odometer.update(pos)
            if odometer.count != before:
                self._wheel_moved_t = t
            last_t = t
            track.append((t, odometer.distance_m))
        if not track:
            return 0.0
        if last_t is not None:
            while track[0][0] < last_t - int(WHEEL_SPEED_WINDOW_S * 1e9):
                track.popleft()
            span_s = (last_t - track[0][0]) * 1e-9
            speed = (track[-1][1] - track[0][1]) / span_s if span_s >= 0.5 * WHEEL_SPEED_WINDOW_S else 0.0
            if self._speed_t is not None and last_t > self._speed_t:
                # Smoothed over ~0.1 s: what the chassis' pitch follows.
                a = (speed - self._wheel_speed) / ((last_t - self._speed_t) * 1e-9)
                u = min(1.0, (last_t - self._speed_t) * 1e-9 / 0.1)
                self._wheel_accel += u * (a - self._wheel_accel)
            self._wheel_speed, self._speed_t = speed, last_t
            self._scale_wheel = (last_t, self._odometer.distance_m)
        else:
            self._scale_wheel = None
        # Carried forward to the frame at the wheel's own recent speed.
        now = track[-1][1] + self._wheel_speed * (t_ns - track[-1][0]) * 1e-9
        ds = 0.0 if self._wheel_now is None else now - self._wheel_now
        self._wheel_now = now
        return ds

    def _check_slip(self, t_ns: int, trusted: bool) -> bool:
        """The wheel's latest sample against the floor's distance at the sample's own time (the samples are LAG_S
        old or more: compared with the frame's, an acceleration would look like a slip)."""
        hist = self._floor_track
        if trusted:
            hist.add(t_ns, self._floor_scaled, self._heading)
        else:
            hist.clear()
        slip = self._fusion.slip
        if self._scale_wheel is None:
            return slip.slipping
        t, wheel = self._scale_wheel
        at = hist.at(t)
        floor, heading = (None, 0.0) if at is None else at
        pitch = self._pitch if self._tilt_rows is not None else 0.0
        return slip.check(t * 1e-9, wheel, floor, pitch, heading, self._scale.wheel_offset_at(self._lam))

    def _wheel_still(self, t_ns: int) -> bool:
        """No count for a while: the robot stands (an automobile-type chassis then cannot turn)."""
        if not self._wheel_track:
            return self._wheel_now is None  # before the wheel's first reading: the start, at rest
        if self._wheel_speed != 0.0:
            return False
        return self._wheel_moved_t is None or t_ns - self._wheel_moved_t > STILL_NS

    def _learn_scale(self, t_ns: int, trusted: bool, slipping: bool) -> None:
        sc = self._scale
        if slipping:
            sc.distrust()
        elif trusted:
            sc.floor_seen(t_ns, self._floor_path, self._heading)
        else:
            sc.interrupt()
        p = self._fusion_params
        pitch = p.pitch_sigma_rad + p.pitch_per_accel_rad * abs(self._wheel_accel)
        sc.view_sigma_m = self.camera.mount.height_m * pitch
        if self._wheel_now is not None and self._scale_wheel is not None and sc.wheel_seen(*self._scale_wheel):
            lam = sc.applied if self.online_scale else 1.0
            if lam != self._lam:
                self._fusion.rescale(lam / self._lam)
                self._lam = lam
