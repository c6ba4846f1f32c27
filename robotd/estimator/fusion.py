"""EKF fusion of the floor flow and the wheel encoder on SE(2), for an automobile-type chassis.

State: pose (x, y, yaw) of the rear-axle centre, forward speed v, path curvature κ, the distance s the wheel
should have rolled, and a clone of the pose at the flow's current keyframe (stochastic cloning). The chassis
model predicts: the rear-axle centre moves along its heading and turns at v·κ — an automobile-type chassis
cannot turn on the spot, so a robot standing still keeps its heading even with no flow at all, and the
steering (κ) is what persists through a dropout, not the yaw rate. κ changes as a random walk per metre
driven.

- Flow: each frame's motion since its keyframe is a measurement of between(clone, pose), with the
  estimator's covariance plus what a fit cannot see (a small share of the keyframe's travel). Because it is
  measured against the clone, the keyframe-anchored flow keeps its property that error grows per keyframe,
  not per frame; a new keyframe re-clones the pose. While the floor is seen the chassis model is kept loose,
  so the flow, not the model, says where the robot is.
- Encoder: the odometer distance at the latest sample time t_e, carried forward to now at the wheel's own
  speed, is a measurement of s, with the quantisation of the ACE-128 (1.42 mm a count: σ = 1.42/√12 mm) and
  the uncertainty of that extrapolation. (Measuring s - v·(t - t_e) instead lets the filter explain a wheel
  that rolled further by a robot that went *slower*, whenever v is less certain than s — which it is when the
  flow is briefly gated; on a slip that drove v to -0.2 m/s at 0.3 m/s.) It only uses samples at least LAG_S
  old, so the daemon, whose samples arrive a little after their time, and `robotd replay`, which has them
  all, use the same ones and publish the same trajectory.
- Slip and skid: an encoder innovation outside the chi-square gate means the wheel claims more (or less) than
  the floor moved. The sample is rejected, the pose is flagged `slip`, and s is re-anchored to the wheel, so
  the slip does not pull the estimate; the flag holds while the wheel keeps disagreeing.
- Flow dropout (featureless floor, quality under a threshold): no flow update; the encoder's distance and the
  held steering carry the pose on with growing covariance. The steering held is the line through heading
  against distance over the last stretch of strong fits (SteeringMemory), unless the filter's own κ shows it
  has just changed; it may wander a little, or as fast as it was changing. When the flow returns it starts
  a new keyframe, cloned from the fused pose, and κ starts afresh: no jump, and the heading carried through
  keeps its (larger) variance rather than being rewritten from the first fits. A dropout that left the
  heading less sure than a couple of degrees re-anchors: that uncertainty is set aside (relative
  measurements cannot reduce it, though an EKF linearised about so loose a heading believes they can) and
  the published covariance composes it with the filter's.
"""

from __future__ import annotations

import math
from collections import deque

import numpy as np

from robotd.estimator.params import FusionParams
from robotd.estimator.se2 import between, wrap_angle
from robotd.estimator.wheel import ROBOT_WHEEL

X, Y, TH, V, K, S, XK, YK, THK = range(9)
N = 9
LAG_S = 0.02  # encoder samples are used once they are this old (see the module docstring)


class SteeringMemory:
    """The path's curvature over the last stretch of well-seen floor: what a flow dropout should hold.

    The filter's κ follows every fit, and the fits just before a featureless stretch are the weakest (the
    features crowd into the part of the image that still sees texture): on a straight its κ was 0.017 m⁻¹
    at the moment the floor went blank, which a 0.5 m dropout turned into 0.5° of heading. A line through
    heading against distance over the last `window_m` of strong fits is much steadier. How fast the
    steering was changing (a parabola over twice that) says how far a held κ may wander: hardly at all on a
    straight or an arc, a lot on an S-bend.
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


class Ekf:
    def __init__(self, params: FusionParams | None = None, count_m: float = ROBOT_WHEEL.metres_per_count) -> None:
        self.p = params or FusionParams()
        self.count_m = count_m  # one encoder count
        self.x = np.zeros(N)
        self.P = np.zeros((N, N))
        self.P[V, V] = 0.01
        self.P[K, K] = 1.0  # (1/m)²: up to a 1 m turning radius at one sigma
        self._s_anchored = False
        self._flow_rejected = 0
        self._window: deque[tuple[float, float, float]] = deque()
        self.slip = False
        self.slip_events = 0
        self._last_slip_t = -1e18
        self.in_dropout = False
        self._dropout_sigma = self.p.dropout_curvature_sigma
        self.anchor: tuple[float, float, float] = (0.0, 0.0, 0.0)
        self.anchor_cov: np.ndarray | None = None

    # -- model ----------------------------------------------------------------------------------------------
    def predict(self, dt: float) -> None:
        if dt <= 0:
            return
        x, p = self.x, self.p
        th, v, k = x[TH], x[V], x[K]
        c, s = math.cos(th), math.sin(th)
        x[X] += v * c * dt
        x[Y] += v * s * dt
        x[TH] = wrap_angle(th + v * k * dt)
        x[S] += v * dt
        f = np.eye(N)
        f[X, TH], f[X, V] = -v * s * dt, c * dt
        f[Y, TH], f[Y, V] = v * c * dt, s * dt
        f[TH, V], f[TH, K] = k * dt, v * dt
        f[S, V] = dt
        q = np.zeros(N)
        q[V] = p.accel_sigma**2 * dt
        sigma_k = self._dropout_sigma if self.in_dropout else p.curvature_sigma
        q[K] = sigma_k**2 * abs(v) * dt
        yaw_sigma, lateral_sigma = (p.dropout_yaw_sigma, p.dropout_lateral_sigma) if self.in_dropout else (
            p.yaw_sigma, p.lateral_sigma)  # fmt: skip
        q[TH] = yaw_sigma**2 * dt
        q[S] = p.wheel_sigma**2 * dt
        # Sideways model error: across the heading only.
        lat = lateral_sigma**2 * dt
        qm = np.diag(q)
        qm[X, X] += lat * s * s
        qm[Y, Y] += lat * c * c
        qm[X, Y] = qm[Y, X] = -lat * s * c
        self.P = f @ self.P @ f.T + qm

    def _update(self, innov: np.ndarray, h: np.ndarray, r: np.ndarray) -> float:
        """Kalman update; returns the innovation's NIS."""
        pht = self.P @ h.T
        s = h @ pht + r
        si = np.linalg.inv(s)
        k = pht @ si
        self.x += k @ innov
        self.x[TH] = wrap_angle(self.x[TH])
        self.x[THK] = wrap_angle(self.x[THK])
        ikh = np.eye(N) - k @ h
        self.P = ikh @ self.P @ ikh.T + k @ r @ k.T  # Joseph form: stays symmetric positive definite
        return float(innov @ si @ innov)

    # -- flow -----------------------------------------------------------------------------------------------
    def clone(self) -> None:
        """The current pose becomes the keyframe pose the next flow measurements refer to."""
        self.x[XK:THK + 1] = self.x[X:TH + 1]
        P = self.P
        P[XK:THK + 1, :] = P[X:TH + 1, :]
        P[:, XK:THK + 1] = P[:, X:TH + 1]
        P[XK:THK + 1, XK:THK + 1] = P[X:TH + 1, X:TH + 1]

    def update_flow(self, rel: tuple[float, float, float], cov: np.ndarray, quality: float = 1.0) -> float:
        x = self.x
        kf = (x[XK], x[YK], x[THK])
        pred = between(kf, (x[X], x[Y], x[TH]))
        dx, dy = x[X] - x[XK], x[Y] - x[YK]
        c, s = math.cos(x[THK]), math.sin(x[THK])
        h = np.zeros((3, N))
        h[0, X], h[0, Y], h[0, XK], h[0, YK], h[0, THK] = c, s, -c, -s, -s * dx + c * dy
        h[1, X], h[1, Y], h[1, XK], h[1, YK], h[1, THK] = -s, c, s, -c, -c * dx - s * dy
        h[2, TH], h[2, THK] = 1.0, -1.0
        innov = np.array([rel[0] - pred[0], rel[1] - pred[1], wrap_angle(rel[2] - pred[2])])
        floor = self.p.flow_cov_floor_m**2
        # The fit's covariance counts its random error only; what it cannot see (a template warped by perspective,
        # the flat field's remainder, rolling shutter) grows with the keyframe's travel.
        travel2 = rel[0] ** 2 + rel[1] ** 2
        xy = floor + self.p.flow_scale_sigma**2 * travel2
        yaw = floor / 0.05**2 + self.p.flow_yaw_sigma_per_m**2 * travel2
        r = np.array(cov, dtype=np.float64) + np.diag([xy, xy, yaw])
        nis = float(innov @ np.linalg.solve(h @ self.P @ h.T + r, innov))
        weak = quality < self.p.flow_gate_below_quality
        if weak and nis > self.p.flow_gate and self._flow_rejected < self.p.flow_gate_patience:
            # A motion the chassis cannot make (sideways, say) from a weak fit: one bad frame, not the truth.
            self._flow_rejected += 1
            return nis
        self._flow_rejected = 0
        return self._update(innov, h, r)

    def flow_lost(self, held: tuple[float, float, float] | None = None) -> None:
        """No flow this frame: the steering is held, and may wander only as a held steering wheel does.

        held (κ, its variance, how fast it was changing), from a SteeringMemory, replaces the filter's own κ
        as the dropout begins (that one follows every fit, the weakest last ones included) and sets how
        far the held steering may wander.
        """
        if not self.in_dropout:
            self._dropout_sigma = self.p.dropout_curvature_sigma
            if held is not None:
                k, var, rate = held
                # When the two disagree beyond their uncertainty the steering has just changed (a turn begins)
                # and the line over the window lags it: the filter's own κ is the better guess then.
                if (k - self.x[K]) ** 2 <= 9.0 * (self.P[K, K] + var):
                    self.x[K] = k
                    self.P[K, :] = 0.0
                    self.P[:, K] = 0.0
                    self.P[K, K] = var
                # A κ changing at rate κ' drifts κ'·L over L metres: as a random walk, σ = κ'·√L (L ≈ 0.5 m).
                self._dropout_sigma = max(self._dropout_sigma, 0.7 * rate)
        self.in_dropout = True

    def flow_seen(self) -> None:
        """The floor is seen again. What the steering was through the dropout is not known, and the first
        fits of a returning floor are its weakest; left correlated, their κ would rewrite the heading carried
        through the dropout (a random-walk κ "corrects" by half the change of κ times the length, which was
        20° too much on an S-bend and 0.2° of noise on a straight). So κ starts afresh from the flow, and
        the heading keeps its honest, larger variance."""
        if self.in_dropout:
            kk = self.P[K, K]
            self.P[K, :] = 0.0
            self.P[:, K] = 0.0
            self.P[K, K] = kk
            if self.P[TH, TH] > self.p.reanchor_yaw_sigma**2:
                self._reanchor()
        self.in_dropout = False

    def _reanchor(self) -> None:
        """Moves the pose's uncertainty into the anchor: the filter goes on from here as if this pose were
        exact, and the published covariance composes the anchor's with the filter's.

        Nothing the robot measures from now on (flow against its own keyframes, the wheel's distance) can tell
        where the dropout really left it; but an EKF linearised about a heading known to ±40° believes it can —
        on S-bends the first fits after the floor came back swung the heading by 12° and cut its σ from 44° to
        9°. With the uncertainty set aside the filter stays linear, and nothing is forgotten: it is published.
        """
        self.anchor_cov = self.pose_cov
        self.anchor = self.pose
        rest = np.ix_([V, K, S], [V, K, S])  # all but the pose and its clone
        kept = self.P[rest].copy()
        self.P[:] = 0.0
        self.P[rest] = kept

    # -- encoder --------------------------------------------------------------------------------------------
    def update_encoder(self, distance_m: float, age_s: float, t_s: float, floor_path_m: float | None = None,
                       wheel_speed: float = 0.0, speed_sigma: float = 0.0) -> bool:  # fmt: skip
        """The wheel's odometer distance, measured age_s before now; False when it is not believed (slip).

        wheel_speed (± speed_sigma) is the wheel's own recent speed, which carries the reading forward to now.
        floor_path_m is the distance the flow alone says the robot has covered (None without flow): over a
        short window the two must agree, or the wheel is slipping or skidding.
        """
        p = self.p
        r = np.array([[self.count_m**2 / 12.0 + (speed_sigma * age_s) ** 2]])
        distance_m = distance_m + wheel_speed * age_s  # where the wheel is now
        if not self._s_anchored:
            self._anchor(distance_m, r)
            return True
        if floor_path_m is None:
            self._window.clear()  # no floor to compare with: believe the wheel
        else:
            self._window.append((t_s, distance_m, floor_path_m))
            while self._window[0][0] < t_s - p.slip_window_s:
                self._window.popleft()
            t0, w0, f0 = self._window[0]
            if t_s - t0 >= 0.5 * p.slip_window_s:
                dw, df = distance_m - w0, floor_path_m - f0
                if abs(dw - df) > p.slip_tol_m + p.slip_tol_frac * abs(df):
                    return self._slipping(distance_m, t_s, r)
        h = np.zeros((1, N))
        h[0, S] = 1.0
        innov = np.array([distance_m - self.x[S]])
        nis = float(innov @ np.linalg.inv(h @ self.P @ h.T + r) @ innov)
        if nis > p.slip_gate:
            return self._slipping(distance_m, t_s, r)
        if self.slip:
            if t_s - self._last_slip_t <= p.slip_hold_s:
                self._anchor(distance_m, r)  # still distrusted: follow the wheel's zero, not its word
                return False
            self.slip = False
            self._anchor(distance_m, r)  # agreed long enough: start afresh from the wheel
            return True
        self._update(innov, h, r)
        return True

    def _slipping(self, distance_m: float, t_s: float, r: np.ndarray) -> bool:
        # The wheel and the floor disagree: trust the floor, and take the wheel's new reading as its zero.
        if not self.slip:
            self.slip_events += 1
        self._last_slip_t = t_s
        self.slip = True
        self._anchor(distance_m, r)
        return False

    def _anchor(self, distance_m: float, r: np.ndarray) -> None:
        self.x[S] = distance_m
        self.P[S, :] = 0.0
        self.P[:, S] = 0.0
        self.P[S, S] = float(r[0, 0])
        self._s_anchored = True

    @property
    def yaw_rate(self) -> float:
        return float(self.x[V] * self.x[K])

    def seed(self, v: float, yaw_rate: float) -> None:
        """Starts from a known motion (a restarted worker continues the drive)."""
        self.x[V] = v
        self.x[K] = yaw_rate / v if abs(v) > 0.02 else 0.0

    @property
    def pose(self) -> tuple[float, float, float]:
        return float(self.x[X]), float(self.x[Y]), float(self.x[TH])

    @property
    def pose_cov(self) -> np.ndarray:
        """The pose's covariance: the filter's, and the anchor's (set aside at a re-anchor) carried to here."""
        cov = self.P[X:TH + 1, X:TH + 1].copy()
        if self.anchor_cov is not None:
            ax, ay, _ = self.anchor
            j = np.array([[1.0, 0.0, -(self.x[Y] - ay)], [0.0, 1.0, self.x[X] - ax], [0.0, 0.0, 1.0]])
            cov += j @ self.anchor_cov @ j.T
        return cov
