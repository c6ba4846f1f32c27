"""Robust planar rigid motion between two sets of floor points: RANSAC on point pairs, then least squares.

Given floor points a_i seen in the keyframe and b_i the same points seen now (base frame, metres), find the
motion T = (tx, ty, yaw) with a_i ≈ R(yaw) b_i + t: the current base pose expressed in the keyframe.

Points are handled as complex numbers (x + iy): a rotation is a multiplication by e^{i·yaw}, which keeps the
hot path to a handful of vectorised operations.
"""

from __future__ import annotations

import cmath
import math
from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class MotionFit:
    motion: tuple[float, float, float]  # (tx, ty, yaw)
    cov: np.ndarray  # 3×3 covariance of (tx, ty, yaw)
    inliers: np.ndarray  # boolean mask over the input points
    rms_m: float  # residual RMS of the inliers (weighted as the fit was, the weights' mean being 1)
    count: int  # how many inliers (counted once here, read several times a frame)


def as_complex(points: np.ndarray) -> np.ndarray:
    """(N, 2) float points as (N,) complex x + iy."""
    p = np.ascontiguousarray(points, dtype=np.float64)
    return p.view(np.complex128).ravel()


def rigid_fit(a: np.ndarray, b: np.ndarray, w: np.ndarray | None = None) -> tuple[complex, complex]:
    """Least-squares rotation r = e^{i·yaw} and translation t with a ≈ r·b + t (complex points), weighted by w
    (summing to 1) when given."""
    if w is None:
        n = len(a)
        ca, cb = a.sum() / n, b.sum() / n  # ndarray.mean() costs several times more at this size
        s = np.vdot(b - cb, a - ca)  # Σ conj(db)·da: its angle is the rotation
    else:
        ca, cb = np.dot(w, a), np.dot(w, b)
        s = np.vdot(b - cb, w * (a - ca))
    r = s / abs(s) if s != 0 else 1.0 + 0.0j
    return r, ca - r * cb


def _inverse3(m: np.ndarray) -> np.ndarray:
    """Inverse of a symmetric positive-definite 3×3 matrix by cofactors (cheaper than LAPACK at this size)."""
    (a, b, c), (_, d, e), (_, _, f) = m.tolist()
    return _inverse3_sym(a, b, c, d, e, f)


def _inverse3_sym(a: float, b: float, c: float, d: float, e: float, f: float) -> np.ndarray:
    """_inverse3 of [[a, b, c], [b, d, e], [c, e, f]] from its six entries: the per-frame fit has them as floats,
    and building the matrix only to read it back costs more than the cofactors."""
    c00, c01, c02 = d * f - e * e, c * e - b * f, b * e - c * d
    c11, c12, c22 = a * f - c * c, b * c - a * e, a * d - b * b
    det = a * c00 + b * c01 + c * c02
    if det <= 0.0:
        raise np.linalg.LinAlgError("singular")
    return np.array([[c00, c01, c02], [c01, c11, c12], [c02, c12, c22]]) / det


def rigid_covariance(
    rb: np.ndarray, ssr: float, k: int, sigma_floor_m: float, w: np.ndarray | None = None
) -> np.ndarray:
    """σ²·(JᵀWJ)⁻¹ of the (weighted) least-squares motion; rb are the rotated current points r·b (complex), w the
    weights scaled to a mean of 1 (None: all 1), ssr the weighted sum of squared residuals.

    σ² comes from the residuals, never below sigma_floor_m², so a lucky frame does not claim certainty.
    """
    if w is None:
        sw, sx, sy = float(k), float(rb.real.sum()), float(rb.imag.sum())
        s2 = float(np.vdot(rb, rb).real)
    else:
        sw, sx, sy = float(w.sum()), float(np.dot(w, rb.real)), float(np.dot(w, rb.imag))
        s2 = float(np.dot(w, rb.real * rb.real + rb.imag * rb.imag))
    # JᵀWJ = [[sw, 0, -sy], [0, sw, sx], [-sy, sx, s2]], inverted from its entries.
    sigma2 = max(ssr / max(2 * k - 3, 1), sigma_floor_m * sigma_floor_m)
    try:
        return sigma2 * _inverse3_sym(sw, 0.0, -sy, sw, sx, s2)
    except np.linalg.LinAlgError:
        return np.eye(3)


class RigidRansac:
    """Reusable RANSAC for SE(2); deterministic for a given seed, so replays repeat exactly."""

    def __init__(self, hypotheses: int = 32, seed: int = 0) -> None:
        self.hypotheses = hypotheses
        self._rng = np.random.default_rng(seed)

    def fit(
        self,
        a: np.ndarray,
        b: np.ndarray,
        threshold_m: float,
        sigma_floor_m: float = 0.0,
        guess: tuple[float, float, float] | None = None,
        accept_share: float = 0.8,
        weights: np.ndarray | None = None,
        robust_m: float = 0.0,
    ) -> MotionFit | None:
        """Motion with a ≈ R b + t for (N, 2) points, or None when fewer than 3 agree.

        weights (N, optional): each point's relative precision (inverse variance); the consensus is found
        unweighted, the final least squares on it is weighted. With robust_m > 0 the final fit is reweighted once
        by the Cauchy weight 1 / (1 + (residual / robust_m)²).

        With a guess (the predicted motion) that at least accept_share of the points agree with, the random
        search is skipped: at frame rate the prediction is almost always right, and this is the common case.
        """
        za, zb = as_complex(a), as_complex(b)
        n = len(za)
        if n < 3:
            return None
        t2 = threshold_m * threshold_m
        inliers = None
        if guess is not None:
            r = cmath.exp(1j * guess[2])
            e = za - (r * zb + complex(guess[0], guess[1]))
            ok = (e.real * e.real + e.imag * e.imag) < t2
            if np.count_nonzero(ok) >= max(3, accept_share * n):
                inliers = ok
        if inliers is None:
            inliers = self._search(za, zb, t2)
            if inliers is None:
                return None
        # Refit on the consensus, take the refit's own consensus, and fit once more on that.
        ai, zi = za[inliers], zb[inliers]
        r, t = rigid_fit(ai, zi)
        e = za - (r * zb + t)
        consensus = (e.real * e.real + e.imag * e.imag) < t2
        k = int(np.count_nonzero(consensus))
        if k < 3:
            return None
        # Mostly the refit keeps its consensus: the unweighted fit on it is then the one just made (the same
        # function of the same points), so it is not made again.
        same = np.array_equal(consensus, inliers)
        inliers = consensus
        if not same:
            ai, zi = za[inliers], zb[inliers]
        wi = None
        if weights is not None:
            wi = np.asarray(weights, dtype=np.float64)[inliers]
            wi = wi * (k / wi.sum())  # mean 1: the unweighted fit is the case of equal weights
            r, t = rigid_fit(ai, zi, wi / k)
        elif not same:
            r, t = rigid_fit(ai, zi)
        if robust_m > 0.0:
            # One reweighting step (Cauchy): inliers well off the fit count less than the consensus.
            e = ai - (r * zi + t)
            wr = 1.0 / (1.0 + (e.real * e.real + e.imag * e.imag) / (robust_m * robust_m))
            wi = wr if wi is None else wi * wr
            wi = wi * (k / wi.sum())
            r, t = rigid_fit(ai, zi, wi / k)
        rb = r * zi
        e = ai - (rb + t)
        e2 = e.real * e.real + e.imag * e.imag
        ssr = float(e2.sum()) if wi is None else float(np.dot(wi, e2))
        cov = rigid_covariance(rb, ssr, k, sigma_floor_m, wi)
        return MotionFit((t.real, t.imag, math.atan2(r.imag, r.real)), cov, inliers, math.sqrt(ssr / k), k)

    def _search(self, za: np.ndarray, zb: np.ndarray, t2: float) -> np.ndarray | None:
        n = len(za)
        i = self._rng.integers(0, n, self.hypotheses)
        j = (i + 1 + self._rng.integers(0, n - 1, self.hypotheses)) % n
        va, vb = za[j] - za[i], zb[j] - zb[i]
        with np.errstate(invalid="ignore", divide="ignore"):
            r = va / vb
            r = r / np.abs(r)
        t = za[i] - r * zb[i]
        # Residuals of every point under every hypothesis: (hypotheses, n).
        e = za[None, :] - (r[:, None] * zb[None, :] + t[:, None])
        votes = np.count_nonzero((e.real * e.real + e.imag * e.imag) < t2, axis=1)
        best = int(np.argmax(votes))
        if votes[best] < 3:
            return None
        e = e[best]
        return (e.real * e.real + e.imag * e.imag) < t2
