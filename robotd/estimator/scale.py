"""The flow's scale λ, learnt from the wheel: how far the wheel rolled against how far the floor's flow says, on
straight, well-seen, slip-free stretches.

The flow's metres rest on the camera's height, which changes with load, tyres and a calibration a few per cent
off; the wheel's circumference does not. So the wheel's distance over each window of well-seen floor is a
measurement of λ times the flow's: Δwheel = λ·Δflow·(1 − y·κ), where κ is the path's curvature about the window
(the chain's turn per metre over it and CURVATURE_SIDE windows either side) and y how far the encoder's wheel
sits left of the centre line (a wheel off the centre rolls a shorter arc in a left turn and a longer one in a
right turn; y is learnt with λ, from a prior of zero ± WHEEL_Y_M, so turns of both signs teach it and a drive of
straights needs none). Least squares over every window, a sum:
over one unbroken stretch the encoder's 1.42 mm quantisation enters only at its two ends, so λ sharpens as
1/distance (a count over 0.3 m is 0.5 %, over 3 m 0.05 %). Old windows fade over `MEMORY_M` of floor, so a load
that changes on a long patrol is followed.

λ is *applied* (Odometry multiplies the flow's translation by it) as the mean of two hypotheses weighed by how
well each explains the measured λ: the camera is calibrated (λ = 1 exactly: what disagreement there is comes from
the measurement and from the wheel's own diameter, a fraction of a per cent off with tyre pressure and wear,
`WHEEL_SIGMA`), or it is not (λ anywhere within ±`MISCALIBRATED_SIGMA`, a priori `MISCALIBRATED_PRIOR` likely).
It is applied only once measured to ±MEASURED_SIGMA (a circle cannot tell λ from y: nothing is applied there),
and changed only while y is where a rear wheel can be (WHEEL_Y_MAX_M: a fit that is not holds λ where it was).
The fusion predicts the wheel from the flow times the applied λ: the y it takes (`wheel_offset_at`) is the fit's y
given that λ, which a circle knows well where it knows neither alone.
A calibrated camera and a wheel within its tolerance keep the applied λ within a few hundredths of a per cent of
one, so the fused estimate stays the flow's where the floor is seen; a camera height a few per cent off is caught
within the first decimetres, and the path driven so far is rescaled with it (Odometry).
"""

from __future__ import annotations

import itertools
import math
from collections import deque
from typing import NamedTuple

COMMIT_DELAY_NS = 200_000_000  # longer than the slip window (robotd/estimator/params.py) and then some
WINDOW_M = 0.05  # of floor per ratio term; contiguous windows telescope, so their length is not the noise
# A window's curvature κ is the heading's change over CURVATURE_SIDE windows either side of it, not over the window
# itself: over one window, Δθ/Δflow carries that window's own error in Δflow (each frame's fit between keyframes is
# ~1 mm off, more than the wheel's quantisation), and least squares then "learnt" that the wheel rolls as the
# heading turns — true on a circle, where Δθ = κ·distance exactly — and read λ 2–7 % off with y centimetres off,
# or, through a cut at 2.5 m⁻¹, kept exactly the windows whose Δflow came out long (the 0.4 m circle sits there).
# The wider span's ends are other frames than the window's, and centred it does not lag a turning steering. On a
# drive of constant curvature κ·Δf is then Δf times a constant: λ and y cannot be told apart, λ's σ says so, and
# what is applied stays at one. But where the curvature jumps (a square's corners, sharp in and out) the span
# smears a corner's turn onto the straights beside it, which read as turning with a wheel that rolls as on a
# straight: y came out 7.8 cm for 7 and λ 1.8 % low. So where the windows of the span disagree by more than
# TRANSITION_CURVATURE, a window takes its own Δθ/Δflow.
CURVATURE_SIDE = 2
# Tight turns count for less (a real tyre scrubs, and y's error enters as κ·y): a window's noise grows smoothly as
# √(1 + (κ/TURN_CURVATURE)²); only what no car-like chassis can drive is left out. Measured on a 0.4 m circle
# (κ 2.5) with the wheel 7 cm out: the windows' ratio scatters 2.2 %, against 1 % on a straight; at 2.5 m⁻¹ here
# the fit was twice too sure and applied a λ 5 % off for a moment.
TURN_CURVATURE = 1.0  # 1/m
TRANSITION_CURVATURE = 1.0  # 1/m
MAX_CURVATURE = 8.0  # 1/m: a 0.125 m radius, turning on the spot: the flow or the wheel has gone wrong
WHEEL_Y_M = 0.05  # prior σ of the encoder wheel's offset from the centre line: a rear wheel is ±0.07 m (track 0.14)
BOUNDS = (0.85, 1.18)  # ±15 % or so of camera height: beyond that, recalibrate (robotd calibrate)
WHEEL_SIGMA = 0.005  # the wheel's diameter against the nominal (tyres): what a calibrated camera may disagree by
MISCALIBRATED_SIGMA = 0.05  # how far off a miscalibrated camera's scale may be…
MISCALIBRATED_PRIOR = 0.2  # …and how likely it is that it is, before the wheel has said anything
# λ is applied once measured to better than this (a little over a third of the miscalibration's spread: at half
# it, 0.025, the first turns of a fast S with the wheel 7 cm off applied λ 1-3 % off, the fit surer than right)…
MEASURED_SIGMA = 0.018
WHEEL_Y_MAX_M = 0.07  # …and while the fit puts the wheel no further off the centre line than a rear wheel can be
MEMORY_M = 20.0  # old stretches fade over this much floor
# The flow's distance over one window against the wheel's, beyond the encoder's quantisation: 1 % (the chassis'
# bounce moves the camera's height, and so the flow's scale, by ±1 %; the fit's own noise).
WINDOW_NOISE = 0.01
NOISE_PRIOR_WINDOWS = 5.0  # how many windows' worth the nominal noise weighs against the measured scatter
# At each end of an unbroken stretch: the encoder's quantisation (a count/√12) and the camera's pitch, which moves
# the view by height × Δpitch (1.5 mm for 0.4° at 0.2 m) and comes back when the pitch does.
END_NOISE_M = 0.0015


class _Bound(NamedTuple):
    """Where a window ended (or a stretch's first began): the boundaries that windows' curvature spans."""

    n: int  # counts every boundary ever
    stretch: int
    floor_m: float
    heading: float


class _Window(NamedTuple):
    """A window closed and waiting to be committed (COMMIT_DELAY_NS, and its CURVATURE_SIDE successors)."""

    t_ns: int
    wheel_m: float  # |Δwheel|
    floor_m: float  # |Δflow|
    fresh: bool  # the first of a stretch
    stretch: int
    end: int  # _Bound.n where it ends
    own_kappa: float  # Δθ/Δflow over the window alone (signed Δflow: the curvature of the path, either way)


class FloorTrack:
    """The flow's distance (and heading) at recent frames, read at any time between them: the wheel's samples are
    some milliseconds older than the frame they come with."""

    def __init__(self, size: int = 64) -> None:
        self._points: deque[tuple[int, float, float]] = deque(maxlen=size)

    def add(self, t_ns: int, distance_m: float, heading: float = 0.0) -> None:
        self._points.append((t_ns, distance_m, heading))

    def clear(self) -> None:
        self._points.clear()

    def at(self, t_ns: int) -> tuple[float, float] | None:
        """(distance, heading) at t_ns, linearly between the frames around it; None outside the track."""
        pts = self._points
        if len(pts) < 2 or not pts[0][0] <= t_ns <= pts[-1][0]:
            return None
        i = len(pts) - 1
        while pts[i - 1][0] > t_ns:  # from the newest: the time asked for is a few frames back
            i -= 1
        (t0, d0, h0), (t1, d1, h1) = pts[i - 1], pts[i]
        u = (t_ns - t0) / (t1 - t0) if t1 > t0 else 1.0
        return d0 + (d1 - d0) * u, h0 + (h1 - h0) * u


class ScaleEstimator:
    def __init__(self, count_m: float = 0.00142) -> None:
        self.count_m = count_m
        self.windows = 0
        self.applied = 1.0  # what the flow's translation is multiplied by
        self.miscalibrated = MISCALIBRATED_PRIOR  # the probability that the camera's scale is off
        self.view_sigma_m = 0.0  # how far the view is shifted now by the chassis' pitch (set by Odometry)
        self.applied_var = MISCALIBRATED_PRIOR * MISCALIBRATED_SIGMA**2  # of the true λ about `applied`
        # Normal equations of Δw = a·Δf + b·(κΔf), a = λ, b = −λ·y: Σ of the regressors' products and with Δw.
        self._ff = self._fk = self._kk = self._wf = self._wk = self._ww = self._n = 0.0
        self._floor_sum = 0.0
        self._var_sum = 0.0  # of the wheel sum: each unbroken stretch's two ends
        self._floor = FloorTrack()
        self._start: tuple[float, float, float] | None = None  # (wheel, floor, heading) where the window began
        # Window ends (and a stretch's first start): (number, stretch, floor, heading), for the windows' curvature.
        self._bounds: deque[_Bound] = deque()
        self._n_bounds = 0
        self._stretch = 0
        self._fit = (1.0, 0.0)
        # Windows wait this long before they count: a slip is detected within the slip window, perhaps after a
        # window that holds its start was closed. And until the CURVATURE_SIDE windows after them have closed.
        self._pending: deque[_Window] = deque()
        self._fit_var = math.inf
        self._offset_var = WHEEL_Y_M**2  # of b = −λ·y: its prior until turns teach it
        self._b_slope = 0.0  # b given a: b̂ − slope·(a − â)…
        self._b_given_a_var = WHEEL_Y_M**2  # …with this variance
        self._fresh_stretch = True

    @property
    def scale(self) -> float:
        """λ: the wheel's distance per metre of flow, as measured (1.0 before any window)."""
        return self._fit[0]

    @property
    def wheel_offset_m(self) -> float:
        """y: how far left of the centre line the encoder's wheel rolls, as learnt (0.0 before any turn)."""
        return -self._fit[1] / self._fit[0]

    @property
    def wheel_offset_sigma_m(self) -> float:
        """Standard error of `wheel_offset_m` (its prior, WHEEL_Y_M, before turns of both signs have taught it)."""
        return math.sqrt(self._offset_var) / abs(self._fit[0])

    @property
    def wheel_offset_plausible(self) -> bool:
        """Whether the fit puts the wheel where a rear wheel can be, within WHEEL_Y_MAX_M of the centre line: λ is
        acted on only then. Strictly, not to 2σ nor with a margin: early in a drive of one turn's sign the fit is
        surer than it is right (λ 3.5 % off came with y 10 ± 1.3 cm), and a cut at 8.5 cm let such fits through
        (tuning drives' mean worst error 0.144 → 0.148 %, 0.171 at 10 cm). A fit that scatters about a rear wheel's
        own 7 cm is then held about every other window: held, not dropped."""
        return abs(self.wheel_offset_m) < WHEEL_Y_MAX_M

    def wheel_offset_at(self, lam: float) -> tuple[float, float]:
        """(y, σ) for the fusion's blend, dead reckoning and slip check, which predict the wheel from the flow times
        lam (the λ the odometry applies: `applied`, or 1 with the online scale off): so y given λ = lam, from the
        fit's joint distribution of the two. On a circle the fit knows λ·(1 − y·κ) well and each alone badly; y
        alone, beside a λ not applied, would be as far off as λ (5 cm for 5 %). Where even that puts the wheel
        further out than a rear wheel can be (WHEEL_Y_MAX_M, to 2σ), it is unknown: 0 ± WHEEL_Y_MAX_M."""
        y = -(self._fit[1] - self._b_slope * (lam - self._fit[0])) / lam
        sigma = math.sqrt(self._b_given_a_var) / lam
        return (y, sigma) if abs(y) - 2.0 * sigma < WHEEL_Y_MAX_M else (0.0, WHEEL_Y_MAX_M)

    @property
    def sigma(self) -> float:
        """Standard error of `scale` (inf before any window): the windows' noise through the fit, and the
        quantisation at each unbroken stretch's two ends."""
        if self._floor_sum <= 0:
            return math.inf
        return math.sqrt(self._fit_var + self._var_sum / self._floor_sum**2)

    def floor_seen(self, t_ns: int, floor_path_m: float, heading: float = 0.0) -> None:
        """The flow's distance along the path and its heading (unwrapped) at a frame."""
        self._floor.add(t_ns, floor_path_m, heading)

    def interrupt(self) -> None:
        """A dropout, a stretch not to use: the window starts again once the stretch is good."""
        self._start = None
        self._stretch += 1
        self._floor.clear()
        self._fresh_stretch = True

    def distrust(self) -> None:
        """A slip: the windows not yet committed may hold its start, before it was detected; they are dropped."""
        self._pending.clear()
        self.interrupt()

    def wheel_seen(self, t_ns: int, wheel_m: float) -> bool:
        """The wheel's reading at its own time; True when it closed a window (and may have changed `applied`)."""
        at = self._floor.at(t_ns)
        if at is None:
            return False
        floor, heading = at
        if self._start is None:
            self._start = (wheel_m, floor, heading)
            self._add_bound(floor, heading)
            return False
        dw, df = wheel_m - self._start[0], floor - self._start[1]
        if abs(df) < WINDOW_M:
            return False
        kappa = (heading - self._start[2]) / df  # the window's own: to throw out what no chassis drives
        self._start = (wheel_m, floor, heading)
        self._add_bound(floor, heading)
        # In a turn a wheel off the centre line rolls (1 − y·κ) times the centre's: up to a third more or less in a
        # 0.2 m radius with the wheel 7 cm out, beyond BOUNDS; what no scale and no rear wheel explain is rejected.
        turn = WHEEL_Y_MAX_M * abs(kappa)
        in_bounds = BOUNDS[0] * (1.0 - turn) <= dw / df <= BOUNDS[1] * (1.0 + turn)
        if dw * df <= 0 or not in_bounds or abs(kappa) > MAX_CURVATURE:
            self._fresh_stretch = True  # not a scale error: a slip the detector missed, or a stretch gone wrong
        else:
            self._pending.append(_Window(t_ns, abs(dw), abs(df), self._fresh_stretch, self._stretch,
                                         self._n_bounds - 1, kappa))  # fmt: skip
            self._fresh_stretch = False
        changed = False
        while self._pending and self._pending[0].t_ns <= t_ns - COMMIT_DELAY_NS:
            win = self._pending[0]
            if win.stretch == self._stretch and self._n_bounds - 1 < win.end + CURVATURE_SIDE:
                break  # the windows after it are still to come
            self._pending.popleft()
            self._commit(win.wheel_m, win.floor_m, self._curvature(win), win.fresh)
            changed = True
        return changed

    def _add_bound(self, floor: float, heading: float) -> None:
        bounds = self._bounds
        bounds.append(_Bound(self._n_bounds, self._stretch, floor, heading))
        self._n_bounds += 1
        # Kept back to the earliest boundary a waiting window's span may reach (however many windows were
        # rejected since), and a span's worth when none waits.
        oldest = self._pending[0].end - 1 - CURVATURE_SIDE if self._pending else self._n_bounds - 2 - 2 * CURVATURE_SIDE
        while bounds and bounds[0].n < oldest:
            bounds.popleft()

    def _curvature(self, win: _Window) -> float:
        """κ over the window and up to CURVATURE_SIDE windows either side, within its stretch; the window's own
        where the span has no other windows, or reverses (a K-turn: the floor distance goes back and forth, and
        the span's κ means nothing)."""
        first, last = win.end - 1 - CURVATURE_SIDE, win.end + CURVATURE_SIDE
        around = [b for b in self._bounds if b.stretch == win.stretch and first <= b.n <= last]
        if len(around) < 3:
            return win.own_kappa
        f = [b.floor_m for b in around]
        net = f[-1] - f[0]
        travelled = sum(abs(b - a) for a, b in itertools.pairwise(f))
        if abs(net) <= 0.9 * travelled:
            return win.own_kappa
        each = [(b.heading - a.heading) / (b.floor_m - a.floor_m) for a, b in itertools.pairwise(around)
                if b.floor_m != a.floor_m]  # fmt: skip
        if max(each) - min(each) > TRANSITION_CURVATURE:
            return win.own_kappa
        kappa = (around[-1].heading - around[0].heading) / net
        return kappa if abs(kappa) <= MAX_CURVATURE else win.own_kappa

    def _commit(self, w: float, f: float, kappa: float, fresh: bool) -> None:
        if fresh:  # a new stretch brings its own end's quantisation
            self._var_sum += 2.0 * (self.count_m**2 / 12.0 + END_NOISE_M**2)
        fade = math.exp(-f / MEMORY_M)
        k = f * kappa
        weight = 1.0 / ((WINDOW_NOISE * f) ** 2 * (1.0 + (kappa / TURN_CURVATURE) ** 2))
        self._ff = self._ff * fade + weight * f * f
        self._fk = self._fk * fade + weight * f * k
        self._kk = self._kk * fade + weight * k * k
        self._wf = self._wf * fade + weight * w * f
        self._wk = self._wk * fade + weight * w * k
        self._ww = self._ww * fade + weight * w * w
        self._n = self._n * fade + 1.0
        self._floor_sum = self._floor_sum * fade + f
        self._var_sum *= fade * fade
        self._solve()
        self.windows += 1
        self._decide()

    def _solve(self) -> None:
        # Weighted least squares, with the prior on b (zero, σ = WHEEL_Y_M) as a pseudo-observation.
        kk = self._kk + 1.0 / WHEEL_Y_M**2
        det = self._ff * kk - self._fk * self._fk
        if det <= 0:
            return
        a = (self._wf * kk - self._wk * self._fk) / det
        b = (self._ff * self._wk - self._fk * self._wf) / det
        self._fit = (a, b)
        # The windows' scatter about the fit, against the nominal WINDOW_NOISE, with NOISE_PRIOR_WINDOWS windows'
        # worth of belief in the nominal: a fast or blurred drive's windows disagree more, and λ is then
        # surer of less.
        ssr = (self._ww - 2 * a * self._wf - 2 * b * self._wk + a * a * self._ff + 2 * a * b * self._fk
               + b * b * self._kk)  # fmt: skip
        noise = (max(ssr, 0.0) + NOISE_PRIOR_WINDOWS) / (max(self._n - 2.0, 0.0) + NOISE_PRIOR_WINDOWS)
        self._fit_var = max(noise, 1.0) * kk / det
        self._offset_var = max(noise, 1.0) * self._ff / det
        self._b_slope = self._fk / kk
        self._b_given_a_var = max(noise, 1.0) / kk

    def _decide(self) -> None:
        off = self.scale - 1.0
        # The disagreement's variance if the camera is calibrated: the measurement's, the wheel's own, and the view
        # shifted now by the chassis' pitch (it comes back when the pitch does, but until then the stretch's
        # end is off by it)…
        near = self.sigma**2 + WHEEL_SIGMA**2 + (self.view_sigma_m / self._floor_sum) ** 2
        far = near + MISCALIBRATED_SIGMA**2  # …and if it is not
        # Likelihood ratio of the two, times the prior odds; exp() kept in range.
        log_odds = 0.5 * (math.log(near / far) + off * off * (1.0 / near - 1.0 / far))
        odds = MISCALIBRATED_PRIOR / (1.0 - MISCALIBRATED_PRIOR) * math.exp(min(log_odds, 50.0))
        self.miscalibrated = odds / (1.0 + odds)
        gain = MISCALIBRATED_SIGMA**2 / far  # the posterior mean of λ if miscalibrated
        # Applied only once λ is measured to MEASURED_SIGMA: before that (the first decimetres, or turns that make λ
        # and y inseparable: a circle, two turns alike, σ 0.1) the mixture's mean would move λ by its prior's share
        # alone, p·gain·off (0.4 % on two turns with λ̂ 10 % off), and the flow's own scale stands. A fit that puts
        # the wheel where no rear wheel is is not one to act on: λ stays as it was (its variance is the mixture's
        # about it, as below).
        measured = self.sigma < MEASURED_SIGMA
        if not measured or self.wheel_offset_plausible:
            weight = self.miscalibrated if measured else 0.0
            step = weight * gain * off
            # Below 0.01 % a scale is not worth applying: the fused pose then stays the flow's bit for bit.
            self.applied = 1.0 if abs(step) < 1e-4 else min(BOUNDS[1], max(BOUNDS[0], 1.0 + step))
        # The mixture's variance about what is applied: the calibrated camera's λ is one, the other's is the
        # measured λ pulled towards one by its prior.
        m1 = 1.0 + gain * off
        p1 = self.miscalibrated
        self.applied_var = p1 * (gain * near + (m1 - self.applied) ** 2) + (1.0 - p1) * (1.0 - self.applied) ** 2
