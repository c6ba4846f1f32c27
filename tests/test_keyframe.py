"""KeyframeFlow (robotd/estimator/flow/keyframe.py) on small synthetic floors with known motion.

Frames are rendered here from a seeded random texture through robotd.sim.render's floor_under_pixels, which
shares no projection code with the estimator's CameraModel: a sign or axis error in either shows up as a
wrong motion instead of cancelling out. 160×120 at f = 150 px from 0.2 m: one pixel is 1.33 mm of floor.
"""

from __future__ import annotations

import itertools
import math
import pickle

import cv2
import numpy as np
import pytest

from robotd.estimator.camera_model import CameraModel, Intrinsics, Mount
from robotd.estimator.flow import KeyframeFlow, KeyframeParams
from robotd.estimator.se2 import compose_jacobians, wrap_angle
from robotd.sim.render import Lens, Placement, floor_under_pixels, illumination
from robotd.sim.simulate import TYPICAL_DISTORTION

W, H, F, HEIGHT_M = 160, 120, 150.0, 0.2
PX_M = HEIGHT_M / F  # 1.33 mm
TEXEL_M = 0.5e-3
T0 = 1_000_000_000
FRAME_NS = 8_333_333  # 120 fps

# Sub-pixel LK on a well-textured floor is good to a few hundredths of a pixel per keyframe (≤ 0.09 mm and
# 0.54 mrad measured on these scenes); the tolerances allow about three times that.
POS_TOL_M = 0.15 * PX_M  # 0.2 mm
YAW_TOL_RAD = 1.5e-3


def camera(pitch_deg: float = 0.0, distortion=(0.0,) * 5):
    """The estimator's camera model and, from the independent renderer, the floor under every pixel."""
    lens = Lens(W, H, F, F, (W - 1) / 2, (H - 1) / 2, tuple(distortion))
    place = Placement(0.12, 0.0, HEIGHT_M, math.radians(pitch_deg), 0.0)
    mount = Mount(place.x_m, place.y_m, place.height_m, place.pitch_rad, place.yaw_rad)
    cam = CameraModel(W, H, Intrinsics(F, F, lens.cx, lens.cy), mount, tuple(distortion))
    return cam, floor_under_pixels(lens, place)


class Scene:
    """A textured floor (seeded, blurred noise: ~1.5 mm blobs) seen from the robot at a given pose."""

    def __init__(self, under, seed: int = 0, origin=(-0.3, -0.3), size_m=(1.2, 0.6)) -> None:
        rng = np.random.default_rng(seed)
        noise = rng.uniform(0, 255, (round(size_m[1] / TEXEL_M), round(size_m[0] / TEXEL_M))).astype(np.float32)
        self.texture = cv2.normalize(cv2.GaussianBlur(noise, (0, 0), 3.0), None, 20, 235, cv2.NORM_MINMAX)
        self.bx, self.by = under
        self.origin = origin

    def view(self, x: float, y: float, yaw: float) -> np.ndarray:
        c, s = math.cos(yaw), math.sin(yaw)
        wx = x + c * self.bx - s * self.by
        wy = y + s * self.bx + c * self.by
        mx = ((wx - self.origin[0]) / TEXEL_M).astype(np.float32)
        my = ((wy - self.origin[1]) / TEXEL_M).astype(np.float32)
        img = cv2.remap(self.texture, mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REFLECT)
        return cv2.convertScaleAbs(img)


BLANK = np.full((H, W), 128, np.uint8)


@pytest.fixture(scope="module")
def flat():
    cam, under = camera()
    return cam, Scene(under)


@pytest.fixture(scope="module")
def tilted():
    """The simulator's usual look: pitched 15° forward through a cheap barrel-distorted lens."""
    cam, under = camera(15.0, TYPICAL_DISTORTION)
    return cam, Scene(under, seed=1)


def arc(dx: float, dy: float, dyaw: float, k: float):
    """The pose after share k of a motion: straight for dyaw == 0, else a constant-curvature arc of length dx."""
    if dyaw == 0.0 or dx == 0.0:
        return (dx * k, dy * k, dyaw * k)
    r, th = dx / dyaw, dyaw * k
    return (r * math.sin(th), r * (1.0 - math.cos(th)), th)


def run(est, scene, poses, t0: int = T0):
    return [est.step(scene.view(*p) if p is not None else BLANK, t0 + i * FRAME_NS) for i, p in enumerate(poses)]


MOTIONS_FLAT = [
    (0.03, 0.0, 0.0),  # 3 cm forward
    (-0.03, 0.0, 0.0),  # back
    (0.0, 0.01, 0.0),  # sideways to the left
    (0.02, -0.01, 0.0),
    (0.0, 0.0, 0.1),  # turning on the spot (about the rear axle, 12 cm behind the camera)
    (0.0, 0.0, -0.1),
    (0.04, 0.0, 0.08),  # an arc
]


# The tilted, distorted camera on a subset (forward, sideways, on the spot, an arc), to keep the suite quick.
MOTIONS = [("flat", m) for m in MOTIONS_FLAT] + [("tilted", MOTIONS_FLAT[i]) for i in (0, 2, 5, 6)]


@pytest.mark.parametrize(
    ("cam_name", "motion"), MOTIONS, ids=lambda m: m if isinstance(m, str) else "x{}_y{}_yaw{}".format(*m)
)
def test_known_motion_is_recovered(cam_name, motion, request):
    cam, scene = request.getfixturevalue(cam_name)
    n = 20
    poses = [arc(*motion, i / n) for i in range(n + 1)]
    steps = run(KeyframeFlow(cam), scene, poses)
    assert all(s.valid for s in steps[1:])
    x, y, yaw = steps[-1].pose
    ex, ey, eyaw = poses[-1]
    assert x == pytest.approx(ex, abs=POS_TOL_M)
    assert y == pytest.approx(ey, abs=POS_TOL_M)
    assert wrap_angle(yaw - eyaw) == pytest.approx(0.0, abs=YAW_TOL_RAD)


def test_speed_is_measured(flat):
    cam, scene = flat
    v = 0.3  # m/s: 2.5 mm a frame
    steps = run(KeyframeFlow(cam), scene, [(v * i * FRAME_NS * 1e-9, 0.0, 0.0) for i in range(30)])
    vx, vy, w = steps[-1].velocity
    assert vx == pytest.approx(v, rel=0.01)
    assert abs(vy) < 0.003 and abs(w) < 0.01
    d = steps[-1].delta  # one frame's motion
    assert d[0] == pytest.approx(v * FRAME_NS * 1e-9, abs=0.1 * PX_M)


def test_first_frame_is_a_keyframe_at_the_origin(flat):
    cam, scene = flat
    s = KeyframeFlow(cam).step(scene.view(0.05, 0.02, 0.3), T0)  # wherever the robot stands: that is zero
    assert s.keyframe
    assert s.pose == (0.0, 0.0, 0.0)
    assert not s.valid


def test_standing_still_keeps_the_keyframe_and_the_origin(flat):
    cam, scene = flat
    steps = run(KeyframeFlow(cam), scene, [(0.0, 0.0, 0.0)] * 30)
    assert [s.keyframe for s in steps] == [True] + [False] * 29
    assert all(s.valid for s in steps[1:])
    assert np.abs(steps[-1].pose).max() < 1e-5


def test_keyframes_are_renewed_as_the_floor_moves(flat):
    cam, scene = flat
    p = KeyframeParams()
    max_travel = p.max_travel_frac * min(W, H) * cam.metres_per_pixel()  # 24 mm of floor
    step_m = 0.0025
    n = 60  # 15 cm: six keyframes' worth
    steps = run(KeyframeFlow(cam), scene, [(step_m * i, 0.0, 0.0) for i in range(n)])
    kf = [i for i, s in enumerate(steps) if s.keyframe]
    travel = n * step_m
    assert len(kf) >= 1 + int(travel / (max_travel + step_m))
    # Each keyframe served until the travel ran out, and not much past it.
    for a, b in itertools.pairwise(kf):
        assert (b - a) * step_m <= max_travel + step_m
        assert (b - a) * step_m >= 0.5 * max_travel
    # Every measurement is against the current keyframe: within its travel.
    assert max(math.hypot(s.rel[0], s.rel[1]) for s in steps) <= max_travel + step_m
    assert steps[-1].pose[0] == pytest.approx(step_m * (n - 1), abs=POS_TOL_M)


def test_keyframes_are_renewed_as_the_robot_turns(flat):
    cam, scene = flat
    p = KeyframeParams()
    dyaw = 0.01
    n = 50  # half a radian on the spot: more than three keyframes' worth of yaw
    steps = run(KeyframeFlow(cam), scene, [(0.0, 0.0, dyaw * i) for i in range(n)])
    assert sum(s.keyframe for s in steps) >= 1 + int(dyaw * (n - 1) / (p.max_keyframe_yaw_rad + dyaw))
    assert max(abs(s.rel[2]) for s in steps) <= p.max_keyframe_yaw_rad + dyaw
    assert all(s.valid for s in steps[1:])
    assert steps[-1].pose[2] == pytest.approx(dyaw * (n - 1), abs=2 * YAW_TOL_RAD)


def test_only_the_frame_that_becomes_a_keyframe_tracks_every_feature(tilted):
    cam, scene = tilted
    p = KeyframeParams()
    steps = run(KeyframeFlow(cam), scene, [(0.0025 * i, 0.0, 0.002 * i) for i in range(60)])
    renewals = [s for s in steps[1:] if s.keyframe]
    assert len(renewals) >= 3
    # The chain is made of the renewal frames' fits: they use every feature; the frames between use the subset.
    assert all(s.tracked > p.between_features for s in renewals)
    assert all(s.tracked <= p.between_features for s in steps[1:] if not s.keyframe)
    assert all(s.valid for s in steps[1:])


# The LED hot spot and vignetting of the simulator, fixed in the image while the floor moves under it.
LIGHT = illumination(Lens(W, H, F, F, (W - 1) / 2, (H - 1) / 2, (0.0,) * 5), 0.5)


def _lit(img: np.ndarray) -> np.ndarray:
    return cv2.convertScaleAbs(img * LIGHT)


def test_the_flat_field_changes_only_with_a_keyframe_and_learns_nothing_standing_still(flat):
    cam, scene = flat
    est = KeyframeFlow(cam)
    poses = [(0.0025 * i, 0.0, 0.0) for i in range(90)] + [(0.0025 * 89, 0.0, 0.0)] * 60  # drive, then stand
    gains, steps, travel = [], [], []
    for i, pose in enumerate(poses):
        steps.append(est.step(_lit(scene.view(*pose)), T0 + i * FRAME_NS))
        gains.append(est._flat._gain.copy())
        travel.append(est._flat._travel_px)
    changed = [i for i in range(1, len(poses)) if not np.array_equal(gains[i], gains[i - 1])]
    assert changed, "the light's pattern was learnt and used"
    # A keyframe and every frame tracked against it are corrected by the same gain.
    assert all(steps[i].keyframe for i in changed)
    # Standing still teaches the flat field nothing (it would learn the floor under it) and changes no gain.
    assert travel[-1] == travel[91]
    assert not [i for i in changed if i > 91]
    assert steps[-1].pose == pytest.approx(steps[100].pose, abs=1e-6)


def test_the_flat_field_takes_the_light_out(flat):
    cam, scene = flat
    poses = [(0.0025 * i, 0.0, 0.0) for i in range(200)]  # half a metre under the LED's hot spot
    frames = [_lit(scene.view(*pose)) for pose in poses]
    err = {}
    for on in (False, True):
        est = KeyframeFlow(cam, KeyframeParams(flat_field=on))
        steps = [est.step(f, T0 + i * FRAME_NS) for i, f in enumerate(frames)]
        err[on] = max(math.hypot(s.pose[0] - q[0], s.pose[1] - q[1]) for s, q in zip(steps, poses, strict=True))
    assert err[True] < 0.7 * err[False]  # measured: 1.7 mm against 3.0 mm


NO_FLAT_FIELD = KeyframeParams(flat_field=False)


def _blank_after_texture(cam, scene, params, textured=10, blank=3, after=16):
    v = 0.0025
    poses = [(v * i, 0.0, 0.0) for i in range(textured)]
    poses += [None] * blank  # the floor goes blank (a featureless band, a covered lens)
    poses += [(v * i, 0.0, 0.0) for i in range(textured + blank, textured + blank + after)]
    return run(KeyframeFlow(cam, params), scene, poses)


def test_a_blank_frame_gives_an_invalid_step_and_tracking_resumes(flat):
    cam, scene = flat
    p = NO_FLAT_FIELD
    steps = _blank_after_texture(cam, scene, p, after=p.detect_retry_frames + 12)
    for s in steps[10:13]:
        assert not s.valid
        assert s.quality == 0.0
        assert s.rel_cov is None
        assert s.inliers == 0
        assert np.all(np.isfinite(s.pose))
    # While blank the pose is carried on at the last speed, so nothing jumps.
    assert steps[12].pose[0] == pytest.approx(0.0025 * 12, abs=1e-3)
    # Back on the texture: a new keyframe within the retry interval, then valid measurements again.
    back = steps[13 : 13 + p.detect_retry_frames + 2]
    assert any(s.keyframe for s in back)
    assert all(s.valid for s in steps[-5:])
    assert steps[-1].quality > 0.5
    assert steps[-1].pose[0] == pytest.approx(0.0025 * (len(steps) - 1), abs=2e-3)


def test_a_blank_frame_soon_after_start_is_invalid_with_the_default_flat_field(flat):
    cam, scene = flat
    steps = _blank_after_texture(cam, scene, KeyframeParams(), blank=6, after=0)
    assert [s.valid for s in steps[10:]] == [False] * 6


def test_a_blank_floor_from_the_start_never_raises(flat):
    cam, _ = flat
    est = KeyframeFlow(cam)
    steps = [est.step(BLANK, T0 + i * FRAME_NS) for i in range(12)]
    assert not any(s.valid for s in steps)
    assert all(s.quality == 0.0 for s in steps)
    assert all(np.isfinite(s.pose).all() and np.isfinite(s.cov).all() for s in steps)


def _assert_spd(m: np.ndarray) -> None:
    assert m.shape == (3, 3)
    assert np.all(np.isfinite(m))
    np.testing.assert_allclose(m, m.T, rtol=1e-9, atol=1e-18)
    assert np.linalg.eigvalsh(m).min() > 0.0


def test_covariances_are_positive_definite_and_grow_with_keyframes(tilted):
    cam, scene = tilted
    steps = run(KeyframeFlow(cam), scene, [arc(0.15, 0.0, 0.2, i / 60) for i in range(61)])
    assert sum(s.keyframe for s in steps) >= 4
    for s in steps[1:]:
        assert s.valid
        _assert_spd(s.cov)
        _assert_spd(s.delta_cov)
        _assert_spd(s.rel_cov)
    # Drift grows once per keyframe: the pose's uncertainty at the end exceeds that at the first renewal.
    first_renewal = next(i for i, s in enumerate(steps) if i > 0 and s.keyframe)
    assert np.trace(steps[-1].cov) > np.trace(steps[first_renewal].cov)
    # …and it is not absurd: the true error lies within a few sigma of it.
    err = np.subtract(steps[-1].pose, arc(0.15, 0.0, 0.2, 1.0))
    assert np.all(np.abs(err[:2]) <= 10 * np.sqrt(np.diag(steps[-1].cov))[:2] + POS_TOL_M)


def test_covariances_multiplied_when_read_are_the_eager_products(tilted):
    """cov and delta_cov are multiplied out only when read (the fused odometry never reads them): read long after
    the steps, they must be the very bits of the propagation written out here, frame by frame."""
    cam, scene = tilted
    steps = run(KeyframeFlow(cam), scene, [arc(0.15, 0.0, 0.2, i / 60) for i in range(61)])
    assert sum(s.keyframe for s in steps) >= 4 and all(s.valid for s in steps[1:])
    kf_pose, kf_cov = (0.0, 0.0, 0.0), np.zeros((3, 3))
    prev_rel, prev_rel_cov = (0.0, 0.0, 0.0), np.zeros((3, 3))
    for s in steps[1:]:  # read only now, after every step was made
        ja, jb = compose_jacobians(kf_pose, s.rel)
        assert np.array_equal(s.cov, ja @ kf_cov @ ja.T + jb @ s.rel_cov @ jb.T)
        c, sn = math.cos(prev_rel[2]), math.sin(prev_rel[2])
        rot = np.array([[c, sn, 0.0], [-sn, c, 0.0], [0.0, 0.0, 1.0]])
        assert np.array_equal(s.delta_cov, rot @ (s.rel_cov + prev_rel_cov) @ rot.T)
        prev_rel, prev_rel_cov = s.rel, s.rel_cov
        if s.keyframe:
            kf_pose, kf_cov = s.pose, s.cov
            prev_rel, prev_rel_cov = (0.0, 0.0, 0.0), np.zeros((3, 3))
    again = pickle.loads(pickle.dumps(steps[-1]))  # a step travels as plain arrays
    assert np.array_equal(again.cov, steps[-1].cov) and np.array_equal(again.delta_cov, steps[-1].delta_cov)


def test_the_covariance_grows_while_blind(flat):
    cam, scene = flat
    steps = run(KeyframeFlow(cam, NO_FLAT_FIELD), scene, [(0.0025 * i, 0.0, 0.0) for i in range(8)] + [None] * 4)
    traces = [np.trace(s.cov) for s in steps[7:]]
    assert all(b > a for a, b in itertools.pairwise(traces))
    for s in steps[8:]:
        _assert_spd(s.cov)


def _same(a, b) -> bool:
    if a.rel_cov is None or b.rel_cov is None:
        rel_cov_same = a.rel_cov is None and b.rel_cov is None
    else:
        rel_cov_same = np.array_equal(a.rel_cov, b.rel_cov)
    return (
        a.pose == b.pose
        and a.delta == b.delta
        and a.velocity == b.velocity
        and a.rel == b.rel
        and (a.valid, a.keyframe, a.tracked, a.inliers, a.quality)
        == (b.valid, b.keyframe, b.tracked, b.inliers, b.quality)
        and np.array_equal(a.cov, b.cov)
        and np.array_equal(a.delta_cov, b.delta_cov)
        and rel_cov_same
    )


def test_deterministic_and_reset_starts_afresh(tilted):
    cam, scene = tilted
    poses = [arc(0.05, 0.0, 0.1, i / 24) for i in range(25)] + [None, None]
    poses += [arc(0.05, 0.0, 0.1, 1.0)] * 3
    frames = [scene.view(*p) if p is not None else BLANK for p in poses]
    a, b = KeyframeFlow(cam), KeyframeFlow(cam)
    first = [a.step(f, T0 + i * FRAME_NS) for i, f in enumerate(frames)]
    second = [b.step(f, T0 + i * FRAME_NS) for i, f in enumerate(frames)]
    assert all(_same(x, y) for x, y in zip(first, second, strict=True))
    a.reset()
    # After reset the clock may start anywhere: a replay from another recording, say.
    again = [a.step(f, 5 * T0 + i * FRAME_NS) for i, f in enumerate(frames)]
    assert all(_same(x, y) for x, y in zip(first, again, strict=True))
    assert first[-1].pose != (0.0, 0.0, 0.0)  # it did go somewhere


def test_tracks_are_those_of_lk_with_its_error_measure(tilted):
    """_track asks LK for the windows' smallest eigenvalue instead of its (unused) error, which is cheaper: the
    tracks, their verdicts and forward–backward disagreements must be the very bits of the plain call's, for
    guesses good, bad and far off (most of those fail), on a blank frame, at one level and with the pyramid; and so
    must every step of a drive."""
    cam, scene = tilted
    poses = [arc(0.06, 0.0, 0.1, i / 20) for i in range(21)] + [None, None] + [arc(0.06, 0.0, 0.1, 1.0)] * 3
    frames = [scene.view(*p) if p is not None else BLANK for p in poses]
    fast, plain = KeyframeFlow(cam), KeyframeFlow(cam)
    plain._LK_FLAGS = cv2.OPTFLOW_USE_INITIAL_FLOW  # LK computing its error measure, as before
    a = [fast.step(f, T0 + i * FRAME_NS) for i, f in enumerate(frames)]
    b = [plain.step(f, T0 + i * FRAME_NS) for i, f in enumerate(frames)]
    assert all(_same(x, y) for x, y in zip(a, b, strict=True))
    assert sum(s.keyframe for s in a) >= 2 and not a[21].valid  # it renewed, and it lost the blank frames

    est = KeyframeFlow(cam)
    est.step(scene.view(0.0, 0.0, 0.0), T0)
    idx = np.arange(len(est._kf_pts))
    moved = scene.view(0.004, 0.001, 0.01)
    rng = np.random.default_rng(5)
    for frame, spread in ((moved, 0.5), (moved, 3.0), (moved, 30.0), (BLANK, 1.0)):
        guess = (est._kf_pts + rng.normal(0.0, spread, est._kf_pts.shape)).astype(np.float32)
        guess = np.clip(guess, 0.0, (W - 1, H - 1)).astype(np.float32)
        for levels in (0, 3):
            est._LK_FLAGS = KeyframeFlow._LK_FLAGS
            p1, good, fb = est._track(frame, idx, guess, levels)
            est._LK_FLAGS = cv2.OPTFLOW_USE_INITIAL_FLOW
            q1, ok, fb_plain = est._track(frame, idx, guess, levels)
            assert np.array_equal(p1, q1) and np.array_equal(good, ok) and np.array_equal(fb, fb_plain)
            if frame is moved and spread == 0.5:
                assert good.mean() > 0.5  # the comparison is not of failures only


def test_detected_features_floor_points_are_pixel_to_floors(tilted):
    """Features found at full size sit on whole pixels, whose floor points are looked up: they must be the very
    values pixel_to_floor gives (through the pitched, distorted lens, where the undistortion iterates)."""
    cam, scene = tilted
    est = KeyframeFlow(cam)
    pts = est._detect(scene.view(0.01, 0.0, 0.05))
    assert len(pts) > 50 and np.array_equal(pts, np.round(pts))
    assert np.array_equal(est._floor_of_detected(pts), cam.pixel_to_floor(pts))
    corners = np.array([[0, 0], [W - 1, 0], [0, H - 1], [W - 1, H - 1]], np.float32)  # where distortion is largest
    assert np.array_equal(est._floor_of_detected(corners), cam.pixel_to_floor(corners))


def test_the_estimator_does_not_modify_or_keep_the_callers_frame(flat):
    cam, scene = flat
    frames = [scene.view(0.002 * i, 0.0, 0.0) for i in range(12)]
    est = KeyframeFlow(cam)
    ref = [est.step(f.copy(), T0 + i * FRAME_NS) for i, f in enumerate(frames)]
    # The same frames through one reused buffer, overwritten after each step (a camera's ring buffer).
    est.reset()
    buf = np.empty_like(frames[0])
    out = []
    for i, f in enumerate(frames):
        buf[...] = f
        out.append(est.step(buf, T0 + i * FRAME_NS))
        np.testing.assert_array_equal(buf, f)
        buf[...] = 0
    assert all(_same(x, y) for x, y in zip(ref, out, strict=True))
