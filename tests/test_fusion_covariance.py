"""The fused pose's covariance grows as its model says (robotd/estimator/fusion.py, docs/estimator.md "Fusion").

Fusion is driven directly, as Odometry drives it (trusts() with the fit's quality, then floor_seen()), on straight
drives with exact fits, so that the covariance can be written out by hand.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from robotd.estimator.fusion import WEAK_QUALITY_MIN, Fusion
from robotd.estimator.params import FusionParams

Z3 = np.zeros((3, 3))


def drive_straight(fu: Fusion, keyframes: int, frames: int, step_m: float, rel_cov=Z3, quality: float = 1.0):
    """`keyframes` keyframes of `frames` frames each, `step_m` a frame straight ahead, exact fits."""
    for _ in range(keyframes):
        for j in range(1, frames + 1):
            assert fu.trusts(True, quality)
            fu.floor_seen((j * step_m, 0.0, 0.0), rel_cov, j == frames, 1.0)


def walk_yaw_var(p: FusionParams, travel_m: float, step_m: float) -> float:
    """One keyframe's unmodelled heading variance, by the model: a floor, and a walk per metre of travel that grows
    with the motion a frame beyond flow_motion_free_m."""
    motion = max(0.0, step_m - p.flow_motion_free_m)
    return (p.flow_cov_floor_m / 0.05) ** 2 + (p.flow_yaw_walk_rad**2 + p.flow_yaw_motion_rad**2 * motion) * travel_m


def test_the_heading_walks_with_travel_and_faster_when_the_floor_moves_more_a_frame():
    p = FusionParams()
    assert p.flow_yaw_motion_rad > 0 and p.flow_motion_free_m > 0.002
    slow, fast = Fusion(p), Fusion(p)
    # The same 1.2 m in 48 keyframes of 25 mm: 2 mm a frame (within the free motion) against 12.5 mm.
    drive_straight(slow, 48, 12, 0.025 / 12)
    drive_straight(fast, 48, 2, 0.0125)
    assert slow.pose[0] == pytest.approx(1.2) and fast.pose[0] == pytest.approx(1.2)
    # Straight ahead the heading's variance is the keyframes' sum (no lever arm feeds it).
    assert slow.pose_cov[2, 2] == pytest.approx(48 * walk_yaw_var(p, 0.025, 0.025 / 12), rel=1e-9)
    assert fast.pose_cov[2, 2] == pytest.approx(48 * walk_yaw_var(p, 0.025, 0.0125), rel=1e-9)
    assert fast.pose_cov[2, 2] > 10 * slow.pose_cov[2, 2]
    # …and the sideways variance grows with the heading's, as distance² (about L³/3 for a random walk).
    assert fast.pose_cov[1, 1] > 10 * slow.pose_cov[1, 1]
    # Twice the distance: twice the heading's variance.
    longer = Fusion(p)
    drive_straight(longer, 96, 2, 0.0125)
    assert longer.pose_cov[2, 2] == pytest.approx(2 * fast.pose_cov[2, 2], rel=1e-9)


def test_a_weak_fit_and_the_fits_against_its_keyframe_count_for_less():
    p = FusionParams(flow_walk_m=0.0, flow_yaw_walk_rad=0.0, flow_yaw_motion_rad=0.0)
    rel_cov = np.diag([1e-8, 1e-8, 1e-8])
    floor_yaw = (p.flow_cov_floor_m / 0.05) ** 2
    fu = Fusion(p)
    drive_straight(fu, 1, 4, 0.005, rel_cov, quality=1.0)
    strong = fu.pose_cov[2, 2]
    assert strong == pytest.approx(1e-8 + floor_yaw, rel=1e-9)
    # A weak keyframe fit (the edge of a blank patch): its covariance × (weak / quality)².
    q = 0.05
    factor = (p.flow_weak_quality / max(q, WEAK_QUALITY_MIN)) ** 2
    drive_straight(fu, 1, 4, 0.005, rel_cov, quality=q)
    assert fu.pose_cov[2, 2] - strong == pytest.approx(factor * 1e-8 + floor_yaw, rel=1e-9)
    # A strong fit against that keyframe is still worth only as much as the keyframe's own features…
    after_weak = fu.pose_cov[2, 2]
    assert fu.trusts(True, 1.0)
    fu.floor_seen((0.005, 0.0, 0.0), rel_cov, True, 1.0)
    assert fu.pose_cov[2, 2] - after_weak == pytest.approx(factor * 1e-8 + floor_yaw, rel=1e-9)
    # …and once the keyframe is renewed on strong fits, the fits count in full again.
    renewed = fu.pose_cov[2, 2]
    drive_straight(fu, 1, 4, 0.005, rel_cov, quality=1.0)
    assert fu.pose_cov[2, 2] - renewed == pytest.approx(1e-8 + floor_yaw, rel=1e-9)


def test_the_gyro_bias_error_grows_the_heading_variance_of_a_dropout_as_time_squared():
    p = FusionParams()
    fu = Fusion(p, gyro=True)
    pb = fu.gyro.P[1, 1]
    dt, n = 1 / 120, 240  # two seconds on the gyro, driving straight
    for _ in range(n):
        fu.floor_lost(0.002, dt, 0.0, False, False)
    t = n * dt
    expected = p.gyro_noise_rps_rthz**2 * t + pb * t * t
    assert fu.pose_cov[2, 2] == pytest.approx(expected, rel=1e-6)
    # The bias's share is T² (coherent), not T·dt (white): here 240 times more than white noise would give.
    assert pb * t * t > 100 * pb * t * dt
    assert math.sqrt(fu.pose_cov[2, 2]) > math.sqrt(pb) * t


def test_without_a_gyro_the_published_noise_model_does_not_move_the_pose():
    """Without a gyro the covariance feeds nothing back: other published noise numbers, the same poses. (With one,
    the fits' variance is what weighs the chain against the gyro: GyroCalibration.)"""
    runs = []
    for params in (FusionParams(), FusionParams(flow_yaw_walk_rad=0.01, view_sigma_rad=0.01, flow_yaw_motion_rad=0.1,
                                                flow_weak_quality=0.9, flow_walk_m=0.01)):  # fmt: skip
        fu = Fusion(params)
        rng = np.random.default_rng(7)
        poses = []
        for k in range(300):
            j = k % 5 + 1
            rel = (j * 0.004, 0.0002 * j, 0.002 * j)
            assert fu.trusts(True, float(rng.uniform(0.05, 1.0)))
            fu.floor_seen(rel, np.diag([1e-8, 1e-8, 1e-7]), j == 5, 1.0)
            poses.append(fu.pose)
        seen_var = fu.pose_cov[2, 2]
        for _ in range(30):
            fu.floor_lost(0.002, 1 / 120, None, False, True)
            poses.append(fu.pose)
        runs.append((np.array(poses), seen_var))
    (a, var_a), (b, var_b) = runs
    assert np.array_equal(a, b)
    assert var_b > 2 * var_a  # the covariance did change


def test_a_scale_applies_to_the_camera_s_motion_not_to_the_lever_arm_s_swing():
    """A camera 0.12 m ahead of the axle, its height 3 % off: the flow's base motion is the camera's (3 % short)
    less the lever arm's swing (exact). λ = 1.03 on the base's motion is off sideways by 0.03 × 0.12 m per radian
    turned; with the lever arm known it is exact."""
    lever, lam = (0.12, 0.0), 1.03
    arc_r, turn = 0.5, 0.1  # one keyframe: 0.1 rad along a 0.5 m arc
    base = (arc_r * math.sin(turn), arc_r * (1 - math.cos(turn)), turn)
    swing = ((math.cos(turn) - 1) * lever[0], math.sin(turn) * lever[0])
    camera = (base[0] + swing[0], base[1] + swing[1])
    measured = (camera[0] / lam - swing[0], camera[1] / lam - swing[1], turn)  # what the flow reports
    plain, known = Fusion(), Fusion(lever_m=lever)
    for fu in (plain, known):
        assert fu.trusts(True, 1.0)
        fu.floor_seen(measured, Z3, True, lam)
    assert known.pose == pytest.approx(base, abs=1e-12)
    sideways = plain.pose[1] - base[1]
    assert sideways == pytest.approx(-(lam - 1) * lever[0] * math.sin(turn), rel=1e-9)
    # λ = 1: the lever arm changes nothing, bit for bit.
    a, b = Fusion(), Fusion(lever_m=lever)
    for fu in (a, b):
        assert fu.trusts(True, 1.0)
        fu.floor_seen(measured, Z3, True, 1.0)
    assert a.pose == b.pose
