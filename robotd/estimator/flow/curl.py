"""The chassis' lean seen in the keyframe fits, and taken out of their heading.

A car-like chassis leans out of a turn, in proportion to its lateral acceleration. The forward-looking camera then
sees the floor nearer on one side than on the other, and a straight run looks like a curve to the rigid fit: it
reads a turn of about travel × roll / (2 × height) that is not there. Turns at speed are read too far, by a share
that grows with v²: 2–3 % at 1 m/s for a lean of 0.5° per m/s² (docs/benchmarks.md, "Late on 2026-12-16"). The
chain accumulates that error, and a gyro calibrated against the chain learns it as its scale.

The same tilt leaves a mark that a real turn does not. It makes the floor's scale vary across the view, so the
motion field of a translation T has the gradient T·gᵀ (g the scale's gradient). The rigid fit takes part of that
gradient as a turn and leaves the rest in its residuals, from which g, and so the false turn, can be told
(tilt_turn). One renewal's estimate is too noisy to correct that renewal by: 0.4–0.8 mrad rms, as large as the
lean it would measure. So it is regressed on what drives the lean: the lateral acceleration v·ω (the flow's own)
times the renewal's travel. The gain is learnt from zero with a prior; each fit's false turn is gain × regressor;
and each time the gain moves, the chain's heading takes the change for every renewal before. A chassis that does
not lean learns a gain near zero. The body's bounce and the floor's slope tilt the camera too, but they do not
follow the lateral acceleration, and they average out of the gain.
"""

from __future__ import annotations

import math

import numpy as np

Pose2 = tuple[float, float, float]


def tilt_turn(a: np.ndarray, b: np.ndarray, motion: Pose2) -> tuple[float, float, float] | None:
    """The turn a fit read from a tilt, estimated from what the tilt left in its residuals, and where its points
    sit: (turn, x̄, ȳ) for keyframe points a (N, 2) and current points b with a ≈ R b + t (the fit's motion); None
    when the travel or the spread is too small to tell.

    A tilt's motion field has the gradient G = T·gᵀ. Over the fit's own points p (about their centroid) the rigid
    fit turns by Σ p × G p / Σ |p|², and keeps, in its residuals, G less that turn: G's symmetric part, which gives
    g (T is the fit's travel; G's part across both axes is zero for a tilt and is left out), and so the turn."""
    tx, ty, yaw = motion
    travel = math.hypot(tx, ty)
    if travel < 1e-4 or len(a) < 6:
        return None
    c, s = math.cos(yaw), math.sin(yaw)
    ca = a.mean(axis=0)
    d = a - ca
    r = np.column_stack([c * b[:, 0] - s * b[:, 1] + tx, s * b[:, 0] + c * b[:, 1] + ty]) - a
    r -= r.mean(axis=0)
    dd = d.T @ d
    det = dd[0, 0] * dd[1, 1] - dd[0, 1] * dd[1, 0]
    if det <= 0.01 * (0.5 * (dd[0, 0] + dd[1, 1])) ** 2:
        return None  # the points lie along a line: no gradient across it
    g = (r.T @ d) @ (np.array([[dd[1, 1], -dd[0, 1]], [-dd[1, 0], dd[0, 0]]]) / det)  # r ≈ G d: G[i, j] = ∂r_i/∂a_j
    u = np.array([tx, ty]) / travel
    v = np.array([-u[1], u[0]])
    # T·gᵀ in the travel's axes is [[|T| g_u, |T| g_v], [0, 0]]: its symmetric part gives |T| g_u and |T| g_v. A
    # real camera's scale varies about its own foot, which adds an isotropic part (g·T)·I: taken out by the
    # difference of the diagonal.
    along = float(u @ g @ u - v @ g @ v)
    shear = 0.5 * float(u @ g @ v + v @ g @ u)
    pu, pv = d @ u, d @ v
    return float((along * (pu @ pv) + 2.0 * shear * (pv @ pv)) / (pu @ pu + pv @ pv)), float(ca[0]), float(ca[1])


def curl_regressor(vx: float, wz: float, motion: Pose2) -> float:
    """What a fit's false turn follows: the lean, as the lateral acceleration v·ω, times the travel along the
    heading (signed: reversing through a turn leans the same way and travels the other)."""
    return vx * wz * motion[0]


class CurlGain:
    """The false turn a fit reads per (lateral acceleration × travel), learnt from the renewals' tilt turns."""

    def __init__(self, gain_sigma: float, turn_sigma: float) -> None:
        self.enabled = gain_sigma > 0.0
        self._w = 1.0 / (turn_sigma * turn_sigma)
        self._sxx = 1.0 / (gain_sigma * gain_sigma) if self.enabled else 1.0  # the prior: a gain of 0, this sure
        self._sxy = 0.0
        self.gain = 0.0  # rad per (m/s² · m)
        self._chained = 0.0  # Σ regressor over the renewals chained so far

    def uncurl(self, motion: Pose2, x: float, centre: tuple[float, float]) -> Pose2:
        """motion less the false turn gain·x, turned back about the fit's points (where the fit placed the turn)."""
        d = self.gain * x
        if d == 0.0:
            return motion
        tx, ty, yaw = motion
        c, s = math.cos(d), math.sin(d)
        ex, ey = tx - centre[0], ty - centre[1]
        return (c * ex + s * ey + centre[0], -s * ex + c * ey + centre[1], yaw - d)

    @property
    def variance(self) -> float:
        """The gain's (its prior's and the renewals')."""
        return 1.0 / self._sxx

    def learn(self, turn: float | None, x: float) -> float:
        """A renewal's tilt turn (tilt_turn; None when its fit could not tell, and it then only joins the chain) and
        regressor: the heading the chain must take back for the gain's change, for every renewal so far (rad)."""
        if not self.enabled:
            return 0.0
        self._chained += x
        if turn is None:
            return 0.0
        # A turn far beyond the noise about what the gain expects is a fit gone wrong (a few tracks, clustered), not
        # a lean: held to 4σ of it.
        limit = 4.0 / math.sqrt(self._w)
        expected = self.gain * x
        turn = expected + min(limit, max(-limit, turn - expected))
        self._sxx += self._w * x * x
        self._sxy += self._w * x * turn
        # A body leans out of its turns, so the false turn adds to the real one whatever the camera's mount: the
        # gain is not negative. A negative fit is not a lean but what the tilt turns of one-way turns hold besides
        # (a square's corners at 0.5 m/s with no chassis motion at all learnt -0.006 to -0.010, and turned the
        # heading 15 mrad in a lap): held at zero.
        gain = max(0.0, self._sxy / self._sxx)
        back = (gain - self.gain) * self._chained
        self.gain = gain
        return back
