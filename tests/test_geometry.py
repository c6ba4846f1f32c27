import math

import numpy as np
import pytest

from robotd.estimator.camera_model import CameraModel, Intrinsics, Mount
from robotd.estimator.se2 import between, compose, inverse, wrap_angle
from robotd.sim.render import floor_under_pixels
from robotd.sim.simulate import TYPICAL_DISTORTION, SimSpec


def test_compose_inverse_between_round_trip():
    a, b = (0.3, -0.2, 0.7), (1.0, 0.5, -2.5)
    assert np.allclose(compose(a, inverse(a)), (0, 0, 0), atol=1e-12)
    assert np.allclose(compose(a, between(a, b)), b, atol=1e-12)
    assert wrap_angle(3 * math.pi) == pytest.approx(-math.pi)


def camera(pitch_deg=0.0, yaw_deg=0.0, distortion=(0.0,) * 5):
    return CameraModel(320, 240, Intrinsics(317.4, 317.4, 159.5, 119.5),
                       Mount(0.12, 0.01, 0.2, math.radians(pitch_deg), math.radians(yaw_deg)), distortion)  # fmt: skip


def test_straight_down_camera_axes_follow_architecture():
    cam = camera()
    centre, up, right = cam.pixel_to_floor(np.array([[159.5, 119.5], [159.5, 19.5], [259.5, 119.5]]))
    assert np.allclose(centre, (0.12, 0.01))
    # The top of the image looks forward (+x), the right of the image to the robot's right (-y).
    assert up[0] > centre[0] and up[1] == pytest.approx(centre[1])
    assert right[1] < centre[1] and right[0] == pytest.approx(centre[0])
    assert np.linalg.norm(up - centre) == pytest.approx(100 * 0.2 / 317.4)


def test_positive_pitch_looks_forward():
    cam = camera(pitch_deg=20)
    centre = cam.pixel_to_floor(np.array([[159.5, 119.5]]))[0]
    assert centre[0] == pytest.approx(0.12 + 0.2 * math.tan(math.radians(20)))


@pytest.mark.parametrize(("pitch", "yaw", "dist"), [(0, 0, False), (0, 0, True), (25, 7, True), (-10, -30, True)])
def test_camera_model_agrees_with_independent_renderer(pitch, yaw, dist):
    spec = SimSpec(pitch_deg=pitch, mount_yaw_deg=yaw, distortion=TYPICAL_DISTORTION if dist else (0.0,) * 5)
    cam = spec.camera_model()
    bx, by = floor_under_pixels(spec.lens(), spec.placement())
    v, u = np.mgrid[0:240:7, 0:320:9]
    pix = np.column_stack([u.ravel(), v.ravel()]).astype(float)
    ref = np.column_stack([bx[v.ravel(), u.ravel()], by[v.ravel(), u.ravel()]])
    assert np.abs(cam.pixel_to_floor(pix) - ref).max() < 1e-9
    assert np.abs(cam.floor_to_pixel(ref) - pix).max() < 1e-6


def test_rays_above_the_horizon_are_nan():
    cam = CameraModel(320, 240, Intrinsics(100.0, 100.0, 159.5, 119.5), Mount(0, 0, 0.2, math.radians(70), 0))
    top, bottom = cam.pixel_to_floor(np.array([[159.5, 0.0], [159.5, 239.0]]))
    assert np.isnan(top).all() and np.isfinite(bottom).all()


def test_rolling_shutter_row_offsets():
    cam = CameraModel(320, 240, Intrinsics(1, 1, 0, 0), Mount(), readout_s=0.01)
    assert np.allclose(cam.row_time_offsets_s(np.array([0.0, 119.5, 239.0])), [-0.005, 0.0, 0.005])


def test_the_floor_s_scale_per_pitch_follows_the_camera_s_tilt_and_lever():
    # The footprint along x is h / cos²(tilt) per radian of view: pitching the body changes it by 2·tan(tilt) per
    # radian, and by the height's share when the camera sits ahead of the pivot (it drops 0.12 m × the pitch from
    # 0.2 m). The measure takes a 1 cm step from the centre's floor point, which adds about 0.05 straight down.
    nadir, tilted = camera(), camera(pitch_deg=15)
    at_camera = (0.12, 0.01, 0.2)
    assert nadir.scale_per_pitch(at_camera) == pytest.approx(0.0, abs=0.06)
    assert nadir.scale_per_pitch((0.0, 0.01, 0.2)) == pytest.approx(0.12 / 0.2, abs=0.06)
    assert tilted.scale_per_pitch(at_camera) == pytest.approx(2 * math.tan(math.radians(15)), abs=0.06)


def test_the_view_a_tilt_shifts_follows_the_rays_and_the_lever():
    # The centre's ray, h·tan(α) ahead, turns with a nose-down pitch p by h(1 + tan²α)·p back along the floor; a
    # camera 0.12 m ahead of the pivot also drops 0.12·p, which moves its view back by 0.12·tan(α)·p more. A roll
    # r (right side down) turns the ray left by h·r; the camera, 1 cm left of the pivot, rises 0.01·r with it, and
    # its view moves 0.01·tan(α)·r ahead.
    h = 0.2
    for deg in (0.0, 15.0):
        t = math.tan(math.radians(deg))
        tilt = camera(pitch_deg=deg).view_shift_per_tilt((0.0, 0.0, h))
        assert tilt == pytest.approx(np.array([[0.01 * t, -(h * (1 + t * t) + 0.12 * t)], [h, 0.0]]), abs=1e-4)
    assert camera(pitch_deg=15).view_shift_per_pitch((0.0, 0.0, h)) == pytest.approx(0.2466, abs=1e-4)
