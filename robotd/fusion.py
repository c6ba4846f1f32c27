"""EKF fusion of the floor flow and the wheel encoder on SE(2), for an automobile-type chassis.

State: pose (x, y, yaw) of the rear-axle centre, forward speed v, path curvature κ, the distance s the wheel
should have rolled, and a clone of the pose at the flow's current keyframe (stochastic cloning). The chassis
model predicts: the rear-axle centre moves along its heading and turns at v·κ — an automobile-type chassis
cannot turn on the spot, so a robot standing still keeps its heading even with no flow at all, and the
steering (κ) is what persists through a dropout, not the yaw rate. κ changes as a random walk per metre
driven.

- Flow: each frame's motion since its keyframe is a measurement of between(clone, pose), with the
  estimator's covariance. Because it is measured against the clone, the keyframe-anchored flow keeps its
  property that error grows per keyframe, not per frame; a new keyframe re-clones the pose.
- Encoder: the odometer distance at the latest sample time t_e is a measurement of s - v·(t - t_e), with the
  quantisation of the ACE-128 (1.42 mm a count: σ = 1.42/√12 mm). It only uses samples at least LAG_S old, so
  the daemon, whose samples arrive a little after their time, and `robotd replay`, which has them all, use the
  same ones and publish the same trajectory.
- Slip and skid: an encoder innovation outside the chi-square gate means the wheel claims more (or less) than
  the floor moved. The sample is rejected, the pose is flagged `slip`, and s is re-anchored to the wheel, so
  the slip does not pull the estimate; the flag holds while the wheel keeps disagreeing.
- Flow dropout (featureless floor, quality under a threshold): no flow update; the encoder's distance and the
  last yaw rate carry the pose on with growing covariance. When the flow returns it starts a new keyframe,
  which is cloned from the fused pose: no jump.
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass

import numpy as np

from robotd.geometry import between, wrap_angle

X, Y, TH, V, K, S, XK, YK, THK = range(9)
N = 9
LAG_S = 0.02  # encoder samples are used once they are this old (see the module docstring)


@dataclass(frozen=True)
class FusionParams:
    accel_sigma: float = 1.0  # m/s², forward acceleration as process noise
    curvature_sigma: float = 0.5  # 1/m per √m driven: how fast the steering may change while the flow sees it
    dropout_curvature_sigma: float = 0.15  # ... and while it does not: the steering is held, loosely
    # The chassis model's own errors (tyre scrub sideways, heading): small, because the keyframe-anchored flow
    # measures every motion; larger values made the covariance several times the actual error.
    lateral_sigma: float = 0.0005  # m/√s
    yaw_sigma: float = 0.0005  # rad/√s
    wheel_sigma: float = 0.001  # m/√s: how far the wheel's distance may creep from the floor's (tyres, small slip)
    count_m: float = math.pi * 0.058 / 128  # one encoder count
    slip_gate: float = 25.0  # chi-square, one degree of freedom: 5σ (a backstop; the window below comes first)
    slip_window_s: float = 0.15  # wheel and floor distances are compared over this much time…
    slip_tol_m: float = 0.004  # …and may differ by this (two counts and a half)…
    slip_tol_frac: float = 0.1  # …plus this share of the distance, before it is a slip
    slip_hold_s: float = 0.25  # the wheel stays distrusted this long after the last disagreement
    min_flow_quality: float = 0.3  # below this a flow step is treated as a dropout
    flow_gate: float = 16.3  # chi-square, three degrees of freedom: 99.9 %; applied to weak fits only
    flow_gate_below_quality: float = 0.6  # a strong fit is the floor's word; the wheel is what gets gated
    flow_gate_patience: int = 5  # after this many rejections in a row the flow is believed again
    flow_cov_floor_m: float = 20e-6  # the smallest per-axis flow standard deviation believed


class Ekf:
    def __init__(self, params: FusionParams | None = None) -> None:
        self.p = params or FusionParams()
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
        sigma_k = p.dropout_curvature_sigma if self.in_dropout else p.curvature_sigma
        q[K] = sigma_k**2 * abs(v) * dt
        q[TH] = p.yaw_sigma**2 * dt
        q[S] = p.wheel_sigma**2 * dt
        # Sideways model error: across the heading only.
        lat = p.lateral_sigma**2 * dt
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
        r = np.array(cov, dtype=np.float64) + np.diag([floor, floor, (floor / 0.05**2)])
        nis = float(innov @ np.linalg.solve(h @ self.P @ h.T + r, innov))
        weak = quality < self.p.flow_gate_below_quality
        if weak and nis > self.p.flow_gate and self._flow_rejected < self.p.flow_gate_patience:
            # A motion the chassis cannot make (sideways, say) from a weak fit: one bad frame, not the truth.
            self._flow_rejected += 1
            return nis
        self._flow_rejected = 0
        return self._update(innov, h, r)

    def flow_lost(self) -> None:
        """No flow this frame: the steering is held, and may wander only as a held steering wheel does."""
        self.in_dropout = True

    def flow_seen(self) -> None:
        self.in_dropout = False

    # -- encoder --------------------------------------------------------------------------------------------
    def update_encoder(self, distance_m: float, age_s: float, t_s: float, floor_path_m: float | None = None) -> bool:
        """The wheel's odometer distance, measured age_s before now; False when it is not believed (slip).

        floor_path_m is the distance the flow alone says the robot has covered (None without flow): over a
        short window the two must agree, or the wheel is slipping or skidding.
        """
        p = self.p
        r = np.array([[p.count_m**2 / 12.0]])
        if not self._s_anchored:
            self._anchor(distance_m, age_s, r)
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
                    return self._slipping(distance_m, age_s, t_s, r)
        h = np.zeros((1, N))
        h[0, S], h[0, V] = 1.0, -age_s
        innov = np.array([distance_m - (self.x[S] - self.x[V] * age_s)])
        nis = float(innov @ np.linalg.inv(h @ self.P @ h.T + r) @ innov)
        if nis > p.slip_gate:
            return self._slipping(distance_m, age_s, t_s, r)
        if self.slip:
            if t_s - self._last_slip_t <= p.slip_hold_s:
                self._anchor(distance_m, age_s, r)  # still distrusted: follow the wheel's zero, not its word
                return False
            self.slip = False
            self._anchor(distance_m, age_s, r)  # agreed long enough: start afresh from the wheel
            return True
        self._update(innov, h, r)
        return True

    def _slipping(self, distance_m: float, age_s: float, t_s: float, r: np.ndarray) -> bool:
        # The wheel and the floor disagree: trust the floor, and take the wheel's new reading as its zero.
        if not self.slip:
            self.slip_events += 1
        self._last_slip_t = t_s
        self.slip = True
        self._anchor(distance_m, age_s, r)
        return False

    def _anchor(self, distance_m: float, age_s: float, r: np.ndarray) -> None:
        self.x[S] = distance_m + self.x[V] * age_s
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
        return self.P[X:TH + 1, X:TH + 1].copy()
