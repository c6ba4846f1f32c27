"""Known shifts and rotations are recovered: the SE(2) solver alone, then the whole estimator on synthetic images."""

import cmath
import math

import cv2
import numpy as np
import pytest

from robotd.estimator.camera_model import CameraModel, Intrinsics, Mount
from robotd.estimator.flow import KeyframeFlow
from robotd.estimator.flow.meanflow import ksigma_filter
from robotd.estimator.flow.motion import RigidRansac, _inverse3, as_complex, rigid_fit


def test_rigid_ransac_recovers_motion_despite_outliers():
    rng = np.random.default_rng(1)
    b = rng.uniform(-0.1, 0.1, (60, 2))
    yaw, t = 0.2, np.array([0.03, -0.01])
    r = np.array([[math.cos(yaw), -math.sin(yaw)], [math.sin(yaw), math.cos(yaw)]])
    a = b @ r.T + t + rng.normal(0, 1e-5, b.shape)
    a[:15] += rng.uniform(-0.02, 0.02, (15, 2))  # a quarter of gross outliers
    fit = RigidRansac(seed=0).fit(a, b, threshold_m=1e-4)
    assert fit is not None
    assert fit.motion == pytest.approx((0.03, -0.01, 0.2), abs=2e-5)
    assert not fit.inliers[:15].any() and fit.inliers[15:].all()
    # The covariance is positive definite and of the size the noise implies.
    assert np.all(np.linalg.eigvalsh(fit.cov) > 0)
    assert math.sqrt(fit.cov[0, 0]) == pytest.approx(1e-5 / math.sqrt(45), rel=0.5)


def _noisy_motion(seed: int, n: int = 60, sigma: float = 1e-5):
    rng = np.random.default_rng(seed)
    b = rng.uniform(-0.1, 0.1, (n, 2))
    yaw, t = 0.05, np.array([0.02, 0.005])
    r = np.array([[math.cos(yaw), -math.sin(yaw)], [math.sin(yaw), math.cos(yaw)]])
    return b @ r.T + t + rng.normal(0, sigma, b.shape), b, (0.02, 0.005, 0.05)


def test_equal_weights_give_the_unweighted_fit_and_covariance():
    a, b, _ = _noisy_motion(3)
    plain = RigidRansac(seed=0).fit(a, b, threshold_m=1e-4)
    weighted = RigidRansac(seed=0).fit(a, b, threshold_m=1e-4, weights=np.full(len(a), 7.0))
    assert weighted.motion == pytest.approx(plain.motion, abs=1e-12)
    np.testing.assert_allclose(weighted.cov, plain.cov, rtol=1e-9)
    assert weighted.rms_m == pytest.approx(plain.rms_m, rel=1e-9)


def test_weights_and_the_robust_step_discount_imprecise_points():
    a, b, truth = _noisy_motion(4)
    a[:10] += 6e-5  # a sixth of the points off by a shared 6 sigma: inliers of the consensus, but biased
    plain = RigidRansac(seed=0).fit(a, b, threshold_m=1e-4)
    assert plain.inliers[:10].all()  # the consensus keeps them
    w = np.ones(len(a))
    w[:10] = 0.01  # their tracks were known to be poor (say, they retraced badly)
    weighted = RigidRansac(seed=0).fit(a, b, threshold_m=1e-4, weights=w)
    robust = RigidRansac(seed=0).fit(a, b, threshold_m=1e-4, robust_m=2e-5)

    def err(fit):
        return math.hypot(fit.motion[0] - truth[0], fit.motion[1] - truth[1])

    assert err(weighted) < 0.3 * err(plain)
    assert err(robust) < 0.7 * err(plain)
    for fit in (weighted, robust):
        assert np.all(np.linalg.eigvalsh(fit.cov) > 0)


def _fit_refitting_always(a, b, threshold_m, sigma_floor_m, guess, weights=None, robust_m=0.0):
    """RigidRansac.fit (accept_share 0.5, a fresh seed-0 instance) as it was before it skipped the second fit when
    the consensus stays: the slow reference. Returns (motion, cov, inliers, rms, whether the refit's consensus
    was the first one)."""
    za, zb = as_complex(a), as_complex(b)
    t2 = threshold_m * threshold_m
    e = za - (cmath.exp(1j * guess[2]) * zb + complex(guess[0], guess[1]))
    first = (e.real * e.real + e.imag * e.imag) < t2
    if np.count_nonzero(first) < max(3, 0.5 * len(za)):
        first = RigidRansac(seed=0)._search(za, zb, t2)  # the guess refused: the same random search
    r, t = rigid_fit(za[first], zb[first])
    e = za - (r * zb + t)
    inliers = (e.real * e.real + e.imag * e.imag) < t2
    k = int(np.count_nonzero(inliers))
    zi, ai = zb[inliers], za[inliers]
    wi = None
    if weights is not None:
        wi = np.asarray(weights, dtype=np.float64)[inliers]
        wi = wi * (k / wi.sum())
    r, t = rigid_fit(ai, zi, None if wi is None else wi / k)
    if robust_m > 0.0:
        e = ai - (r * zi + t)
        wr = 1.0 / (1.0 + (e.real * e.real + e.imag * e.imag) / (robust_m * robust_m))
        wi = wr if wi is None else wi * wr
        wi = wi * (k / wi.sum())
        r, t = rigid_fit(ai, zi, wi / k)
    rb = r * zi
    e = ai - (rb + t)
    e2 = e.real * e.real + e.imag * e.imag
    ssr = float(e2.sum()) if wi is None else float(np.dot(wi, e2))
    if wi is None:
        sw, sx, sy, s2 = float(k), float(rb.real.sum()), float(rb.imag.sum()), float(np.vdot(rb, rb).real)
    else:
        sw, sx, sy = float(wi.sum()), float(np.dot(wi, rb.real)), float(np.dot(wi, rb.imag))
        s2 = float(np.dot(wi, rb.real * rb.real + rb.imag * rb.imag))
    jtj = np.array([[sw, 0.0, -sy], [0.0, sw, sx], [-sy, sx, s2]])
    cov = max(ssr / max(2 * k - 3, 1), sigma_floor_m * sigma_floor_m) * _inverse3(jtj)
    motion = (t.real, t.imag, math.atan2(r.imag, r.real))
    return motion, cov, inliers, math.sqrt(ssr / k), bool(np.array_equal(first, inliers))


@pytest.mark.parametrize("weighted", [False, True])
def test_fit_skipping_the_repeated_refit_is_bit_for_bit_the_full_one(weighted):
    """The fit reuses its first refit when that refit keeps the guess's consensus (the common case between
    keyframes): the motion, covariance, inliers and RMS must be the very bits of fitting again, on drives where
    the consensus stays and where it moves (a guess a little off loses points near the threshold, the refit
    wins them back)."""
    kept = moved = 0
    for seed in range(40):
        a, b, truth = _noisy_motion(seed, sigma=4e-5)
        rng = np.random.default_rng(100 + seed)
        a[:6] += rng.uniform(-0.01, 0.01, (6, 2))  # gross outliers
        off = 0.0 if seed % 2 == 0 else 6e-5  # every other guess is off by more than the noise
        guess = (truth[0] + off, truth[1] - off, truth[2])
        w = rng.uniform(0.2, 3.0, len(a)) if weighted else None
        robust = 5e-5 if weighted else 0.0
        fit = RigidRansac(seed=0).fit(a, b, 1e-4, 2e-6, guess=guess, accept_share=0.5, weights=w, robust_m=robust)
        motion, cov, inliers, rms, same = _fit_refitting_always(a, b, 1e-4, 2e-6, guess, w, robust)
        assert fit.motion == motion  # exact: the same floating-point operations on the same numbers
        assert np.array_equal(fit.cov, cov)
        assert np.array_equal(fit.inliers, inliers) and fit.count == int(np.count_nonzero(inliers))
        assert fit.rms_m == rms
        kept, moved = kept + same, moved + (not same)
    assert kept > 0 and moved > 0  # both branches were compared


def test_rigid_ransac_gives_up_on_noise():
    rng = np.random.default_rng(2)
    assert RigidRansac().fit(rng.uniform(size=(20, 2)), rng.uniform(size=(20, 2)), threshold_m=1e-6) is None


def test_ksigma_filter_keeps_values_within_one_sigma():
    v = np.array([1.0, 1.1, 0.9, 1.0, 5.0])
    kept = ksigma_filter(v, 1.0)
    assert 5.0 not in kept and len(kept) == 4


def _texture(size=900, seed=0):
    rng = np.random.default_rng(seed)
    img = cv2.GaussianBlur(rng.uniform(0, 255, (size, size)).astype(np.float32), (0, 0), 2.0)
    return cv2.normalize(img, None, 20, 235, cv2.NORM_MINMAX).astype(np.uint8)


def _view(texture, dx_px, dy_px, angle_deg, w=320, h=240):
    """The window of the texture after the texture moved by (dx, dy) px and turned by angle about the centre."""
    c = ((texture.shape[1] - 1) / 2, (texture.shape[0] - 1) / 2)  # lands on the view's centre pixel
    m = cv2.getRotationMatrix2D(c, angle_deg, 1.0)
    m[:, 2] += (dx_px, dy_px)
    moved = cv2.warpAffine(texture, m, texture.shape[::-1], flags=cv2.INTER_CUBIC)
    y0, x0 = round(c[1] - (h - 1) / 2), round(c[0] - (w - 1) / 2)
    return np.ascontiguousarray(moved[y0 : y0 + h, x0 : x0 + w])


@pytest.mark.parametrize(("dx", "dy", "angle"), [(0, 6, 0), (4, 0, 0), (0, 0, 3), (2, 5, -2)])
def test_estimator_recovers_known_image_motion(dx, dy, angle):
    # A camera straight down at the origin: image right is -y, image down is -x, 1 px = h / f metres.
    f, h = 300.0, 0.2
    cam = CameraModel(320, 240, Intrinsics(f, f, 159.5, 119.5), Mount(0.0, 0.0, h, 0.0, 0.0))
    est = KeyframeFlow(cam)
    tex = _texture()
    steps = 6
    for i in range(steps + 1):
        k = i / steps
        res = est.step(_view(tex, k * dx, k * dy, k * angle), 1_000_000_000 + i * 10_000_000)
    assert res.valid
    x, y, yaw = res.pose
    # The floor moving down the image by dy px means the robot drove forward by dy·h/f; moving right, left.
    # cv2 turns the content counter-clockwise on screen for positive angles; the image is a top view of the
    # base frame, so the floor turned counter-clockwise and the robot clockwise: yaw = -angle. With the
    # floor's move df applied after its turn, the robot is at R(-angle)·(-df).
    mpp = h / f
    a = math.radians(-angle)
    fx, fy = dy * mpp, dx * mpp  # -df
    ex, ey = math.cos(a) * fx - math.sin(a) * fy, math.sin(a) * fx + math.cos(a) * fy
    assert x == pytest.approx(ex, abs=0.02 * mpp)
    assert y == pytest.approx(ey, abs=0.02 * mpp)
    assert math.degrees(yaw) == pytest.approx(-angle, abs=0.02)
