"""The first-order bias of LK under a deformed or brightened template, and its correction
(robotd/estimator/flow/deform.py), on a known warp and on a simulated drive."""

import math
from dataclasses import replace
from pathlib import Path

import cv2
import numpy as np
import pytest

from robotd import recording
from robotd.estimator.camera_model import CameraModel, Intrinsics, Mount
from robotd.estimator.flow.deform import FloorJacobians, Templates, bias, deformation, inverse2
from robotd.estimator.flow.keyframe import KeyframeFlow
from robotd.estimator.params import KeyframeParams
from robotd.offline.evaluate import relative_to_start, truth_at
from robotd.sim.simulate import TYPICAL_DISTORTION, SimSpec, simulate

WIN = 9
LK = dict(winSize=(WIN, WIN), maxLevel=0, flags=cv2.OPTFLOW_USE_INITIAL_FLOW,
          criteria=(cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 30, 0.001))  # fmt: skip


@pytest.fixture(scope="module")
def floor() -> tuple[np.ndarray, np.ndarray]:
    """A seeded floor-like texture (blurred noise, 2–3 px blobs) and 100-odd corners well inside it."""
    rng = np.random.default_rng(3)
    img = cv2.GaussianBlur(rng.uniform(0, 255, (240, 320)).astype(np.float32), (0, 0), 1.6)
    img = cv2.normalize(img, None, 30, 220, cv2.NORM_MINMAX).astype(np.uint8)
    pts = cv2.goodFeaturesToTrack(img, 150, 0.01, 8).reshape(-1, 2)
    inner = (pts[:, 0] > 40) & (pts[:, 0] < 280) & (pts[:, 1] > 40) & (pts[:, 1] < 200)
    return img, np.rint(pts[inner]).astype(np.float32)


def _rms(e: np.ndarray) -> float:
    return float(np.sqrt((e * e).sum(axis=1).mean()))


@pytest.mark.parametrize(
    "a",
    [
        np.diag([1.06, 1.06]),  # the scale a pitched camera's perspective changes by across a keyframe
        np.diag([1.0, 1.08]),  # a stretch along the travel
        np.array([[1.0, 0.05], [0.0, 1.0]]),  # a shear (the rolling shutter in a turn)
        np.array([[math.cos(0.08), -math.sin(0.08)], [math.sin(0.08), math.cos(0.08)]]),  # a turn within a keyframe
    ],
    ids=["scale", "stretch", "shear", "turn"],
)
def test_the_deformation_bias_is_taken_off_a_warped_templates_tracks(floor, a):
    img, pts = floor
    centre = np.array([160.0, 120.0])
    warp = np.hstack([a, (centre - a @ centre)[:, None]])
    seen = cv2.warpAffine(img, warp, (320, 240), flags=cv2.INTER_LINEAR)
    truth = (pts @ a.T + warp[:, 2]).astype(np.float32)
    got, status, _ = cv2.calcOpticalFlowPyrLK(img, seen, pts, truth.copy(), **LK)
    ok = status.ravel() == 1
    idx = np.flatnonzero(ok)
    templates = Templates(img, pts, WIN)
    d = bias(templates, idx, np.broadcast_to(np.eye(2) - np.linalg.inv(a), (len(idx), 2, 2)), np.zeros(len(idx)))
    before, after = _rms(got[ok] - truth[ok]), _rms(got[ok] - d - truth[ok])
    # Measured: 0.05–0.12 px before, 0.02–0.03 after (the rest is the warp's own interpolation).
    assert before > 0.03
    assert after < 0.6 * before


@pytest.mark.parametrize("alpha", [0.03, -0.02])
def test_a_brighter_or_darker_frame_biases_lk_and_is_corrected(floor, alpha):
    img, pts = floor
    move = np.float32([[1, 0, 0.3], [0, 1, -0.2]])  # off the pixel grid: the window's sum is moved on by its slope
    plain = cv2.warpAffine(img, move, (320, 240), flags=cv2.INTER_LINEAR)
    lit = cv2.warpAffine(np.clip(np.rint(img * (1.0 + alpha)), 0, 255).astype(np.uint8), move, (320, 240),
                         flags=cv2.INTER_LINEAR)  # fmt: skip
    start = pts + move[:, 2]
    # The same floor, as bright and brighter: what the brightness alone does to the tracks.
    ref, st_ref, _ = cv2.calcOpticalFlowPyrLK(img, plain, pts, start.copy(), **LK)
    got, st_got, _ = cv2.calcOpticalFlowPyrLK(img, lit, pts, start.copy(), **LK)
    idx = np.flatnonzero((st_ref & st_got).ravel() == 1)
    templates = Templates(img, pts, WIN)
    brightening = templates.brightening(idx, lit, got[idx])
    assert np.median(brightening) == pytest.approx(alpha, abs=0.003)
    d = bias(templates, idx, np.zeros((len(idx), 2, 2)), brightening)
    before, after = _rms(got[idx] - ref[idx]), _rms(got[idx] - d - ref[idx])
    # Measured: 0.124 → 0.033 px (α = 0.03), 0.089 → 0.027 px (α = −0.02).
    assert before > 0.05
    assert after < 0.35 * before


def test_a_template_between_pixels_is_interpolated_as_lk_does(floor):
    # Features found on a half-size image (above 400 px wide) sit between pixels: their terms are those of the
    # image moved by the fraction onto the pixels (bilinear, as LK reads the template).
    img, pts = floor
    moved = cv2.warpAffine(img.astype(np.float32), np.float32([[1, 0, -0.5], [0, 1, -0.25]]), (320, 240),
                           flags=cv2.INTER_LINEAR)  # fmt: skip
    between = Templates(img, pts + np.float32([0.5, 0.25]), WIN)
    on = Templates(moved, pts, WIN)
    assert between.deform == pytest.approx(on.deform, rel=1e-3, abs=1e-3 * np.abs(on.deform).max())
    assert between.gain == pytest.approx(on.gain, rel=1e-3, abs=1e-3 * np.abs(on.gain).max())


def test_a_windows_off_the_image_or_without_texture_are_left_alone():
    img = np.full((60, 80), 128, np.uint8)
    img[:, 40:] = 200  # one edge: no corner anywhere
    templates = Templates(img, np.float32([[2, 2], [20, 30], [40, 30]]), WIN)
    assert not templates.deform.any() and not templates.gain.any()


def test_the_floor_jacobians_are_the_camera_maps_derivative_rolling_shutter_included():
    cam = CameraModel(320, 240, Intrinsics(317.0, 317.0, 159.5, 119.5), Mount(0.12, 0.0, 0.2, math.radians(15.0)),
                      TYPICAL_DISTORTION, readout_s=0.005)  # fmt: skip
    vel = (1.0, 0.1, 2.0)  # 1 m/s through a tight turn: the shutter shears the view by a few per cent

    def to_floor(px: np.ndarray) -> np.ndarray:
        f = cam.pixel_to_floor(px)
        dt = cam.row_time_offsets_s(px[:, 1])
        return f + dt[:, None] * np.column_stack([vel[0] - vel[2] * f[:, 1], vel[1] + vel[2] * f[:, 0]])

    px = np.array([[40.0, 30.0], [160.0, 120.0], [290.0, 210.0]])
    numeric = np.stack([(to_floor(px + (0.5, 0.0)) - to_floor(px - (0.5, 0.0))),
                        (to_floor(px + (0.0, 0.5)) - to_floor(px - (0.0, 0.5)))], axis=-1)  # fmt: skip
    got = FloorJacobians(cam).at(px, cam.pixel_to_floor(px), vel)
    # Looked up at the nearest pixel: these are on it, so only the table's central differences are off (1e-4).
    assert np.abs(got - numeric).max() < 2e-3 * np.abs(numeric).max()
    still = FloorJacobians(cam).at(px, cam.pixel_to_floor(px), (0.0, 0.0, 0.0))
    assert np.abs(got - still).max() > 0.02 * np.abs(numeric).max()  # the shutter's part is there


def test_the_deformation_is_the_local_map_from_keyframe_to_current_pixels_through_the_camera():
    # A keyframe pixel's floor point, seen after the base moved by (tx, ty, yaw): the map p → q by finite
    # differences through the camera model, against deformation() from the two ends' Jacobians.
    cam = CameraModel(320, 240, Intrinsics(317.0, 317.0, 159.5, 119.5), Mount(0.12, 0.0, 0.2, math.radians(15.0)),
                      TYPICAL_DISTORTION)  # fmt: skip
    tx, ty, yaw = 0.012, -0.004, 0.12
    c, s = math.cos(yaw), math.sin(yaw)

    def seen(p: np.ndarray) -> np.ndarray:
        d = cam.pixel_to_floor(p) - (tx, ty)
        return cam.floor_to_pixel(np.column_stack([c * d[:, 0] + s * d[:, 1], -s * d[:, 0] + c * d[:, 1]]))

    p = np.array([[120.0, 90.0], [200.0, 150.0], [90.0, 170.0]])
    q = seen(p)
    h = 0.25
    a = np.stack([(seen(p + (h, 0.0)) - seen(p - (h, 0.0))) / (2 * h),
                  (seen(p + (0.0, h)) - seen(p - (0.0, h))) / (2 * h)], axis=-1)  # fmt: skip
    jac = FloorJacobians(cam)
    still = (0.0, 0.0, 0.0)
    d = deformation(inverse2(jac.at(p, cam.pixel_to_floor(p), still)), jac.at(q, cam.pixel_to_floor(q), still), yaw)
    expected = np.eye(2) - np.linalg.inv(a)
    # The table's nearest-pixel Jacobians are good to a few thousandths of D's 5–15 %; a turn the wrong way, or the
    # ends swapped, is off by tenths.
    assert np.abs(expected).max() > 0.05
    assert np.abs(d - expected).max() < 0.01
    kf_inv, cur = inverse2(jac.at(p, cam.pixel_to_floor(p), still)), jac.at(q, cam.pixel_to_floor(q), still)
    assert np.abs(deformation(kf_inv, cur, -yaw) - expected).max() > 0.1


def test_a_track_whose_keyframe_end_has_no_jacobian_gets_no_deformation():
    d = deformation(inverse2(np.full((1, 2, 2), np.nan)), np.eye(2)[None], 0.1)
    assert not d.any()


def test_the_templates_gradients_are_opencvs_scharr(floor):
    img, pts = floor
    gx = cv2.Scharr(img, cv2.CV_64F, 1, 0)
    gy = cv2.Scharr(img, cv2.CV_64F, 0, 1)
    templates = Templates(img, pts, WIN)
    half = WIN // 2
    for i in (0, len(pts) // 2, len(pts) - 1):
        u, v = (int(x) for x in pts[i])
        rows, cols = slice(v - half, v + half + 1), slice(u - half, u + half + 1)
        wx, wy = gx[rows, cols], gy[rows, cols]
        assert templates.slopes[i] * 32 == pytest.approx([wx.sum(), wy.sum()], rel=1e-6, abs=1e-3)
        oy, ox = np.mgrid[-half : half + 1, -half : half + 1]
        gram = np.array([[(wx * wx).sum(), (wx * wy).sum()], [(wx * wy).sum(), (wy * wy).sum()]])
        xx, xy, yy = wx * wx, wx * wy, wy * wy
        moments = np.array([[(xx * ox).sum(), (xx * oy).sum(), (xy * ox).sum(), (xy * oy).sum()],
                            [(xy * ox).sum(), (xy * oy).sum(), (yy * ox).sum(), (yy * oy).sum()]])  # fmt: skip
        assert templates.deform[i] == pytest.approx(np.linalg.solve(gram, moments), rel=1e-4, abs=1e-6)


@pytest.fixture(scope="module")
def fast_s(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """The S-curve at 1 m/s, 3 ms exposure, every effect on (the camera 15° ahead, the lens' distortion, the rolling
    shutter, noise, light falloff and gain jitter), no chassis motion."""
    spec = SimSpec("s-curve", width=160, height=120, fps=58.9, textures=("gravel", "grass"), seed=7, speed_scale=4.0,
                   camera_height_m=0.2)  # fmt: skip
    out = tmp_path_factory.mktemp("deform") / "fast_s"
    simulate(out, replace(spec.with_all_effects(), effects=replace(spec.with_all_effects().effects, exposure_s=0.003)))
    return out


def _chain_noise(rec_path: Path, **params) -> float:
    """The flow's heading error per renewal, rms over √(metres): what a keyframe chain accumulates (mrad/√m)."""
    rec = recording.load(rec_path)
    ref = relative_to_start(truth_at(rec.truth, rec.t_ns))
    est = KeyframeFlow(rec.camera, KeyframeParams(**params))
    yaw, renew = np.empty(len(rec)), np.zeros(len(rec), bool)
    for i in range(len(rec)):
        step = est.step(np.array(rec.frames[i]), int(rec.t_ns[i]))
        yaw[i], renew[i] = step.pose[2], step.keyframe
    err = np.diff((np.unwrap(yaw) - ref.yaw)[renew])
    path = float(np.hypot(*np.diff(ref.xy, axis=0).T).sum())
    return 1e3 * math.sqrt(float(err @ err) / path)


def test_the_correction_lowers_the_chains_heading_noise_at_speed(fast_s):
    off = _chain_noise(fast_s, deformation_bias=False)
    on = _chain_noise(fast_s)
    assert on < 0.75 * off  # (1.71 → 1.07 mrad/√m measured)
