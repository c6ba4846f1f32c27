"""The IR illuminator: 15 × 1 W 850 nm LEDs behind a MOSFET on a PWM pin, driven through gpiozero's PWMLED.

A closed loop holds the floor's mean grey level inside a band by changing the duty (the exposure is fixed,
so the LEDs are the only brightness control), never above a duty ceiling that keeps the LEDs cool. The LED is
switched off when the illuminator is created — before anything else, so a daemon killed with SIGKILL leaves
it on only until the next start — and whenever it is closed.
"""

from __future__ import annotations

import math
from typing import Protocol, runtime_checkable

# A banding worth a warning: rows brighter and darker than each other by this share, peak to peak.
PWM_BANDING_WARN = 0.05
MIN_DUTY = 0.02  # the loop's floor: a bright floor drives it down here


def pwm_banding(exposure_s: float, frequency_hz: float, duty: float = 0.5) -> float:
    """How much brighter the brightest row is than the darkest, relative to their mean, when an exposure of
    exposure_s integrates LEDs switched at frequency_hz with this duty: each row of a rolling shutter starts its
    exposure at another phase of the PWM, and an exposure that is not a whole number of periods catches more or
    less on-time by that phase (1500 µs of 1 kHz at duty 0.5: 67 %; 2000 µs: none). Moving stripes a PWM period of
    rows apart, which the flow can take for texture."""
    period = 1.0 / frequency_hz
    whole, rest = divmod(exposure_s, period)
    on = duty * period

    def caught(phase: float) -> float:  # on-time in [phase, phase + rest) of one period's on-interval [0, on)
        a, b = phase, phase + rest
        return max(0.0, min(b, on) - a) + max(0.0, min(b, period + on) - max(a, period))

    phases = [period * k / 256 for k in range(256)]
    times = [whole * on + caught(ph) for ph in phases]
    mean = sum(times) / len(times)
    return (max(times) - min(times)) / mean if mean > 0 else math.inf


def worst_pwm_banding(exposure_s: float, frequency_hz: float, max_duty: float) -> tuple[float, float]:
    """(pwm_banding, duty) at the duty in the loop's range [MIN_DUTY, max_duty] where it is worst. The dimmer the
    LED, the larger the share of its on-time a row's partial period catches or misses: an exposure a twentieth of
    a period off whole bands 5 % at duty 0.5 and 40 % at 0.05, so the duty a bright floor asks matters."""
    duties = sorted(d for d in {MIN_DUTY, 0.05, 0.1, 0.2, 0.3, 0.5, 0.7, max_duty} if d <= max_duty)
    return max((pwm_banding(exposure_s, frequency_hz, d), d) for d in duties)


@runtime_checkable
class Illuminator(Protocol):
    """What the daemon needs of the light: a duty in 0…1, on/off, one loop step per frame level, close()."""

    closed: bool

    @property
    def duty(self) -> float: ...

    def on(self) -> None: ...

    def off(self) -> None: ...

    def update(self, grey_level: float) -> float: ...

    def close(self) -> None: ...


class PwmIlluminator:
    """The LEDs on a PWM GPIO through gpiozero; pass gpiozero's MockFactory(pin_class=MockPWMPin) as pin_factory
    for the fake (off a Pi, and in tests)."""

    def __init__(
        self,
        pin: int | str,
        *,
        band: tuple[float, float] = (100.0, 140.0),
        max_duty: float = 0.8,
        start_duty: float = 0.5,
        gain_per_level: float = 0.004,
        frequency_hz: float = 1000.0,
        pin_factory=None,
    ) -> None:
        from gpiozero import PWMLED

        self.band = band
        self.max_duty = max_duty
        self.start_duty = min(start_duty, max_duty)
        self.gain = gain_per_level
        self._led = PWMLED(pin, frequency=frequency_hz, initial_value=0.0, pin_factory=pin_factory)
        self._lit = False
        self.closed = False

    @property
    def duty(self) -> float:
        return 0.0 if self.closed else float(self._led.value)

    def on(self) -> None:
        self._lit = True
        self._led.value = self.start_duty

    def off(self) -> None:
        # Off stays off: frames still in flight at shutdown must not step the loop back up from duty 0.
        self._lit = False
        if not self.closed:
            self._led.value = 0.0

    def update(self, grey_level: float) -> float:
        """One step of the loop from a frame's mean grey level; returns the new duty."""
        lo, hi = self.band
        if self.closed or not self._lit:
            return float(self._led.value) if not self.closed else 0.0
        target = 0.5 * (lo + hi)
        if grey_level < lo or grey_level > hi:
            # Proportional to how far the level is from the middle of the band; brightness is about linear
            # in duty, so scaling the step by the duty keeps the loop's speed the same at any level.
            duty = self._led.value * (1.0 + self.gain * (target - grey_level)) if self._led.value > 0 else 0.05
            self._led.value = min(self.max_duty, max(MIN_DUTY, duty))
        return float(self._led.value)

    def close(self) -> None:
        if self.closed:
            return
        try:
            self._led.value = 0.0
        finally:
            self._led.close()
            self.closed = True

    def __enter__(self) -> PwmIlluminator:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
