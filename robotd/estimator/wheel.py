"""The wheel and its absolute encoder: the one home of their geometry.

The robot's rear wheel is 58 mm across and carries a Bourns ACE-128, 128 positions a turn: 1.42 mm of floor a
count. Everything that turns encoder positions into metres (recordings, the simulator, the daemon's health, the
estimator's fusion) takes a WheelEncoder from here.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

COUNTS_PER_REV = 128  # ACE-128
WHEEL_DIAMETER_M = 0.058


def shortest_step(step, counts_per_rev: int):
    """An absolute encoder's change of position taken the short way round (ints or arrays)."""
    return (step + counts_per_rev // 2) % counts_per_rev - counts_per_rev // 2


@dataclass(frozen=True)
class WheelEncoder:
    counts_per_rev: int = COUNTS_PER_REV
    wheel_diameter_m: float = WHEEL_DIAMETER_M

    @property
    def metres_per_count(self) -> float:
        return math.pi * self.wheel_diameter_m / self.counts_per_rev


ROBOT_WHEEL = WheelEncoder()  # the ACE-128 on the 58 mm rear wheel


class WheelOdometer:
    """Unwraps absolute positions into a signed count (the short way round) and metres travelled."""

    def __init__(self, wheel: WheelEncoder = ROBOT_WHEEL) -> None:
        self.cpr = wheel.counts_per_rev
        self.metres_per_count = wheel.metres_per_count
        self.count = 0
        self._last: int | None = None

    def update(self, position: int) -> int:
        if self._last is not None:
            self.count += shortest_step(position - self._last, self.cpr)
        self._last = position
        return self.count

    @property
    def distance_m(self) -> float:
        return self.count * self.metres_per_count
