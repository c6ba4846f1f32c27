"""Fusion of the floor flow, the wheel encoder and the gyro on SE(2): the flow's keyframe chain as the backbone.

Why this shape (docs/estimator.md, "Fusion"): the flow's keyframe fit measures heading and sideways motion far
better than any chassis model predicts them, and the wheel measures distance, not heading. An EKF that predicts
with a chassis model and *updates* with the fit can only add the model's errors to the flow's — it did, ten times
over on bouncing and fast drives, through gated weak fits, dropped renewal frames and a dropout logic that fired
on every weak frame. Here the fit is the *input* that carries the pose, as the IMU is in an inertial navigator:

- **Floor seen** (any valid keyframe fit, whatever its quality: the flow alone chains them all): the pose is the
  keyframe's pose ⊕ the fit, its translation multiplied by the flow's scale λ (robotd/estimator/scale.py); at a
  keyframe renewal the keyframe moves to that pose. Without a gyro and with λ = 1 (a calibrated camera) the fused
  pose *is* the flow's pose, bit for bit: fused cannot lose to the flow where the flow sees the floor, by
  construction. The covariance is the fit's plus what a fit cannot see (a share of each keyframe's travel),
  composed along the chain.
- **Wheel**: measures λ (robotd/estimator/scale.py) and is checked against the floor for slip (Slip): over a short
  window the two distances must agree, or the pose is flagged `slip` and the stretch is kept out of λ. Through a
  dropout it carries the distance. While the IMU sees the chassis pitch (speeding up, braking) the flow's scale
  follows the pitch, and the wheel's distance since the keyframe weighs in by the two variances (_with_wheel);
  at a steady speed, or on a chassis that does not pitch, it weighs next to nothing.
- **Gyro**: a calibrated gyro is five to ten times surer of a keyframe's turn than the fit, so it carries the
  heading from renewal to renewal, and the flow's chain heading (the fits' turns summed) measures where it has
  got to: a Kalman filter on the heading, the gyro's bias and scale error, and the chain's random walk and view
  offset (GyroCalibration). The gyro is as good as its calibration and the chain is what calibrates it on the
  move, so with a gyro the fused heading is better than the flow's on the whole, not on every drive by
  construction (docs/estimator.md, "The gyro"). A wheel standing still holds the heading and teaches the gyro its
  bias; a gyro that disagrees with the chain again and again is not used for the heading.
- **Floor lost** (no fit): dead reckoning from the last pose — the wheel's distance along a heading from the gyro,
  or without one, the steering held (SteeringMemory: the line through heading against distance over the last
  stretch of strong fits). The flow's new keyframe, taken on the unseen floor, starts from that bridged pose.
  After a dropout longer than a few frames the returning floor's first fits are its weakest (the features crowd
  into the textured edge), so they are chained only after `return_frames` strong ones in a row.
"""

from __future__ import annotations

import math
from collections import deque
from typing import NamedTuple

import numpy as np

from robotd.estimator.params import FusionParams
from robotd.estimator.scale import WHEEL_Y_MAX_M
from robotd.estimator.se2 import compose, wrap_angle
from robotd.estimator.wheel import ROBOT_WHEEL

LAG_S = 0.02  # encoder samples are used once they are this old, so that daemon and replay use the same ones
# A single frame without a fit on a floor seen steadily for this many frames returns at once: it is a hiccup, not
# the edge of a blank patch, where fits and dropouts alternate and the fits are the weakest.
STEADY_FRAMES = 10
# A gyro that disagrees with the flow's chain by 5σ this often (rejections decaying by 0.9 a keyframe renewal: two
# within a few renewals) is not used for the heading while the floor is seen: a wrong mount, a stuck reading.
REJECTIONS_MAX = 1.5
REENABLE_RENEWALS = 100  # …and used again after this many renewals in a row that agree (3–10 s of driving)
WEAK_QUALITY_MIN = 0.05  # a weak fit's covariance grows at most (flow_weak_quality / this)²


class SteeringMemory:
    """The path's curvature over the last stretch of well-seen floor: what a dropout without a gyro holds.

    The fits just before a featureless stretch are the weakest (the features crowd into the part of the image
    that still sees texture). A line through heading against distance over the last `window_m` of strong fits is
    much steadier. How fast the steering was changing (a parabola over twice that) says how far a held κ may
    wander: hardly at all on a straight or an arc, a lot on an S-bend.
    """

    def __init__(self, window_m: float = 0.25, min_quality: float = 0.6, min_var: float = 0.002**2) -> None:
        self.window_m = window_m
        self.min_quality = min_quality
        self.min_var = min_var  # the fit's own variance ignores that the heading's errors are correlated
        self._points: deque[tuple[float, float]] = deque()  # (distance, unwrapped heading)
        self._last_heading = 0.0

    def add(self, distance_m: float, heading: float, quality: float) -> None:
        if quality < self.min_quality:
            return
        pts = self._points
        unwrapped = heading if not pts else pts[-1][1] + wrap_angle(heading - self._last_heading)
        self._last_heading = heading
        pts.append((distance_m, unwrapped))
        while abs(pts[-1][0] - pts[0][0]) > 2 * self.window_m:
            pts.popleft()

    def held(self) -> tuple[float, float, float] | None:
        """(κ, its variance, how fast κ was changing in m⁻² — 0 unless significant), or None when too little
        floor has been seen."""
        if len(self._points) < 8:
            return None
        s, th = np.array(self._points).T
        recent = s >= s[-1] - self.window_m if s[-1] >= s[0] else s <= s[-1] + self.window_m
        fit = _line(s[recent], th[recent])
        if fit is None or abs(s[-1] - s[recent][0]) < 0.5 * self.window_m:
            return None
        k, var = fit
        rate = 0.0
        if abs(s[-1] - s[0]) > 1.5 * self.window_m:
            # θ = a + κ s + ½κ' s²; the rate counts only beyond twice its standard error.
            coef, cov = np.polyfit(s - s.mean(), th, 2, cov=True)
            rate = max(0.0, abs(2 * coef[0]) - 2 * 2 * math.sqrt(max(cov[0, 0], 0.0)))
        return k, max(var, self.min_var), rate

    def clear(self) -> None:
        self._points.clear()


def _line(s: np.ndarray, th: np.ndarray) -> tuple[float, float] | None:
    """Slope of th against s and its variance, by least squares."""
    ds = s - s.mean()
    sxx = float(ds @ ds)
    if len(s) < 4 or sxx <= 0.0:
        return None
    k = float(ds @ (th - th.mean())) / sxx
    resid = th - th.mean() - k * ds
    return k, float(resid @ resid) / (len(s) - 2) / sxx


class GyroLatency:
    """How late the IMU's samples are stamped after the motion they describe, learnt from the keyframe renewals.

    A chip's low-pass filter delays its output (an MPU-6050's 98 Hz filter by 2.8 ms), and a sample read by polling
    is up to an output period old when it is stamped: a few milliseconds in all, the same from sample to sample.
    The gyro's turn between two frames' stamps is then the turn of a window that late, L·Δω short of the real one
    (Δω the change of rate across it): 5 mrad at the onset of a turn of 1 rad/s with L = 5 ms, which the heading
    carries through the turn. Each renewal measures it: the fit's turn less the gyro's (calibrated, uncorrected)
    is L·Δω plus the fit's error. Part of that error follows the same onsets: the chassis rolls into a turn and
    pitches with the speed, and a fit reads a tenth of a tilt's change as a turn (docs/research/tilt-in-the-fit.md).
    So L is fitted by least squares together with the turn a fit reads per radian of roll and of pitch change (the
    IMU's, over the renewal), each renewal weighted by its fit's variance, from a prior (imu.latency_s, this sure;
    the tilts' gains 0 ± TILT_GAIN_SIGMA). A renewal far off the fit (5σ) is a fit gone wrong: skipped.
    One renewal at a turn's onset tells L only to a few milliseconds, and a wrong L bends the turn as much as the
    latency would: the correction used (`seconds`) is the estimate's excess over its standard error, towards it
    from the prior's (a soft threshold; the fits' claimed variance is larger than their errors, so that error is
    smaller than it says). The gyro's heading lags by L times the rate's change since it started, so a new L
    corrects the heading of every frame before at once (GyroCalibration.frame)."""

    LIMIT_S = 0.05
    TILT_GAIN_SIGMA = 0.5  # rad of false turn per rad of tilt change (measured: 0.09 pitch, 0.12 roll)

    def __init__(self, start_s: float, sigma_s: float) -> None:
        self.enabled = sigma_s > 0.0
        g = self.TILT_GAIN_SIGMA**2
        # Recursive least squares: the estimate (latency, roll gain, pitch gain) and its covariance, as plain floats
        # (a 3×3 through numpy costs more in calls than in arithmetic, once a renewal).
        self._theta = [start_s, 0.0, 0.0]
        self._cov = [[sigma_s * sigma_s if self.enabled else 0.0, 0.0, 0.0], [0.0, g, 0.0], [0.0, 0.0, g]]
        self._start = start_s
        self.estimate = self.seconds = start_s

    def learn(self, residual: float, dw: float, var: float, tilt_change: tuple[float, float] = (0.0, 0.0)) -> None:
        """A renewal's fit turn less the gyro's (rad), the change of rate across it (rad/s), the fit's variance and
        the chassis' roll and pitch change over it (rad, the IMU's)."""
        if not self.enabled or var <= 0.0 or dw == 0.0:
            return
        x = (dw, tilt_change[0], tilt_change[1])
        c, th = self._cov, self._theta
        cx = [c[i][0] * x[0] + c[i][1] * x[1] + c[i][2] * x[2] for i in range(3)]
        s = var + x[0] * cx[0] + x[1] * cx[1] + x[2] * cx[2]
        miss = residual - (th[0] * x[0] + th[1] * x[1] + th[2] * x[2])
        if miss * miss > 25.0 * s:
            return
        k = [v / s for v in cx]
        self._theta = [th[i] + k[i] * miss for i in range(3)]
        self._cov = [[c[i][j] - k[i] * cx[j] for j in range(3)] for i in range(3)]
        self.estimate = min(self.LIMIT_S, max(-self.LIMIT_S, self._theta[0]))
        d = self.estimate - self._start
        self.seconds = self._start + math.copysign(max(0.0, abs(d) - math.sqrt(max(self._cov[0][0], 0.0))), d)


GYRO_BIAS_MAX_RPS = math.radians(25.0)  # a bias beyond an MPU-6050's ±20 °/s zero-rate tolerance is not one
FLOW_STILL_RAD = 0.001  # the flow's turn over a standstill segment (0.25 s) below which the chassis did not turn


class _Standstill:
    """A standstill segment's gyro readings, frame by frame, and what the flow saw over it."""

    __slots__ = ("_flow_whole", "_frames", "flow_turn", "seconds", "turn")

    def __init__(self) -> None:
        self.turn = self.seconds = self.flow_turn = 0.0
        self._frames: list[tuple[float, float]] = []
        self._flow_whole = True

    def add(self, turn: float, dt: float, flow_turn: float | None) -> None:
        self.turn += turn
        self.seconds += dt
        self._frames.append((turn, dt))
        if flow_turn is None:
            self._flow_whole = False
        else:
            self.flow_turn += flow_turn

    def steady(self, noise_rps_rthz: float) -> bool:
        """Whether the gyro read one rate over the segment: its two halves' mean rates agree within 10σ of the
        gyro's white noise (5σ, doubled: the frames' turns share samples at their ends). A bias does; a knock or
        a lift, which comes and goes, does not."""
        first = [0.0, 0.0]
        for turn, dt in self._frames:
            if first[1] >= 0.5 * self.seconds:
                break
            first[0] += turn
            first[1] += dt
        t1, t2 = first[1], self.seconds - first[1]
        if t1 <= 0.0 or t2 <= 0.0:
            return False
        diff = first[0] / t1 - (self.turn - first[0]) / t2
        sigma = 2.0 * noise_rps_rthz * math.sqrt(1.0 / t1 + 1.0 / t2)
        return abs(diff) <= 5.0 * sigma

    def flow_still(self) -> bool:
        """Whether the flow saw the floor on every frame of the segment and no turn over it."""
        return self._flow_whole and abs(self.flow_turn) < FLOW_STILL_RAD


class GyroCalibration:
    """The gyro's yaw-rate bias b (rad/s) and scale error g, learnt against the flow's heading, and the heading the
    two give together at each keyframe renewal.

    measured ω = (1 + g)·ω_true + b + noise. A Kalman filter on (θ, b, g, W, V): θ the heading of the flow's current
    keyframe, and the flow's chain heading c (its fits' turns summed) as a measurement of it, c = θ + W + V. W is
    the chain's random walk (each renewal's fit error stays in the chain), V what the view adds and takes back (the
    body leaning in a turn and bouncing shows the camera the floor turned a little: a few mrad, gone when the lean
    is). Between renewals the calibrated gyro carries θ: θ_n = θ + (G − b·T)/(1 + g). So a turn is the gyro's where
    the gyro is surer than the fits, the chain's heading pulls θ back where the gyro's calibration drifts, and what
    the view does to the chain for a second is not taken for a wrong gyro.
    The bias and scale's errors are the same from renewal to renewal: the filter carries them as such (the cross
    terms of P). A wheel standing still holds the heading: the gyro's whole reading is then its bias.
    """

    def __init__(self, p: FusionParams) -> None:
        self.p = p
        # The configured calibration (imu.gyro_bias_rps, imu.gyro_scale, imu.latency_s) is where the filter starts,
        # with the noise model's uncertainty about it (a power-on bias is not the one calibrated): it goes on
        # learning from there.
        self.x = np.zeros(5)  # θ, b, g, W, V
        self.P = np.zeros((5, 5))
        self._configured_calibration()
        self.chain = 0.0  # c: the flow's own heading at the current keyframe
        self.renewals = 0  # keyframe renewals where the gyro and the chain met
        self.rejected = 0  # …where the two disagreed by more than 5σ: the chain's heading taken
        # False once the gyro has disagreed with the chain too often: the heading is then the chain's, and the
        # dropouts hold the steering, until REENABLE_RENEWALS renewals in a row agree again.
        self.consistent = True
        self._recent_rejections = 0.0  # rejections, decaying by 0.9 a renewal
        self._clean = 0  # renewals in a row without a rejection
        self._turn = 0.0  # the gyro's turn since the keyframe, over _span seconds of driving
        self._span = 0.0
        self._whole = True  # every frame since the keyframe had a gyro reading
        self._still = _Standstill()
        self.tilt_rate = 0.0
        self._rate: float | None = None  # the measured yaw rate at the last frame (None: unknown, or after a gap)
        self._fix = 0.0  # the latency's correction of the turn since the keyframe…
        self._dw = 0.0  # …and the change of rate over it
        self._tilt = [0.0, 0.0]  # …and of the chassis' roll and pitch (rad)
        self.frame_fix = 0.0  # the latency's correction of this frame's turn
        self._omega = self._applied = 0.0  # the rate's change since the start, and the corrections made for it

    def _configured_calibration(self) -> None:
        """b, g and the stamps' latency back to the configured calibration, as unsure as the noise model says,
        uncorrelated."""
        p = self.p
        self.x[1:3] = (p.gyro_bias_rps, p.gyro_scale - 1.0)
        self.P[1:3, :] = self.P[:, 1:3] = 0.0
        self.P[1, 1], self.P[2, 2] = p.gyro_bias_sigma_rps**2, p.gyro_scale_sigma**2
        self._bias_told = False  # no standstill has told the bias since
        self.latency = GyroLatency(p.gyro_latency_s, p.gyro_latency_sigma_s)

    @property
    def bias(self) -> float:
        return float(self.x[1])

    @property
    def scale(self) -> float:
        return 1.0 + float(self.x[2])

    @property
    def heading_var(self) -> float:
        return float(self.P[0, 0])

    def true_turn(self, gyro_turn: float, dt: float) -> float:
        """The change of heading that a measured gyro turn over dt means."""
        return (gyro_turn - self.x[1] * dt) / (1.0 + self.x[2])

    def turn_variance(self, dt: float, turn: float, elapsed_s: float = 0.0) -> float:
        """Variance that true_turn over one frame adds to a heading integrated since elapsed_s before it: white
        noise, and what b and g are not sure of. The bias's error is the same in every frame, so over a dropout of
        T seconds it grows the heading's variance as P_b·T², not P_b·T·dt: this frame adds P_b·((T + dt)² − T²)."""
        p = self.p
        coherent = (elapsed_s + dt) ** 2 - elapsed_s**2
        return p.gyro_noise_rps_rthz**2 * dt + self.P[1, 1] * coherent + self.P[2, 2] * turn * turn

    # -- per frame -------------------------------------------------------------------------------------------------
    def frame(self, gyro_turn: float, dt: float, still: bool, tilt_rate: float = 0.0, rate: float | None = None,
              tilt_step: tuple[float, float] = (0.0, 0.0), flow_turn: float | None = None) -> None:  # fmt: skip
        """One frame's gyro turn over dt: summed towards the next renewal, or, the wheel standing, its bias.
        tilt_rate: how fast the chassis rolls and pitches lately (rad/s rms), which sizes the chain's view offset;
        rate: the measured yaw rate at the frame (rad/s), whose change the stamps' latency shortens the turn by;
        tilt_step: the chassis' roll and pitch change since the last frame (rad), which GyroLatency allows for;
        flow_turn: the flow's turn over the frame (None: no fit), which tells a standstill from a creep."""
        self.tilt_rate = tilt_rate
        dw = 0.0 if rate is None or self._rate is None else rate - self._rate
        self._rate = rate
        self._omega += dw
        self.frame_fix = 0.0
        if not still:
            # The gyro's heading lags the true one by L times the rate's change since it started: a new estimate of
            # L corrects the heading at once, for every frame before.
            self.frame_fix = self.latency.seconds * self._omega - self._applied
            self._applied += self.frame_fix
            self._turn += gyro_turn + self.frame_fix
            self._fix += self.frame_fix
            self._dw += dw
            self._tilt[0] += tilt_step[0]
            self._tilt[1] += tilt_step[1]
            self._span += dt
            self._still = _Standstill()
            return
        st = self._still
        st.add(gyro_turn, dt, flow_turn)
        if st.seconds >= self.p.gyro_segment_s:
            self._standstill(st)
            self._still = _Standstill()

    def interrupted(self) -> None:
        """A frame without a gyro reading: the turn since the keyframe is not the gyro's to tell."""
        self._whole = False
        self._still = _Standstill()
        self._rate = None

    def restart(self, heading: float, heading_var: float) -> None:
        """A keyframe taken off the chain (a dropout's bridged pose): the heading and the chain start from it."""
        x, P = self.x, self.P
        x[0] = self.chain = heading
        x[3] = x[4] = 0.0
        P[0, :] = P[:, 0] = P[3, :] = P[:, 3] = P[4, :] = P[:, 4] = 0.0
        P[0, 0] = heading_var
        # The heading is given anew: its lag, if any, is in what it was given; the gyro's is counted from here.
        self._omega = self._applied = 0.0
        self._turn = self._span = self._fix = self._dw = 0.0
        self._tilt = [0.0, 0.0]
        self._whole = True

    def renew(self, flow_turn: float, flow_var: float) -> float:
        """The flow's keyframe renews, its fit's turn since the last one flow_turn (its error's variance flow_var,
        which stays in the chain): returns the new keyframe's heading."""
        p = self.p
        span, gturn, whole, fix, dw, tilt = self._span, self._turn, self._whole, self._fix, self._dw, self._tilt
        self._turn = self._span = self._fix = self._dw = 0.0
        self._tilt = [0.0, 0.0]
        self._whole = True
        x, P = self.x, self.P
        self.chain += flow_turn
        if not whole or span <= 0.0:
            # No gyro to carry the heading: the fit's turn, whose error is then the heading's, not the chain's offset.
            x[0] += flow_turn
            P[0, 0] += flow_var
            return self._heading_out()
        b, g = float(x[1]), float(x[2])
        s = 1.0 + g
        turn = (gturn - b * span) / s
        a = math.exp(-span / p.flow_view_tau_s)
        f = np.eye(5)
        f[0, 1], f[0, 2], f[4, 4] = -span / s, -turn / s, a
        P = f @ P @ f.T
        P[0, 0] += p.gyro_noise_rps_rthz**2 * span / (s * s)
        P[1, 1] += p.gyro_bias_walk_rps_rts**2 * span
        P[3, 3] += flow_var
        # The view offset's size follows the chassis' roll and pitch (a still chassis shows the floor as it is).
        view = min(p.flow_view_yaw_rad, p.flow_view_min_rad + p.flow_view_per_tilt_s * self.tilt_rate)
        P[4, 4] += view * view * (1.0 - a * a)
        x[0] += turn
        x[4] *= a
        # The chain's heading measures θ + W + V.
        innov = self.chain - (x[0] + x[3] + x[4])
        ph = P[:, 0] + P[:, 3] + P[:, 4]
        S = ph[0] + ph[3] + ph[4] + 1e-14
        if innov * innov > 25.0 * S:
            # 5σ apart: a fit gone wrong, or a gyro that is (a wrong mount, a stuck reading). Either way the chain
            # is what the flow alone would say: the heading follows it, as without a gyro, and is as unsure as the
            # disagreement. A gyro that disagrees again soon is not used for the heading any more (`consistent`).
            self.rejected += 1
            self._recent_rejections = self._recent_rejections * 0.9 + 1.0
            self._clean = 0
            x[0] += innov
            P[0, 0] += innov * innov
            self.P = P
            if self.consistent and self._recent_rejections > REJECTIONS_MAX:
                # From now the heading is the chain's, and the filter runs on in the shadow from the configured
                # calibration again (what it learnt from a wrong gyro is wrong), the chain's heading its start.
                self.consistent = False
                self._configured_calibration()
                self.restart(self.chain, float(self.P[0, 0]))
            return self._heading_out()
        self._recent_rejections *= 0.9
        self._clean += 1
        # The fit's turn less the gyro's without the latency's correction measures the latency (GyroLatency).
        # Its noise: the fit's, and what the bias and scale are not yet sure of over this renewal.
        raw = (gturn - fix - b * span) / s
        self.latency.learn(flow_turn - raw, dw / s, flow_var + P[1, 1] * span * span + P[2, 2] * raw * raw,
                           (tilt[0], tilt[1]))  # fmt: skip
        if not self.consistent and self._clean >= REENABLE_RENEWALS:
            # Agreeing again for long: the gyro carries the heading again, from the chain's.
            self.consistent = True
            self.restart(self.chain, float(P[0, 0]))
            return self.chain
        k = ph / S
        x += k * innov
        self.P = P - np.outer(k, ph)
        self.renewals += 1
        return self._heading_out()

    def _heading_out(self) -> float:
        """The keyframe's heading: the filter's, or, while the gyro is not trusted, the chain's own."""
        return float(self.x[0]) if self.consistent else self.chain

    def _standstill(self, st: _Standstill) -> None:
        """The wheel stood for a segment: the heading held, the gyro's whole reading is its bias."""
        p = self.p
        P = self.P
        gyro_turn, duration_s = st.turn, st.seconds
        P[1, 1] += p.gyro_bias_walk_rps_rts**2 * duration_s
        innov = gyro_turn - float(self.x[1]) * duration_s
        S = P[1, 1] * duration_s * duration_s + p.gyro_noise_rps_rthz**2 * duration_s
        confirmed = st.steady(p.gyro_noise_rps_rthz) and st.flow_still()  # one rate read, the flow saw no turn
        if innov * innov > 25.0 * S:
            # 5σ off what the bias is thought to be: a knock, the robot lifted or pushed, not the gyro's error —
            # unless no standstill has told the bias yet, the reading was steady over the segment, and the flow,
            # seeing the floor throughout, saw no turn. Then it is a bias the prior did not allow for (an
            # uncalibrated MEMS gyro's is specified to ±20 °/s, the prior is 0.57 °/s), and the bias's variance is
            # widened to take it. Once told, a segment that far off is a creep the wheel does not count (3 mm/s on
            # a 1 m radius turns 3 mrad/s and is under the flow's 1 mrad) as likely as a bias that jumped; and the
            # flow's turn is not taken off the gyro's (its noise over a segment, 0.01–0.5 mrad, is more than the
            # gyro's).
            rate = innov / duration_s
            if self._bias_told or not confirmed or abs(float(self.x[1]) + rate) > GYRO_BIAS_MAX_RPS:
                return
            P[1, 1] = max(P[1, 1], rate * rate)
            S = P[1, 1] * duration_s * duration_s + p.gyro_noise_rps_rthz**2 * duration_s
        # Told only by a standstill the flow confirmed: one it did not see (before its first fit, the robot lifted)
        # may hold a disturbance under the gate, which must not shut out a later segment that tells the truth.
        self._bias_told = self._bias_told or confirmed
        ph = P[:, 1] * duration_s
        k = ph / S
        k[0] = 0.0  # the heading stays where the chain has it (its correlation with b is tiny after a standstill)
        self.x += k * innov
        self.P = P - np.outer(k, ph) - np.outer(ph, k) + np.outer(k, k) * S


class Slip:
    """The wheel against the floor over `slip_window_s`: a disagreement beyond tolerance is a slip or a skid.

    The flag holds while the wheel keeps disagreeing and `slip_hold_s` after."""

    def __init__(self, p: FusionParams) -> None:
        self.p = p
        self.slipping = False
        self.events = 0
        # The floor's distance moves with the chassis' pitch: its view by view_shift_m per radian of pitch change,
        # its scale by scale_per_rad per radian (Odometry sets both from the camera; 0: not allowed for).
        self.view_shift_m = 0.0
        self.scale_per_rad = 0.0
        self._window: deque[tuple[float, float, float, float, float]] = deque()
        self._last_t = -1e18

    def check(self, t_s: float, wheel_m: float, floor_m: float | None, pitch: float = 0.0, heading: float = 0.0,
              wheel_offset: tuple[float, float] = (0.0, 0.0)) -> bool:  # fmt: skip
        """Compares the wheel's distance now with the floor's (None: no floor to compare: cleared); True if slipping.
        pitch: the chassis' pitch now as the IMU sees it (rad; 0 without one); heading: the path's, unwrapped;
        wheel_offset: where the encoder's wheel rolls, left of the centre line, and how sure that is (m: the scale's
        fit). The wheel rolls y·Δθ less than the base over a turn Δθ."""
        p = self.p
        if floor_m is None:
            self._window.clear()
            return self.slipping
        w = self._window
        w.append((t_s, wheel_m, floor_m, pitch, heading))
        while w[0][0] < t_s - p.slip_window_s:
            w.popleft()
        t0, w0, f0, pitch0, heading0 = w[0]
        if t_s - t0 >= 0.5 * p.slip_window_s:
            turn = heading - heading0
            y, y_sigma = wheel_offset
            dw, df = wheel_m - w0, floor_m - f0 - y * turn
            # A pitch that changes over the window shifts the floor's view; one that is held scales its distance
            # (speeding up and braking): neither is the wheel's doing. Nor is the wheel's offset's uncertainty.
            held = max(abs(pitch), abs(pitch0))
            pitched = self.view_shift_m * abs(pitch - pitch0) + self.scale_per_rad * held * abs(df)
            # (2σ, but no more than a rear wheel can be off what was learnt: a wide prior would hide real slips)
            offset = min(2.0 * y_sigma, WHEEL_Y_MAX_M + abs(y)) * abs(turn)
            if abs(dw - df) > p.slip_tol_m + p.slip_tol_frac * abs(df) + pitched + offset:
                if not self.slipping:
                    self.events += 1
                self.slipping = True
                self._last_t = t_s
                return True
        if self.slipping and t_s - self._last_t > p.slip_hold_s:
            self.slipping = False
        return self.slipping


def _chain_cov(kf, kf_cov, rel, rel_cov, lam, xy, yaw) -> np.ndarray:
    """Covariance of kf ⊕ rel: J_kf·P_kf·J_kfᵀ + J_rel·(λ²·rel_cov + the unmodelled xy, yaw)·J_relᵀ, written out
    (3×3 numpy products cost more in call overhead than in arithmetic: this runs every frame)."""
    c, s = math.cos(kf[2]), math.sin(kf[2])
    a = -s * rel[0] - c * rel[1]  # ∂x/∂θ_kf
    b = c * rel[0] - s * rel[1]  # ∂y/∂θ_kf
    (p00, p01, p02), (_, p11, p12), (_, _, p22) = kf_cov.tolist()
    # J_kf = [[1, 0, a], [0, 1, b], [0, 0, 1]]
    q00 = p00 + 2 * a * p02 + a * a * p22
    q01 = p01 + a * p12 + b * p02 + a * b * p22
    q11 = p11 + 2 * b * p12 + b * b * p22
    q02, q12 = p02 + a * p22, p12 + b * p22
    (r00, r01, r02), (_, r11, r12), (_, _, r22) = rel_cov.tolist()
    l2 = lam * lam
    r00, r01, r11 = l2 * r00 + xy, l2 * r01, l2 * r11 + xy
    r02, r12, r22 = lam * r02, lam * r12, r22 + yaw
    # J_rel = the rotation by θ_kf (on x, y), 1 on yaw
    cc, ss, cs = c * c, s * s, c * s
    t00 = cc * r00 - 2 * cs * r01 + ss * r11
    t11 = ss * r00 + 2 * cs * r01 + cc * r11
    t01 = cs * (r00 - r11) + (cc - ss) * r01
    t02, t12 = c * r02 - s * r12, s * r02 + c * r12
    return np.array([[q00 + t00, q01 + t01, q02 + t02], [q01 + t01, q11 + t11, q12 + t12],
                     [q02 + t02, q12 + t12, p22 + r22]])  # fmt: skip


class WheelSinceKeyframe(NamedTuple):
    """The encoder's wheel over the flow's keyframe so far: its distance (m, signed), and where it rolls, left of
    the centre line (the scale's fit: robotd/estimator/scale.py)."""

    distance_m: float
    offset_m: float
    offset_sigma_m: float


class Fusion:
    """The fused pose, one frame at a time: see the module docstring. Pure; Odometry drives it."""

    def __init__(self, params: FusionParams | None = None, count_m: float = ROBOT_WHEEL.metres_per_count, *,
                 gyro: bool = False, lever_m: tuple[float, float] = (0.0, 0.0)) -> None:  # fmt: skip
        self.p = params or FusionParams()
        # The camera's optical centre on the base (x ahead, y left, m): λ scales the camera's motion, not the
        # lever arm's swing in a turn. (0, 0): λ scales the base's motion, as before this was known.
        self.lever_m = (float(lever_m[0]), float(lever_m[1]))
        self.count_m = count_m
        # The flow's scale change per radian of the chassis' pitch (Odometry sets it from the camera; 0: the wheel
        # never carries the distance where the floor is seen).
        self.pitch_scale = 0.0
        self.gyro = GyroCalibration(self.p) if gyro else None
        self.slip = Slip(self.p)
        self.kf = (0.0, 0.0, 0.0)  # the pose of the flow's current keyframe
        self.kf_cov = np.zeros((3, 3))
        self.pose = (0.0, 0.0, 0.0)
        self.pose_cov = np.zeros((3, 3))  # the chain's (or the dead reckoning's)
        self.view_cov = np.diag([self.p.view_sigma_m**2, self.p.view_sigma_m**2, self.p.view_sigma_rad**2])
        self.yaw_rate = 0.0
        self.in_dropout = False
        self.memory = SteeringMemory()
        self._started = False
        self._dropout_frames = 0
        self._seen_run = self._run_before = 0  # frames chained in a row (now, and before the dropout)
        self._strong = 0
        self._bridge = np.zeros(4)  # x, y, yaw, κ (the held steering, without a gyro)
        self._bridge_cov = np.zeros((4, 4))
        self._kappa_sigma = self.p.dropout_curvature_sigma
        self._kf_frames = 0  # frames chained since the keyframe
        self._quality = 1.0  # of the fit trusts() was last asked about: the one floor_seen chains
        self._kf_quality = 1.0  # of the fit that made the keyframe (0: taken on unseen floor)
        self._dropout_s = 0.0  # seconds carried by the gyro in this dropout

    # -- the floor seen: the chain -----------------------------------------------------------------------------
    def floor_seen(self, rel: tuple[float, float, float], rel_cov: np.ndarray, keyframe: bool, lam: float,
                   wheel: WheelSinceKeyframe | None = None, pitch: float | None = None) -> float:  # fmt: skip
        """Chains a fit; returns the change of heading since the last frame. wheel: the wheel since the keyframe
        (None: no wheel, one that slips or slipped since, or none read yet at the keyframe); pitch: the chassis'
        pitch as the IMU sees it (rad, about its slow mean; None: no IMU, or its readings stopped)."""
        p = self.p
        travel = math.hypot(rel[0], rel[1])
        self._kf_frames += 1
        # The floor's motion a frame, averaged since the keyframe: the more the floor moves between frames (and
        # smears within one), the worse the tracks' sub-pixel agreement, and the heading's error per keyframe grows
        # beyond what the fit's own residuals show (docs/estimator.md, "Fusion").
        motion = max(0.0, travel / self._kf_frames - p.flow_motion_free_m)
        xy = p.flow_cov_floor_m**2 + p.flow_walk_m**2 * travel
        yaw = (p.flow_cov_floor_m / 0.05) ** 2 + (p.flow_yaw_walk_rad**2 + p.flow_yaw_motion_rad**2 * motion) * travel
        # A weak fit (few tracks, many outliers: the edge of a blank patch) is worse than its residuals say: the
        # outliers that were kept bias it. So is every fit against a keyframe taken on such a view (its features
        # crowd into the textured edge). The fit's covariance grows as (weak / quality)², quality the lower of the
        # fit's and its keyframe's (at least WEAK_QUALITY_MIN).
        quality = min(self._quality, self._kf_quality)
        if quality < p.flow_weak_quality:
            rel_cov = rel_cov * (p.flow_weak_quality / max(quality, WEAK_QUALITY_MIN)) ** 2
        renewal = keyframe and self.gyro is not None
        if renewal:
            # The new keyframe's heading: the gyro's and the chain's together (GyroCalibration).
            heading = self.gyro.renew(rel[2], float(rel_cov[2, 2]) + yaw)
            rel = (rel[0], rel[1], wrap_angle(heading - self.kf[2]))
        scaled = (lam * rel[0], lam * rel[1], rel[2])
        if lam != 1.0 and self.lever_m != (0.0, 0.0):
            # λ scales the camera's motion, not the base's: the base's is the camera's less the lever arm's swing
            # in the turn, (R(θ) − I)·m, which the flow got right whatever the height. So the base moved
            # λ·rel + (λ − 1)·(R(θ) − I)·m.
            c, s = math.cos(rel[2]), math.sin(rel[2])
            mx, my = self.lever_m
            k = lam - 1.0
            scaled = (scaled[0] + k * ((c - 1.0) * mx - s * my), scaled[1] + k * (s * mx + (c - 1.0) * my), rel[2])
        if wheel is not None and pitch is not None and self.pitch_scale > 0.0 and p.wheel_under_pitch:
            scaled, rel_cov = self._with_wheel(scaled, rel_cov, lam, wheel, pitch)
        before = self.pose
        self.pose = compose(self.kf, scaled)
        self.pose_cov = _chain_cov(self.kf, self.kf_cov, scaled, rel_cov, lam, xy, yaw)
        if renewal and self.gyro.consistent:
            # The heading's variance as the gyro's filter has it (the chain's sum of independent turns would not
            # know the gyro's calibration errors are the same from keyframe to keyframe); its correlation with the
            # position kept.
            cov = self.pose_cov
            var = self.gyro.heading_var
            r = math.sqrt(var / cov[2, 2]) if cov[2, 2] > 0.0 else 0.0
            cov[:2, 2] *= r
            cov[2, :2] *= r
            cov[2, 2] = var
        if keyframe:
            self._take_keyframe(self.pose_cov)
        self._quality = 0.0  # consumed: a frame trusts() was not asked about has no fit
        self._started = True
        self.in_dropout = False
        self._dropout_frames = 0
        self._seen_run += 1
        return wrap_angle(self.pose[2] - before[2])

    def _with_wheel(
        self,
        scaled: tuple[float, float, float],
        rel_cov: np.ndarray,
        lam: float,
        wheel: WheelSinceKeyframe,
        pitch: float,
    ) -> tuple[tuple[float, float, float], np.ndarray]:
        """The distance since the keyframe: the flow's and the wheel's, each weighted by its variance; with the
        fit's covariance (a new array) carried through the blend.

        The flow's scale follows the camera's pitch: a chassis that pitches back as it speeds up and forward as it
        brakes moves the floor it sees nearer or further, by pitch_scale × the pitch (about 1.2 for a camera 15°
        ahead: 4 % at 2°), and the chain keeps what the keyframes measured meanwhile. The IMU sees the pitch; at a
        steady speed, or on a chassis that does not pitch, the wheel weighs as much as a strong fit's own variance
        against its counts: next to nothing (more against a weak fit, whose covariance is inflated)."""
        x, y, th = scaled
        # The signed distance along the chord (a car-like base moves along its heading: the chord runs at half the
        # turn), which the wheel's signed distance measures; only that component moves.
        ux, uy = math.cos(0.5 * th), math.sin(0.5 * th)
        along = x * ux + y * uy
        (c00, c01, c02), (_, c11, c12), (_, _, c22) = rel_cov.tolist()
        fit_var = lam * lam * (ux * ux * c00 + 2 * ux * uy * c01 + uy * uy * c11)  # of `scaled`, along the way
        pitch_var = (self.pitch_scale * pitch * along) ** 2
        # The encoder's wheel rolls (1 − κ·y) times the base's distance on a turn of curvature κ, y its offset from
        # the centre line (as the scale's fit has learnt it, with its uncertainty).
        kappa = th / along if abs(along) > 1e-6 else 0.0
        base_m = wheel.distance_m / max(0.5, 1.0 - kappa * wheel.offset_m)
        wheel_var = ((self.p.wheel_scale_sigma**2 + (kappa * wheel.offset_sigma_m) ** 2) * base_m * base_m
                     + self.count_m * self.count_m / 6.0)  # fmt: skip
        g = wheel_var / (fit_var + pitch_var + wheel_var)  # the flow's share
        c = 1.0 - g
        d = c * (base_m - along)
        # The fit's covariance through the blend: along ← g·along + (1 − g)·wheel is J = I − (1 − g)·uuᵀ on x, y (it
        # commutes with λ, so the fit's units stay), plus the pitch's and the wheel's own variances by their shares:
        # J·P·Jᵀ + q·uuᵀ, positive semi-definite by construction. Written out: this runs every frame.
        a00, a01, a11 = 1.0 - c * ux * ux, -c * ux * uy, 1.0 - c * uy * uy  # J's x, y block (symmetric)
        t00, t01 = a00 * c00 + a01 * c01, a00 * c01 + a01 * c11  # A·P_xy
        t10, t11 = a01 * c00 + a11 * c01, a01 * c01 + a11 * c11
        q = (g * g * pitch_var + c * c * wheel_var) / (lam * lam)
        p00 = t00 * a00 + t01 * a01 + q * ux * ux
        p01 = t00 * a01 + t01 * a11 + q * ux * uy
        p11 = t10 * a01 + t11 * a11 + q * uy * uy
        p02, p12 = a00 * c02 + a01 * c12, a01 * c02 + a11 * c12
        cov = np.array([[p00, p01, p02], [p01, p11, p12], [p02, p12, c22]])
        return (x + d * ux, y + d * uy, th), cov

    def trusts(self, valid: bool, quality: float) -> bool:
        """Whether this frame's fit is chained: always, except just after a real dropout, until the floor has
        given `return_frames` strong fits in a row."""
        self._quality = quality  # floor_seen's fit, when it is chained
        if not valid:
            return False
        if not self._started or not self.in_dropout:
            return True  # the first fits (a start, a restarted worker) are the floor's, not a blank edge's
        if self._dropout_frames <= 1 and self._run_before >= STEADY_FRAMES:
            return True
        self._strong = self._strong + 1 if quality >= self.p.return_quality else 0
        return self._strong >= self.p.return_frames

    # -- the floor lost: dead reckoning ------------------------------------------------------------------------
    def floor_lost(self, ds: float, dt: float, gyro_turn: float | None, still: bool, keyframe: bool,
                   wheel_offset: tuple[float, float] = (0.0, 0.0)) -> None:  # fmt: skip
        """ds: the wheel's distance since the last frame; gyro_turn: the gyro's integrated yaw rate over dt (None
        without a gyro); still: the wheel has not turned lately; wheel_offset: where the encoder's wheel rolls, left
        of the centre line, and how sure that is (m: the scale's fit)."""
        p = self.p
        if not self.in_dropout:
            self._begin_dropout()
        self._dropout_frames += 1
        x, P = self._bridge, self._bridge_cov
        f = np.eye(4)
        q = np.zeros((4, 4))
        if still:
            turn = 0.0  # an automobile-type chassis cannot turn on the spot
        elif gyro_turn is not None and self.gyro_usable:
            # This frame's latency correction (GyroCalibration.frame, called before): used once, so a frame whose
            # gyro_frame was not called cannot take an earlier frame's.
            fix, self.gyro.frame_fix = self.gyro.frame_fix, 0.0
            turn = self.gyro.true_turn(gyro_turn + fix, dt)
            # The calibration's bias error is coherent over the dropout (it is short against the time the bias
            # takes to wander); the heading's cross-covariance with the position it bends is left out.
            q[2, 2] = self.gyro.turn_variance(dt, turn, self._dropout_s)
            self._dropout_s += dt
        else:
            turn = x[3] * ds
            f[2, 3] = ds
            q[2, 2] = p.dropout_yaw_sigma**2 * abs(ds)
            q[3, 3] = self._kappa_sigma**2 * abs(ds)
        # The encoder's wheel rolls y·turn less than the base in a turn (y left of the centre line).
        y, y_sigma = wheel_offset
        ds = ds + y * turn
        th = x[2] + 0.5 * turn
        c, s = math.cos(th), math.sin(th)
        x[0] += c * ds
        x[1] += s * ds
        x[2] = wrap_angle(x[2] + turn)
        f[0, 2], f[1, 2] = -s * ds, c * ds
        lateral = p.dropout_lateral_sigma**2 * abs(ds)
        along = (p.wheel_scale_sigma * ds) ** 2 + (y_sigma * turn) ** 2
        q[0, 0] += along * c * c + lateral * s * s
        q[1, 1] += along * s * s + lateral * c * c
        q[0, 1] = q[1, 0] = (along - lateral) * s * c
        self._bridge_cov = f @ P @ f.T + q
        self.pose = (float(x[0]), float(x[1]), float(x[2]))
        self.pose_cov = self._bridge_cov[:3, :3].copy()
        self.yaw_rate = turn / dt if dt > 0 else 0.0
        if keyframe:  # the flow's new keyframe is this (bridged) frame
            self._take_keyframe(self.pose_cov.copy())
            if self.gyro is not None:
                self.gyro.restart(self.pose[2], float(self.pose_cov[2, 2]))
        self._quality = 0.0

    def _take_keyframe(self, cov: np.ndarray) -> None:
        """The pose now is the flow's new keyframe: the chain goes on from it, with cov and this frame's quality."""
        self.kf, self.kf_cov = self.pose, cov
        self._kf_frames = 0
        self._kf_quality = self._quality

    def _begin_dropout(self) -> None:
        p = self.p
        self.in_dropout = True
        self._strong = 0
        self._dropout_frames = 0
        self._dropout_s = 0.0
        self._run_before, self._seen_run = self._seen_run, 0
        self._bridge = np.array([*self.pose, 0.0])
        self._bridge_cov = np.zeros((4, 4))
        self._bridge_cov[:3, :3] = self.pose_cov
        self._bridge_cov[:2, :2] += np.eye(2) * self.count_m**2 / 6.0  # the wheel's quantisation at both ends
        self._kappa_sigma = p.dropout_curvature_sigma
        held = self.memory.held() if self._started else None
        if held is None:
            self._bridge_cov[3, 3] = 0.0 if not self._started else 1.0
        else:
            k, var, rate = held
            self._bridge[3] = k
            self._bridge_cov[3, 3] = var
            # A κ changing at rate κ' drifts κ'·L over L metres: as a random walk, σ = κ'·√L (L ≈ 0.5 m).
            self._kappa_sigma = max(self._kappa_sigma, 0.7 * rate)
        self.memory.clear()

    # -- the gyro ---------------------------------------------------------------------------------------------
    @property
    def gyro_usable(self) -> bool:
        """There is a gyro and it agrees with the floor (GyroCalibration.consistent)."""
        return self.gyro is not None and self.gyro.consistent

    def gyro_frame(self, gyro_turn: float, dt: float, still: bool, tilt_rate: float = 0.0,
                   rate: float | None = None, tilt_step: tuple[float, float] = (0.0, 0.0),
                   flow_turn: float | None = None) -> None:  # fmt: skip
        """This frame's gyro turn over dt, before the frame's fit is chained; still: the wheel stands; tilt_rate:
        the chassis' recent roll and pitch rate, rms (rad/s); rate: the measured yaw rate at the frame (rad/s);
        tilt_step: the roll and pitch change since the last frame (rad); flow_turn: the flow's turn over the
        frame (None: no fit)."""
        if self.gyro is not None:
            self.gyro.frame(gyro_turn, dt, still, tilt_rate, rate, tilt_step, flow_turn)

    def gyro_interrupted(self) -> None:
        """No gyro this frame: the turn since the keyframe is the fit's alone; the standstill starts again."""
        if self.gyro is not None:
            self.gyro.interrupted()

    # -- the scale changed: the path so far is rescaled about its start ------------------------------------------
    def rescale(self, ratio: float) -> None:
        if ratio == 1.0:
            return
        r = np.array([ratio, ratio, 1.0])
        rr = np.outer(r, r)
        self.kf = (self.kf[0] * ratio, self.kf[1] * ratio, self.kf[2])
        self.kf_cov = self.kf_cov * rr
        self.pose = (self.pose[0] * ratio, self.pose[1] * ratio, self.pose[2])
        self.pose_cov = self.pose_cov * rr
        self._bridge[:2] *= ratio
        self._bridge_cov[:3, :3] *= rr
