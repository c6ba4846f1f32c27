"""ScaleEstimator (robotd/estimator/scale.py): the wheel's distance against the floor's, on good stretches.

The estimator is fed as Odometry feeds it: each frame's floor distance (flow) at the frame's time, then the
wheel's latest sample that is LAG old, at the sample's own time — so the wheel's reading has to be matched to
the floor's distance at that earlier time, not the frame's.
"""

from __future__ import annotations

import itertools
import math

import numpy as np
import pytest

from robotd.estimator import scale
from robotd.estimator.scale import ScaleEstimator

FPS = 120.0
WHEEL_HZ = 500.0
LAG_NS = 20_000_000
T0 = 1_000_000_000


def feed(est, wheel_m, floor_m, duration_s, *, good=lambda t: True, start_s=0.0, on_frame=lambda est: None,
         heading=lambda t: 0.0):  # fmt: skip
    """Drives est over duration_s: wheel_m(t), floor_m(t) are the two distances, heading(t) the chain's; good(t)
    False interrupts."""
    te = np.arange(0.0, start_s + duration_s + 1.0, 1.0 / WHEEL_HZ)
    te_ns = T0 + np.round(te * 1e9).astype(np.int64)
    n = round(duration_s * FPS)
    for i in range(n):
        t_s = start_s + i / FPS
        t_ns = T0 + round(t_s * 1e9)
        if good(t_s):
            est.floor_seen(t_ns, floor_m(t_s), heading(t_s))
        else:
            est.interrupt()
        # The latest wheel sample old enough to be used, as Odometry hands it over.
        k = int(np.searchsorted(te_ns, t_ns - LAG_NS, side="right")) - 1
        if k >= 0:
            est.wheel_seen(int(te_ns[k]), wheel_m(te[k]))
        on_frame(est)


def test_without_data_the_scale_is_one():
    est = ScaleEstimator()
    assert est.scale == 1.0
    assert est.windows == 0
    est.wheel_seen(T0, 0.5)  # a wheel but no floor
    est.interrupt()
    assert est.scale == 1.0
    assert est.windows == 0


def test_floor_alone_or_wheel_alone_leaves_the_scale_at_one():
    only_floor = ScaleEstimator()
    for i in range(300):
        only_floor.floor_seen(T0 + i * 8_333_333, 0.0025 * i)
    assert (only_floor.scale, only_floor.windows) == (1.0, 0)
    only_wheel = ScaleEstimator()
    for i in range(300):
        only_wheel.wheel_seen(T0 + i * 2_000_000, 0.0006 * i)
    assert (only_wheel.scale, only_wheel.windows) == (1.0, 0)


@pytest.mark.parametrize("true_scale", [0.92, 1.0, 1.05, 1.12])
def test_finds_a_known_scale_between_wheel_and_floor(true_scale):
    # The wheel measures the truth; the flow's distances are short (or long) by the scale error.
    v = 0.3
    est = ScaleEstimator()
    feed(est, lambda t: v * t, lambda t: v * t / true_scale, duration_s=4.0)  # 1.2 m: four windows or so
    assert est.windows >= 3
    # Linear distances make the interpolation at the wheel sample's time exact: only float rounding remains.
    assert est.scale == pytest.approx(true_scale, abs=1e-6)


def test_finds_the_scale_driving_backward():
    est = ScaleEstimator()
    feed(est, lambda t: -0.3 * t, lambda t: -0.3 * t / 1.05, duration_s=4.0)
    assert est.windows >= 3
    assert est.scale == pytest.approx(1.05, abs=1e-6)


def test_the_wheel_reading_is_matched_at_its_own_time():
    # Speed changing all the time. The ratio of two distances over a window cancels a constant time offset, so
    # reading the floor at the frame's time instead of the wheel sample's (20 ms earlier) costs only ~5e-4 here;
    # interpolating at the sample's time leaves the curve's error between frames at 120 Hz, below 1e-5.
    def s(t):
        return 0.3 * t + 0.08 * math.sin(2 * math.pi * t / 0.9)

    est = ScaleEstimator()
    feed(est, s, lambda t: s(t) / 1.1, duration_s=5.0)
    assert est.windows >= 4
    assert est.scale == pytest.approx(1.1, abs=5e-5)


def test_no_update_before_a_whole_window_of_floor():
    est = ScaleEstimator()
    travel_s = 0.8 * scale.WINDOW_M / 0.3
    feed(est, lambda t: 0.3 * t, lambda t: 0.3 * t / 1.1, duration_s=travel_s)
    assert est.windows == 0
    assert est.scale == 1.0


def test_a_ratio_outside_the_bounds_is_not_a_scale():
    est = ScaleEstimator()
    feed(est, lambda t: 0.45 * t, lambda t: 0.3 * t, duration_s=4.0)  # the wheel claims 1.5×: it spins
    assert est.windows == 0
    assert est.scale == 1.0
    opposite = ScaleEstimator()
    feed(opposite, lambda t: -0.3 * t, lambda t: 0.3 * t, duration_s=4.0)  # disagree on the direction
    assert opposite.windows == 0
    assert opposite.scale == 1.0


def test_interruptions_keep_their_stretch_out_of_the_ratio():
    # 1.05 everywhere except inside two interruptions (a turn, a slip), where the wheel gains 3 cm on the
    # floor: a window spanning one would read about 1.17, still inside the bounds.
    true_scale, v = 1.05, 0.3
    bad = [(1.0, 1.3), (2.4, 2.7)]

    def extra(t):
        return sum(0.03 * min(max((t - a) / (b - a), 0.0), 1.0) for a, b in bad)

    def good(t):
        return not any(a <= t <= b for a, b in bad)

    est = ScaleEstimator()
    feed(est, lambda t: v * t + extra(t), lambda t: v * t / true_scale, duration_s=4.5, good=good)
    assert est.windows >= 2
    assert est.scale == pytest.approx(true_scale, abs=1e-6)

    # The same data without the interruptions: the slips get in, which is what interrupt() is there to prevent.
    unguarded = ScaleEstimator()
    feed(unguarded, lambda t: v * t + extra(t), lambda t: v * t / true_scale, duration_s=4.5)
    assert abs(unguarded.scale - true_scale) > 0.002


def test_a_changed_scale_is_followed_and_applied_once_significant():
    # Scale 1.0 for 3 s, then the flow starts reading 1.1 short (a heavier load lowered the camera).
    def floor(t):
        return 0.3 * t if t < 3.0 else 0.9 + 0.3 * (t - 3.0) / 1.1

    est = ScaleEstimator()
    feed(est, lambda t: 0.3 * t, floor, duration_s=3.0)
    assert est.scale == pytest.approx(1.0, abs=1e-9)
    assert est.applied == 1.0
    seen = []
    feed(est, lambda t: 0.3 * t, floor, duration_s=8.0, start_s=3.0,
         on_frame=lambda e: seen.append((e.scale, e.applied)))  # fmt: skip
    estimates = [a for a, _ in seen]
    updates = [b for a, b in itertools.pairwise(estimates) if abs(b - a) > 1e-9]
    assert len(updates) >= 8
    assert all(b > a for a, b in itertools.pairwise(updates))  # straight towards the new ratio
    assert 1.05 < updates[-1] <= 1.1 + 1e-9  # the old stretch still weighs, fading over scale.MEMORY_M
    assert all(min(1.0, a) - 1e-12 <= b <= max(1.0, a) + 1e-12 for a, b in seen)  # between one and the measured λ…
    assert seen[-1][1] == pytest.approx(seen[-1][0], abs=0.002)  # …and once sure, the measured one
    assert est.miscalibrated > 0.99


def test_a_wheel_within_its_tolerance_is_measured_but_hardly_applied():
    # A tyre 0.4 % larger than nominal against a calibrated camera: the camera is believed.
    est = ScaleEstimator()
    feed(est, lambda t: 1.004 * 0.3 * t, lambda t: 0.3 * t, duration_s=20.0)
    assert est.scale == pytest.approx(1.004, abs=1e-4)
    assert est.sigma < 0.002
    assert abs(est.applied - 1.0) < 0.0004
    # A camera 3 % off is not a tyre: applied within the first 0.6 m.
    off = ScaleEstimator()
    feed(off, lambda t: 1.03 * 0.3 * t, lambda t: 0.3 * t, duration_s=2.0)
    assert off.applied == pytest.approx(1.03, abs=0.003)


def feed_turning(est, s_true, heading, *, scale=1.0, wheel_y_m=0.0, floor_noise_m=0.0, duration_s, seed=0):
    """As feed(), with the chain's heading: the wheel `wheel_y_m` left of the centre line rolls s − y·θ; the flow
    reads s/scale, each frame off by its own error (the fits between keyframes: floor_noise_m, seeded)."""
    rng = np.random.default_rng(seed)
    feed(est, lambda t: s_true(t) - wheel_y_m * heading(t),
         lambda t: s_true(t) / scale + floor_noise_m * rng.standard_normal(), duration_s, heading=heading)  # fmt: skip


@pytest.mark.parametrize("seed", range(4))
def test_a_circle_leaves_a_calibrated_scale_alone(seed):
    # The 0.4 m circle: κ = 2.5 m⁻¹ throughout, the flow right on average but each frame ~1 mm off. Over one window
    # Δθ (exact) tracks the true distance better than Δflow does; taken as the window's curvature, least squares
    # read λ 2–7 % off with the wheel centimetres off the centre line, and a cut at 2.5 m⁻¹ kept only the windows
    # whose Δflow came out long. Neither λ nor y can be told from the other on a circle.
    v, kappa = 0.2, 2.5
    est = ScaleEstimator()
    feed_turning(est, lambda t: v * t, lambda t: kappa * v * t, floor_noise_m=0.001, duration_s=12.8, seed=seed)
    assert est.windows >= 40  # the whole circle counts, not the half whose flow read long
    # What is measured says how little it knows, and nothing is applied from it: the flow's scale stands.
    assert abs(est.scale - 1.0) < 3 * est.sigma
    assert est.sigma > scale.MEASURED_SIGMA
    assert est.applied == 1.0


def s_curve(wheel_y_m: float, scale_off: float = 1.04) -> ScaleEstimator:
    """An S whose steering swings smoothly, κ = 2 sin(2π s / 1.5 m) m⁻¹, at 0.25 m/s for 4 m, the encoder wheel
    wheel_y_m left of the centre line, the camera's scale scale_off."""
    v, amp, period = 0.25, 2.0, 1.5
    w = 2 * math.pi / period

    def heading(t):
        return amp / w * (1.0 - math.cos(w * v * t))

    est = ScaleEstimator()
    feed_turning(est, lambda t: v * t, heading, scale=scale_off, wheel_y_m=wheel_y_m, floor_noise_m=0.0005,
                 duration_s=16.0)  # fmt: skip
    return est


def test_a_wheel_off_the_centre_line_is_learnt_on_turns_of_both_signs():
    est = s_curve(wheel_y_m=0.07)  # the left rear wheel
    assert est.wheel_offset_m == pytest.approx(0.07, abs=0.007)
    assert est.scale == pytest.approx(1.04, abs=0.003)


@pytest.mark.parametrize("interrupted", [False, True])
def test_many_rejected_windows_while_others_wait_do_not_lose_their_curvature(interrupted):
    # A good stretch, then a metre the wheel disagrees with (a stuck encoder: every window rejected), then good
    # floor again: the windows still waiting for their neighbours keep the boundaries their curvature needs.
    v = 0.25
    est = ScaleEstimator()

    def wheel(t):
        return v * min(t, 1.0) + v * max(0.0, t - 5.0)  # stuck from 1 s to 5 s

    def floor(t):
        return v * t

    good = (lambda t: not 1.05 < t < 1.1) if interrupted else (lambda t: True)
    feed(est, wheel, floor, duration_s=8.0, good=good)  # used to raise IndexError: the boundaries were evicted
    assert est.windows > 10
    assert est.scale == pytest.approx(1.0, abs=0.01)  # the two windows half stuck count (no slip detector here)


def test_a_k_turn_s_span_is_not_a_curvature():
    # Forwards with the steering at full lock, then backwards with it reversed (the heading goes on turning while
    # the floor distance comes back): a span across the reversal would read κ many times the true 2 m⁻¹.
    est = ScaleEstimator()
    kappas = []
    original = est._commit

    def commit(w, f, kappa, fresh):
        kappas.append(kappa)
        original(w, f, kappa, fresh)

    est._commit = commit

    def s(t):  # 1 m forwards, then back
        return 0.25 * t if t < 4.0 else 1.0 - 0.25 * (t - 4.0)

    def heading(t):
        return 2.0 * (0.25 * t if t < 4.0 else 1.0 + 0.25 * (t - 4.0))  # the heading keeps turning the same way

    feed_turning(est, s, heading, duration_s=8.0)
    # Only the windows at the reversal itself are off (their own Δθ/Δflow, or a span that just touches it).
    off = [k for k in kappas if abs(abs(k) - 2.0) > 1e-3]
    assert len(kappas) > 30 and len(off) <= 2 and all(abs(k) <= 4.0 + 1e-6 for k in off)


def test_nothing_is_applied_while_the_fit_puts_the_wheel_where_no_rear_wheel_can_be():
    # The same S as above, but what the windows say needs the encoder wheel 12 cm off the centre line (a rear wheel
    # of this chassis is 7 cm off at most): not a scale measurement — after a hard acceleration pitched the view,
    # the first windows of a turn of one sign fitted λ 0.90 with y −0.10 m and 8 % was applied for a moment.
    est = s_curve(wheel_y_m=0.12)
    assert est.wheel_offset_m > scale.WHEEL_Y_MAX_M and est.sigma < scale.MEASURED_SIGMA
    assert est.applied == 1.0


def square(wheel_y_m: float, scale_off: float = 1.031, laps: float = 1.0) -> ScaleEstimator:
    """A square driven at 0.5 m/s with four left corners of 0.29 m radius (κ 3.4 m⁻¹, sharp in and out, as the
    simulator's square): 0.5 m straights between quarter arcs, the encoder wheel wheel_y_m left of the centre line,
    the camera's scale scale_off."""
    v, straight, radius = 0.5, 0.5, 0.29
    arc = math.pi / 2 * radius
    side = straight + arc

    def heading(t):
        s = v * t
        corners, into = divmod(s, side)
        return math.pi / 2 * (corners + min(max(into - straight, 0.0), arc) / arc)

    est = ScaleEstimator()
    feed_turning(est, lambda t: v * t, heading, scale=scale_off, wheel_y_m=wheel_y_m, floor_noise_m=0.0005,
                 duration_s=laps * 4 * side / v)  # fmt: skip
    return est


@pytest.mark.parametrize("wheel_y_m", [-0.07, 0.07])
def test_a_square_of_left_corners_tells_the_scale_from_the_offset(wheel_y_m):
    # Turns of one sign only, sharp in and out. Through a corner the wheel 7 cm out rolls 24 % more or less than
    # the centre: once beyond the ratio's bounds (every corner window rejected), and a curvature averaged over the
    # corner's edges read the straights next to it as turning. Both made λ and y trade: the 3 % camera learnt
    # 1.024 with y −3.5 cm (wheel right), or y +7.6 cm, past where a rear wheel can be, and nothing applied.
    est = square(wheel_y_m)
    assert est.scale == pytest.approx(1.031, abs=0.003)
    assert est.wheel_offset_m == pytest.approx(wheel_y_m, abs=0.005)
    assert est.applied == pytest.approx(1.031, abs=0.003)


def test_the_offset_the_fusion_uses_is_the_one_that_goes_with_the_applied_scale():
    # On a circle the fit knows λ·(1 − y·κ), not each: λ is not applied (it stays 1) and y alone is as unsure.
    # The fusion predicts the wheel from the flow times the applied λ, so it takes y given λ = 1: that is known.
    v, kappa = 0.25, 2.5
    est = ScaleEstimator()
    feed_turning(est, lambda t: v * t, lambda t: kappa * v * t, wheel_y_m=0.07, floor_noise_m=0.0005,
                 duration_s=12.0)  # fmt: skip
    assert est.applied == 1.0 and est.sigma > scale.MEASURED_SIGMA
    y, y_sigma = est.wheel_offset_at(est.applied)
    assert y == pytest.approx(0.07, abs=0.003) and y_sigma < 0.005
    assert est.wheel_offset_sigma_m > 3 * y_sigma  # the fit's y alone: its marginal, far less sure


def test_a_fit_that_turns_implausible_holds_the_applied_scale():
    # A straight teaches a 3 % camera; then turns that need the wheel 12 cm off the centre line: not a fit to act
    # on, and not a reason to forget the straight's λ either (dropping back to one rescales the whole path).
    v = 0.25
    y, amp, w = 0.12, 2.0, 2 * math.pi / 1.5

    def heading(t):
        return 0.0 if t < 8.0 else amp / w * (1.0 - math.cos(w * v * (t - 8.0)))

    est = ScaleEstimator()
    applied = []
    feed(est, lambda t: v * t - y * heading(t), lambda t: v * t / 1.03, duration_s=20.0, heading=heading,
         on_frame=lambda e: applied.append((e.applied, abs(e.wheel_offset_m) < scale.WHEEL_Y_MAX_M)))  # fmt: skip
    at_turns = applied[round(8.0 * FPS)][0]
    assert at_turns == pytest.approx(1.03, abs=0.003)
    assert not applied[-1][1]  # the fit did go implausible…
    assert all(a == pytest.approx(at_turns, abs=0.003) for a, _ in applied[round(8.0 * FPS) :])  # …and λ held


def test_a_wheel_off_the_centre_line_is_learnt_backwards_too():
    # The same S reversed: the wheel still rolls s − y·θ, and y is where it was (its sign once flipped: −0.069).
    v, amp, w = 0.25, 2.0, 2 * math.pi / 1.5

    def heading(t):
        return amp / w * (1.0 - math.cos(w * v * t))

    est = ScaleEstimator()
    feed_turning(est, lambda t: -v * t, heading, scale=1.04, wheel_y_m=0.07, floor_noise_m=0.0005, duration_s=16.0)
    assert est.wheel_offset_m == pytest.approx(0.07, abs=0.007)
    assert est.scale == pytest.approx(1.04, abs=0.003)
