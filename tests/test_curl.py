"""The lean's curl (robotd/estimator/flow/curl.py): the shear a tilt leaves in a rigid fit, the gain learnt from it,
and the flow on a simulated chassis that leans out of its turns."""

import math
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from robotd import recording
from robotd.estimator.flow.curl import CurlGain, curl_regressor, tilt_turn
from robotd.estimator.flow.keyframe import KeyframeFlow
from robotd.estimator.flow.motion import RigidRansac
from robotd.estimator.params import KeyframeParams
from robotd.offline.evaluate import relative_to_start, truth_at
from robotd.sim.chassis import ChassisSpec
from robotd.sim.simulate import SimSpec, simulate


def _footprint(n: int = 120, seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    return np.column_stack([rng.uniform(0.10, 0.25, n), rng.uniform(-0.09, 0.09, n)])


@pytest.mark.parametrize("direction", [0.0, 0.4, -2.0, 1.6])
@pytest.mark.parametrize("gradient", [(0.0, 4.0), (1.5, -3.0), (4.0, 0.0)])
def test_a_tilt_leaves_in_the_residuals_the_turn_it_gives_the_fit(direction, gradient):
    # A tilt makes the floor's scale vary across the view: the motion field of a translation T is T + T·gᵀ(p − p̄).
    # The rigid fit reads part of that gradient as a turn (on a finite set of points, even a gradient along T);
    # what it leaves in the residuals tells how much.
    b = _footprint()
    t = 0.03 * np.array([math.cos(direction), math.sin(direction)])
    g = np.array(gradient) * 1e-2  # scale change per metre across the floor: a tilt of a few mrad
    d = b - b.mean(axis=0)
    # A real camera's scale varies about its own foot, not about the points' centroid: an isotropic part too.
    a = b + t + np.outer(d @ g, t) + 0.003 * d
    fit = RigidRansac().fit(a, b, threshold_m=1e-3)
    false_turn = fit.motion[2]  # the true motion does not turn
    assert abs(false_turn) > 1e-4  # 0.1–0.7 mrad here: as large as a fast drive's fit error
    turn, cx, cy = tilt_turn(a, b, fit.motion)
    assert turn == pytest.approx(false_turn, rel=0.03)
    assert (cx, cy) == pytest.approx(tuple(a.mean(axis=0)))
    # Reversing through the same tilt reads the opposite turn, and so does the regressor of a reversing robot whose
    # lean (it follows v·ω) is the same.
    back = b - t + np.outer(d @ g, -t) + 0.003 * d
    assert RigidRansac().fit(back, b, threshold_m=1e-3).motion[2] == pytest.approx(-false_turn, rel=0.05)


def test_a_rigid_motion_or_a_uniform_scale_leaves_no_tilt_turn():
    b = _footprint()
    c, s = math.cos(0.05), math.sin(0.05)
    a = b @ np.array([[c, s], [-s, c]]) + (0.02, -0.004)
    fit = RigidRansac().fit(a, b, threshold_m=1e-3)
    assert abs(tilt_turn(a, b, fit.motion)[0]) < 1e-9
    # A camera height a little off scales the whole view alike: that is the flow's scale, not a tilt.
    scaled = a + 0.003 * (a - a.mean(axis=0))
    fit = RigidRansac().fit(scaled, b, threshold_m=1e-3)
    assert abs(fit.motion[2] - 0.05) < 1e-9 and abs(tilt_turn(scaled, b, fit.motion)[0]) < 1e-9
    assert tilt_turn(a, b, (0.0, 0.0, 0.0)) is None  # no travel: nothing to tell


def test_the_regressor_follows_the_lean_and_the_signed_travel():
    # The lean follows the lateral acceleration v·ω; the false turn, the lean times the travel along the heading.
    assert curl_regressor(1.0, 0.5, (0.03, 0.001, 0.01)) == pytest.approx(0.015)
    assert curl_regressor(-1.0, 0.5, (-0.03, 0.001, 0.01)) == pytest.approx(0.015)  # reversing through the turn
    assert curl_regressor(-1.0, -0.5, (-0.03, 0.0, -0.01)) == pytest.approx(-0.015)
    assert curl_regressor(1.0, 0.0, (0.03, 0.0, 0.0)) == 0.0


def test_uncurl_turns_the_motion_back_about_the_fit_points():
    gain = CurlGain(0.01, 8e-4)
    gain.gain = 0.02
    x, centre, d = 0.05, (0.17, 0.01), 0.02 * 0.05
    # A pure turn by d about the centre: a = R(d)(b − c) + c, so t = c − R(d)c.
    c, s = math.cos(d), math.sin(d)
    motion = (centre[0] - (c * centre[0] - s * centre[1]), centre[1] - (s * centre[0] + c * centre[1]), d)
    assert gain.uncurl(motion, x, centre) == pytest.approx((0.0, 0.0, 0.0), abs=1e-12)
    assert gain.uncurl(motion, 0.0, centre) == motion


def test_the_gain_is_learnt_from_tilt_turns_that_follow_the_lateral_acceleration():
    rng = np.random.default_rng(3)
    for true_gain in (0.0, 0.02):
        gain = CurlGain(0.01, 8e-4)
        applied = 0.0  # what the chain has been corrected by: gain·x at each fit, and each learn()'s take-back
        total_x = 0.0
        for k in range(150):
            x = 0.03 * 1.5 * math.sin(k / 12.0)  # 30 mm renewals through an S-curve's lateral acceleration
            applied += gain.gain * x
            turn = true_gain * x + rng.normal(0.0, 8e-4)
            applied += gain.learn(turn, x)
            total_x += x
            # However the gain moved, the chain carries the latest gain's correction for every renewal so far.
            assert applied == pytest.approx(gain.gain * total_x, abs=1e-12)
        assert gain.gain == pytest.approx(true_gain, abs=0.004)


def test_one_way_turns_whose_tilt_turns_lean_the_wrong_way_learn_no_gain():
    # A square's corners, all to the left at 0.5 m/s, with no chassis motion: the renewals' tilt turns hold a small
    # bias against the turn (measured on probe drives: a fitted gain of -0.006 to -0.010). A body leans out of
    # its turns, so a negative gain is no lean: it stays at zero and the chain is not turned by it.
    rng = np.random.default_rng(5)
    gain = CurlGain(0.01, 8e-4)
    applied = total_x = 0.0
    for k in range(150):
        x = 0.022 if k % 3 == 0 else 0.0  # the corners' renewals; the straights' regressor is zero
        total_x += x
        applied += gain.gain * x
        applied += gain.learn(-0.01 * x + rng.normal(0.0, 5e-4), x)
        assert gain.gain >= 0.0
    assert gain.gain == 0.0 and applied == pytest.approx(0.0, abs=1e-15)
    # …while a lean that follows the turn is still learnt after it (the wrong-way evidence weighs against it: 0.015),
    # and the chain still carries the latest gain's correction for every renewal, clamped ones included.
    for k in range(300):
        x = 0.03 * math.sin(k / 12.0)
        applied += gain.gain * x
        applied += gain.learn(0.02 * x + rng.normal(0.0, 8e-4), x)
        total_x += x
        assert applied == pytest.approx(gain.gain * total_x, abs=1e-12)
    assert 0.01 < gain.gain < 0.025


def test_a_gain_sigma_of_zero_turns_it_off():
    gain = CurlGain(0.0, 8e-4)
    assert gain.learn(0.01, 0.05) == 0.0 and gain.gain == 0.0


def test_a_renewal_that_cannot_tell_still_joins_the_chain_and_a_wild_one_is_held():
    gain = CurlGain(0.01, 8e-4)
    applied = gain.gain * 0.04 + gain.learn(None, 0.04)  # no tilt turn from this fit: the gain stays
    assert gain.gain == 0.0 and applied == 0.0
    applied += gain.gain * 0.04 + gain.learn(0.05, 0.04)  # 50 mrad: a fit gone wrong, held to 4σ (3.2 mrad)
    assert 0.0 < gain.gain < 0.0032 * 0.04 / (0.04**2 + (8e-4 / 0.01) ** 2) + 1e-9
    assert applied == pytest.approx(gain.gain * 0.08)  # both renewals carry the latest gain


LEAN_ONLY = dict(height_amp_m=0.0, pitch_per_accel_deg=0.0, pitch_amp_deg=0.0, roll_amp_deg=0.0, floor_bump_rms_m=0.0)


@pytest.fixture(scope="module")
def s_curves(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    """The S-curve at 1 m/s on a chassis that leans 1° per m/s² out of its turns, and on one that does not."""
    out = {}
    for name, lean in (("leaning", 1.0), ("stiff", 0.0)):
        chassis = ChassisSpec(roll_per_accel_deg=lean, **LEAN_ONLY)
        spec = SimSpec("s-curve", width=160, height=120, fps=58.9, textures=("gravel", "grass"), seed=5,
                       speed_scale=4.0, camera_height_m=0.2)  # fmt: skip
        out[name] = tmp_path_factory.mktemp("curl") / name
        simulate(out[name], replace(spec, chassis=chassis).with_all_effects())
    return out


def _flow(rec_path: Path, **params) -> tuple[float, float, float]:
    """The flow alone: (largest heading error, mrad; largest position error, mm; the curl gain learnt)."""
    rec = recording.load(rec_path)
    ref = relative_to_start(truth_at(rec.truth, rec.t_ns))
    est = KeyframeFlow(rec.camera, KeyframeParams(**params))
    poses = np.array([est.step(np.array(rec.frames[i]), int(rec.t_ns[i])).pose for i in range(len(rec))])
    yaw = np.abs(np.unwrap(poses[:, 2]) - ref.yaw).max() * 1e3
    pos = np.hypot(*(poses[:, :2] - ref.xy).T).max() * 1e3
    return float(yaw), float(pos), est._curl.gain


def test_the_flow_takes_a_leaning_chassis_curl_out(s_curves):
    yaw_off, pos_off, _ = _flow(s_curves["leaning"], curl_gain_sigma=0.0)
    yaw_on, pos_on, gain = _flow(s_curves["leaning"])
    # The lean reads each turn several per cent too far here: 51 mrad of heading and 73 mm of position off over 3 m
    # without the correction; 16 mrad and 11 mm with it (measured). The gain: 17.5 mrad of roll per m/s² over twice
    # the height is 0.044, times what the footprint's shape makes of it (1.1–1.5): 0.063 learnt.
    assert yaw_off > 35.0 and pos_off > 50.0
    assert yaw_on < 0.5 * yaw_off and pos_on < 0.3 * pos_off
    assert 0.04 < gain < 0.09


def test_a_chassis_that_does_not_lean_learns_no_gain(s_curves):
    yaw_off, pos_off, _ = _flow(s_curves["stiff"], curl_gain_sigma=0.0)
    yaw_on, pos_on, gain = _flow(s_curves["stiff"])
    assert abs(gain) < 0.005  # (0.0013 measured)
    assert yaw_on < yaw_off + 1.0 and pos_on < pos_off + 1.0  # (measured 4.8 → 4.2 mrad, 7.6 → 3.4 mm)


@pytest.fixture(scope="module")
def square_looking_down(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """The 1 m square at 0.5 m/s, every corner a left turn, no chassis motion, the camera straight down (as on the
    robot)."""
    spec = SimSpec("square", width=160, height=120, fps=58.9, textures=("gravel", "grass"), seed=5, speed_scale=2.0,
                   camera_height_m=0.2)  # fmt: skip
    out = tmp_path_factory.mktemp("curl") / "square"
    simulate(out, replace(spec.with_all_effects(), pitch_deg=0.0))
    return out


def test_one_way_corners_do_not_teach_a_negative_gain(square_looking_down):
    # Before the gain was held non-negative it learnt -0.0028 here and doubled the heading's error (4.2 mrad
    # against 2.0 with the curl off); on probe drives of the same kind, 15 mrad against 2.6.
    yaw_off, pos_off, _ = _flow(square_looking_down, curl_gain_sigma=0.0)
    yaw_on, pos_on, gain = _flow(square_looking_down)
    assert gain >= 0.0
    assert yaw_on < yaw_off + 0.5 and pos_on < pos_off + 0.5
