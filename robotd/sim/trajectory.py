"""Chassis-like drives: the rear-axle centre moves along its heading (automobile type, no turning on the spot).

A drive is a list of legs. Each leg covers a signed arc length (negative: reversing) with a trapezoidal speed
profile (accelerate, cruise, brake to a stop) and a curvature that is piecewise linear in arc length, so a
steering change takes distance, as on a real car. The drive is integrated once on a fine time grid and then
interpolated at any time the renderer or encoder asks for.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

DT_S = 0.5e-3  # integration step; at 0.3 m/s that is 0.15 mm, far below a pixel


@dataclass(frozen=True)
class Leg:
    length_m: float  # signed arc length of the rear-axle centre
    speed_mps: float = 0.3
    accel_mps2: float = 0.5
    # (s, curvature) breakpoints over 0 … |length|; curvature in 1/m, positive turns left when driving forward.
    curvature: tuple[tuple[float, float], ...] = ((0.0, 0.0),)
    pause_s: float = 0.3  # standing still after the leg


def _speed_profile(length: float, vmax: float, accel: float) -> tuple[np.ndarray, np.ndarray]:
    """Times and distances (≥ 0) of a trapezoidal move over `length` metres, sampled every DT_S."""
    if length * accel < vmax * vmax:  # triangle: never reaches vmax
        vmax = math.sqrt(length * accel)
    t_acc = vmax / accel
    d_acc = 0.5 * vmax * t_acc
    t_cruise = (length - 2 * d_acc) / vmax
    total = 2 * t_acc + t_cruise
    t = np.arange(0.0, total + DT_S, DT_S)
    t[-1] = min(t[-1], total)
    s = np.where(
        t < t_acc,
        0.5 * accel * t**2,
        np.where(
            t < t_acc + t_cruise,
            d_acc + vmax * (t - t_acc),
            length - 0.5 * accel * np.clip(total - t, 0.0, None) ** 2,
        ),
    )
    return t, np.clip(s, 0.0, length)


@dataclass
class Drive:
    """A drive integrated on a fine grid: time, pose of the rear-axle centre, signed distance travelled."""

    name: str
    t_s: np.ndarray
    x: np.ndarray
    y: np.ndarray
    yaw: np.ndarray  # unwrapped
    s: np.ndarray  # signed cumulative arc length (odometer)
    meta: dict = field(default_factory=dict)

    @classmethod
    def from_legs(cls, name: str, legs: list[Leg], start_pause_s: float = 0.3) -> Drive:
        ts, ss, kappas = [np.arange(0.0, start_pause_s, DT_S)], [], []
        ss.append(np.zeros_like(ts[0]))
        kappas.append(np.zeros_like(ts[0]))
        t0, s0 = start_pause_s, 0.0
        for leg in legs:
            if leg.length_m == 0.0:  # a pause alone: standing still for pause_s
                tp = np.arange(0.0, leg.pause_s, DT_S)
                ts.append(t0 + tp)
                ss.append(np.full_like(tp, s0))
                kappas.append(np.zeros_like(tp))
                t0 += leg.pause_s
                continue
            t, d = _speed_profile(abs(leg.length_m), leg.speed_mps, leg.accel_mps2)
            bs, bk = zip(*leg.curvature, strict=True)
            kappa = np.interp(d, bs, bk)
            sign = 1.0 if leg.length_m >= 0 else -1.0
            ts.append(t0 + t)
            ss.append(s0 + sign * d)
            kappas.append(kappa)
            t0 += t[-1] + DT_S
            s0 += leg.length_m
            if leg.pause_s > 0:
                tp = np.arange(0.0, leg.pause_s, DT_S)
                ts.append(t0 + tp)
                ss.append(np.full_like(tp, s0))
                kappas.append(np.zeros_like(tp))
                t0 += leg.pause_s
        t = np.concatenate(ts)
        s = np.concatenate(ss)
        kappa = np.concatenate(kappas)
        ds = np.diff(s, prepend=s[0])
        # Heading changes by curvature × signed distance; position by the midpoint heading of each step.
        yaw = np.cumsum(kappa * ds)
        mid = yaw - 0.5 * kappa * ds
        x = np.cumsum(ds * np.cos(mid))
        y = np.cumsum(ds * np.sin(mid))
        return cls(name, t, x, y, yaw, s)

    @property
    def duration_s(self) -> float:
        return float(self.t_s[-1])

    def pose(self, t: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(x, y, yaw) at times t (any shape), by linear interpolation of the fine grid."""
        return np.interp(t, self.t_s, self.x), np.interp(t, self.t_s, self.y), np.interp(t, self.t_s, self.yaw)

    def distance(self, t: np.ndarray) -> np.ndarray:
        return np.interp(t, self.t_s, self.s)

    def speed(self, t: np.ndarray) -> np.ndarray:
        return np.interp(t, self.t_s[1:], np.diff(self.s) / np.diff(self.t_s))

    def acceleration(self, t: np.ndarray) -> np.ndarray:
        """Signed acceleration along the heading, m/s²."""
        v = np.diff(self.s) / np.diff(self.t_s)
        return np.interp(t, self.t_s[1:-1], np.diff(v) / np.diff(self.t_s[1:]))

    def yaw_rate(self, t: np.ndarray) -> np.ndarray:
        """The heading's rate of change, rad/s (what an ideal gyro about the vertical reads)."""
        return np.interp(t, self.t_s[1:], np.diff(self.yaw) / np.diff(self.t_s))

    def path_length(self) -> float:
        return float(np.sum(np.abs(np.diff(self.s))))


def _turn(radius: float, angle: float, ramp: float = 0.05) -> tuple[float, tuple[tuple[float, float], ...]]:
    """Length and curvature breakpoints of a turn with linear steering ramps at both ends."""
    k = math.copysign(1.0 / radius, angle)
    # Area under the trapezoid must equal the turn angle: k * (length - ramp) = angle.
    length = abs(angle) / abs(k) + ramp
    return length, ((0.0, 0.0), (ramp, k), (length - ramp, k), (length, 0.0))


def _square(side: float = 1.0, radius: float = 0.3, speed: float = 0.25) -> list[Leg]:
    straight = side - 2 * radius
    turn_len, turn_k = _turn(radius, math.pi / 2)
    bps: list[tuple[float, float]] = []
    s = 0.0
    for _ in range(4):
        bps.append((s, 0.0))
        s += straight
        bps.append((s, 0.0))
        bps.extend((s + bs, bk) for bs, bk in turn_k[1:])
        s += turn_len
    return [Leg(s, speed_mps=speed, curvature=tuple(bps))]


def _s_curve(length: float = 3.0, radius: float = 0.6, period: float = 1.5, speed: float = 0.25) -> list[Leg]:
    s = np.linspace(0.0, length, 121)
    k = np.sin(2 * math.pi * s / period) / radius
    return [Leg(length, speed_mps=speed, curvature=tuple(zip(s.tolist(), k.tolist(), strict=True)))]


def _circle(radius: float = 0.4, speed: float = 0.2) -> list[Leg]:
    ramp = 0.05
    length = 2 * math.pi * radius + ramp  # a full turn of heading, steering ramps included
    k = 1.0 / radius
    return [Leg(length, speed_mps=speed, curvature=((0.0, 0.0), (ramp, k), (length - ramp, k), (length, 0.0)))]


def _two_turns(radius: float = 0.35, speed: float = 0.3, still_s: float = 2.0) -> list[Leg]:
    """Standing still, then two full turns, then still again: what `robotd calibrate --imu` needs (the gyro's bias
    from the standstills, its scale from 4π of heading against the flow's)."""
    ramp = 0.05
    length = 4 * math.pi * radius + ramp
    k = 1.0 / radius
    turns = Leg(length, speed_mps=speed, curvature=((0.0, 0.0), (ramp, k), (length - ramp, k), (length, 0.0)),
                pause_s=still_s)  # fmt: skip
    return [Leg(0.0, pause_s=still_s), turns]


SCENARIOS: dict[str, Callable[[], list[Leg]]] = {
    "straight-1m": lambda: [Leg(1.0)],
    "straight-3m": lambda: [Leg(3.0)],
    "straight-5m": lambda: [Leg(5.0)],
    "there-and-back": lambda: [Leg(2.5, pause_s=0.5), Leg(-2.5)],
    "circle": _circle,
    "s-curve": _s_curve,
    "square": _square,
    "patrol": lambda: _square() * 4,  # four laps of the square, about a minute: for soak and daemon benchmarks
    # Three laps of a 1.5 m square, 17.1 m in 75 s: a long drive for heading drift (15 m+).
    "patrol-17m": lambda: _square(side=1.5) * 3,
    "two-turns": _two_turns,  # 2 s still, two full left turns (0.35 m radius, 4.4 m), 2 s still: gyro calibration
}


def make_drive(scenario: str, *, speed_scale: float = 1.0) -> Drive:
    try:
        legs = SCENARIOS[scenario]()
    except KeyError:
        raise ValueError(f"unknown scenario {scenario!r}; choose from {', '.join(SCENARIOS)}") from None
    if speed_scale != 1.0:
        legs = [
            Leg(g.length_m, g.speed_mps * speed_scale, g.accel_mps2 * speed_scale, g.curvature, g.pause_s) for g in legs
        ]
    return Drive.from_legs(scenario, legs)
