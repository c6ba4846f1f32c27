"""The wheel's geometry and the absolute encoder's unwrapping (robotd/estimator/wheel.py)."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from robotd.estimator.wheel import COUNTS_PER_REV, ROBOT_WHEEL, WheelEncoder, WheelOdometer, shortest_step


def test_robot_wheel_is_the_ace128_on_58_mm():
    assert COUNTS_PER_REV == 128
    assert ROBOT_WHEEL.counts_per_rev == 128
    assert ROBOT_WHEEL.wheel_diameter_m == 0.058
    # π · 58 mm / 128 = 1.4235 mm of floor a count (the module docstring's "1.42 mm").
    assert ROBOT_WHEEL.metres_per_count == pytest.approx(1.42353e-3, rel=1e-5)


def test_metres_per_count_follows_the_encoder_and_the_wheel():
    assert WheelEncoder(1024, 0.1).metres_per_count == pytest.approx(math.pi * 0.1 / 1024, rel=1e-12)
    assert WheelEncoder(64, 0.058).metres_per_count == pytest.approx(2 * ROBOT_WHEEL.metres_per_count, rel=1e-12)


@pytest.mark.parametrize(
    ("step", "expected"),
    [
        (0, 0),
        (1, 1),
        (-1, -1),
        (-127, 1),  # 127 → 0: forward over the wrap
        (127, -1),  # 0 → 127: backward over the wrap
        (63, 63),
        (-63, -63),
        (65, -63),  # more than half a turn forward is read as the short way back
        (-65, 63),
        (128, 0),
        (-64, -64),  # exactly half a turn: the convention is [-64, 64)
        (64, -64),
    ],
)
def test_shortest_step_takes_the_short_way_round(step, expected):
    assert shortest_step(step, 128) == expected


def test_shortest_step_on_arrays():
    steps = np.array([0, 1, -1, -127, 127, 200, -200])
    np.testing.assert_array_equal(shortest_step(steps, 128), [0, 1, -1, 1, -1, -56, 56])
    np.testing.assert_array_equal(shortest_step(np.array([9, -9, 5]), 10), [-1, 1, -5])


def test_odometer_starts_at_zero_wherever_the_wheel_stands():
    for start in (0, 5, 127):
        odo = WheelOdometer()
        assert odo.update(start) == 0
        assert odo.distance_m == 0.0


def test_odometer_counts_forward_over_the_wrap():
    odo = WheelOdometer()
    for p in (125, 126, 127, 0, 1, 2):
        odo.update(p)
    assert odo.count == 5
    assert odo.distance_m == pytest.approx(5 * ROBOT_WHEEL.metres_per_count)


def test_odometer_counts_backward_over_the_wrap():
    odo = WheelOdometer()
    for p in (2, 1, 0, 127, 126):
        odo.update(p)
    assert odo.count == -4
    assert odo.distance_m == pytest.approx(-4 * ROBOT_WHEEL.metres_per_count)


def test_odometer_over_several_turns_both_ways():
    odo = WheelOdometer()
    pos = 17
    odo.update(pos)
    for _ in range(300):  # 900 counts forward: seven turns and then some
        pos = (pos + 3) % 128
        odo.update(pos)
    assert odo.count == 900
    for _ in range(500):  # 1000 back
        pos = (pos - 2) % 128
        odo.update(pos)
    assert odo.count == -100
    assert odo.distance_m == pytest.approx(-100 * math.pi * 0.058 / 128)


def test_odometer_uses_its_encoders_resolution():
    wheel = WheelEncoder(counts_per_rev=16, wheel_diameter_m=0.1)
    odo = WheelOdometer(wheel)
    for p in (14, 15, 0, 1):  # over a 16-count wrap (with 128 counts, 15 → 0 would be 15 back)
        odo.update(p)
    assert odo.count == 3
    assert odo.distance_m == pytest.approx(3 * math.pi * 0.1 / 16)
    odo.update(9)  # 8 counts is half of 16: the short way is backward
    assert odo.count == 3 - 8


@settings(max_examples=200, deadline=None, derandomize=True)
@given(st.integers(0, 127), st.lists(st.integers(-63, 63), max_size=60))
def test_odometer_recovers_any_motion_slower_than_half_a_turn_per_sample(start, steps):
    odo = WheelOdometer()
    pos = start
    odo.update(pos)
    for s in steps:
        pos = (pos + s) % 128
        odo.update(pos)
    assert odo.count == sum(steps)
