"""Known shifts and rotations are recovered: the SE(2) solver alone, then the whole estimator on synthetic images."""

import math

import cv2
import numpy as np
import pytest

from robotd.estimator.camera_model import CameraModel, Intrinsics, Mount
from robotd.estimator.flow import KeyframeFlow
from robotd.estimator.flow.meanflow import ksigma_filter
from robotd.estimator.flow.motion import RigidRansac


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
