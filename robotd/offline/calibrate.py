"""`robotd calibrate`: camera height and mount yaw, the wheel's diameter and the gyro's bias and scale, from
drives recorded on the robot; each result with its uncertainty and a check that refuses nonsense.

Mount. The floor points the camera model produces scale with the camera height, so on a straight drive the
flow's path length is wrong by exactly the height's ratio; a mount yaw error turns the flow's direction of travel
away from the base frame's x axis by the same angle. Given the true length (`--distance`) or the wheel's
(`--encoder`), both follow, and a second pass with the corrected model refines them (pitch couples the two a
little). Uncertainty: with the encoder, the drive is cut into segments and the spread of the per-segment
estimates gives the standard error; with a known distance, the estimator's own end-point covariance and the
stated accuracy of the distance do.

Wheel. With `--distance` and an encoder.csv, the counts over the drive give the wheel's effective diameter:
distance × counts_per_rev / (π × counts), uncertain by a count at either end and by the distance's accuracy.

The encoder's latency. With an encoder.csv the mount's drive also tells how late the encoder's samples are
stamped (a serial microcontroller's, on arrival): the L whose moved windows of the wheel's distance agree best with
the flow's, which only the drive's start and stop tell (a window across a ramp reads L·Δv). On simulated 3 m
drives with every effect, 8 and -3 ms read 8.05-8.32 and -2.64…-2.96 ms (± 0.2), on time 0.33; with the chassis'
bounce its pitch in step with the ramps moves the view too, and 5 ms read 1.0-9.9 ms over eight drives
(docs/calibration.md).

Gyro (`--imu`). The bias is the mean yaw rate where the robot stands still (the wheel and the flow both still);
the scale is the gyro's turn, bias taken out, against the flow's change of heading over the turns (the
keyframe chain's rotation does not depend on the camera height). Measured ω = scale · ω_true + bias, as the
fusion's GyroCalibration models it, so the results are its starting point.

The check. Every result is judged before it may be written: enough frames with flow, the drive's segments
consistent with one another, enough standstill and turning for the gyro, and each value within a plausible range
of the configured one (PLAUSIBLE). The verdict and its reasons are in the result's "check"; write_results
refuses a result that fails it (CalibrationRejected, exit 65) unless forced.
"""

from __future__ import annotations

import functools
import itertools
import math
from collections.abc import Callable
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np

from robotd import recording
from robotd.errors import EXIT_DATAERR, RecordingError, RobotdError
from robotd.estimator.camera_model import CameraModel
from robotd.estimator.flow import KeyframeFlow, KeyframeParams

SEGMENTS = 8
MIN_FLOW_FRACTION = 0.8  # of the frames (of the turns' frames, for the gyro) must give a flow fit
# How far a result may be from the configured value and still be believed: beyond, it is a bad drive or a
# wrong reference far more often than a camera that moved this much.
PLAUSIBLE_HEIGHT_FRAC = 0.30
PLAUSIBLE_YAW_RAD = math.radians(10.0)
PLAUSIBLE_WHEEL_FRAC = 0.10
PLAUSIBLE_GYRO_SCALE_FRAC = 0.10
PLAUSIBLE_GYRO_BIAS_RPS = math.radians(5.0)
# The drive's segments must agree: the flow's length against the wheel's within this relative scatter, its
# direction within this angle (a straight drive).
MAX_SEGMENT_SCALE_SPREAD = 0.05
MAX_SEGMENT_ANGLE_SPREAD_RAD = math.radians(2.0)
MIN_WHEEL_COUNTS = 100  # 0.14 m of the stock wheel: less and the count's quantisation dominates
# Standstill: no wheel count and less than this flow within STILL_WINDOW_S either side of a frame.
STILL_WINDOW_S = 0.1
STILL_FLOW_M = 0.0005
STILL_MARGIN_S = 0.1  # trimmed off each end of a standstill (the chassis settling)
MIN_STILL_RUN_S = 0.3
MIN_STANDSTILL_S = 1.0
MIN_TURN_RAD = 2 * math.pi  # one full turn at least for the scale
# The flow's heading over full turns is good to this share beyond its own covariance: on the simulator's drives
# with every effect and the chassis' bounce (--rough) it was 0.01-0.31 % off over two turns.
FLOW_TURN_REL_SIGMA = 0.002
# The IMU's latency: the flow's turn over windows of LATENCY_WINDOW_S against the gyro's over the same windows moved
# by L, searched over ±LATENCY_SEARCH_S; beyond PLAUSIBLE_LATENCY_S it is a clock, not a filter or a link.
LATENCY_WINDOW_S = 0.1
LATENCY_SEARCH_S = 0.05
LATENCY_STEP_S = 0.0005
PLAUSIBLE_LATENCY_S = 0.03
# The encoder's latency: the wheel's distance over windows of this long against the flow's, moved by L. Longer
# than the gyro's: a window tells L·Δv against the wheel's quantisation (a count), so it gains with the speed's
# change across it, up to a ramp's length.
ENCODER_LATENCY_WINDOW_S = 0.3
# A measurement less sure than this is reported, not written: a latency several ms off costs more than none.
ENCODER_LATENCY_MAX_STD_S = 0.002
PLAUSIBLE_ENCODER_LATENCY_S = 0.03  # an FTDI adapter's 16 ms latency timer and the line, with margin


class CalibrationRejected(RobotdError):
    """A calibration's result failed its check and was not written (without --force)."""

    exit_code = EXIT_DATAERR


@dataclass
class Verdict:
    """The check of one calibration: each test's name and whether it passed, and why each failure failed."""

    checks: dict[str, bool] = field(default_factory=dict)
    reasons: list[str] = field(default_factory=list)

    def test(self, name: str, passed: bool, reason: str) -> bool:
        self.checks[name] = bool(passed)
        if not passed:
            self.reasons.append(reason)
        return bool(passed)

    @property
    def passed(self) -> bool:
        return all(self.checks.values())

    def as_json(self) -> dict:
        return {"passed": self.passed, "reasons": list(self.reasons), "checks": dict(self.checks)}


@dataclass(frozen=True)
class Configured:
    """The values a calibration is judged against (the config it would be written into, else the recording's)."""

    source: str
    height_m: float
    yaw_rad: float
    wheel_diameter_m: float | None
    gyro_scale: float = 1.0

    @classmethod
    def from_config(cls, path: Path) -> Configured:
        from robotd.config import load

        cfg = load(path)
        m = cfg.camera.calibration.mount
        return cls(str(path), m.height_m, m.yaw_rad, cfg.encoder.wheel_diameter_m, cfg.imu.gyro_scale)

    @classmethod
    def from_recording(cls, rec: recording.Recording) -> Configured:
        m = rec.camera.mount
        wheel = rec.encoder.info.wheel_diameter_m if rec.encoder is not None else None
        return cls("recording", m.height_m, m.yaw_rad, wheel)


@dataclass
class FlowTrack:
    """The flow alone over a recording: the pose at every frame, whether the frame gave a fit, the last cov."""

    xy: np.ndarray
    yaw: np.ndarray  # unwrapped
    valid: np.ndarray
    yaw_var: np.ndarray  # the estimator's own variance of yaw, growing along its chain
    cov: np.ndarray


def _flow_track(rec: recording.Recording, camera: CameraModel, params: KeyframeParams | None) -> FlowTrack:
    est = KeyframeFlow(camera, params)
    n = len(rec)
    xy, yaw, valid, yaw_var = np.empty((n, 2)), np.empty(n), np.zeros(n, bool), np.zeros(n)
    cov = np.zeros((3, 3))
    for i in range(n):
        s = est.step(np.array(rec.frames[i]), int(rec.t_ns[i]))
        xy[i], yaw[i], valid[i], yaw_var[i] = s.pose[:2], s.pose[2], s.valid, s.cov[2, 2]
        cov = s.cov
    return FlowTrack(xy, np.unwrap(yaw), valid, yaw_var, cov)


def _encoder_distance_at(rec: recording.Recording) -> np.ndarray:
    enc = rec.encoder
    if enc is None:
        raise RecordingError(f"{rec.path}: has no encoder.csv; use --distance instead of --encoder")
    return np.interp(rec.t_ns.astype(np.float64), enc.t_ns.astype(np.float64), enc.distance_m())


def _with(camera: CameraModel, height_m: float, yaw_rad: float) -> CameraModel:
    return replace(camera, mount=replace(camera.mount, height_m=height_m, yaw_rad=yaw_rad))


def _pct(x: float) -> str:
    return f"{100 * x:.1f} %"


# -- mount ------------------------------------------------------------------------------------------------------
def _mount(rec: recording.Recording, distance_m: float | None, distance_std_m: float, use_encoder: bool,
           params: KeyframeParams | None, ref: Configured, verdict: Verdict,
           own_track: Callable[[], FlowTrack]) -> dict:  # fmt: skip
    """own_track(): the flow with the recording's own calibration, the first pass (shared with the gyro's)."""
    cam0 = rec.camera
    height, yaw = cam0.mount.height_m, cam0.mount.yaw_rad
    wheel = _encoder_distance_at(rec) if use_encoder else None
    if wheel is not None:
        distance_m = float(wheel[-1] - wheel[0])
    if distance_m is None or distance_m <= 0.2:
        raise RecordingError(f"{rec.path}: a straight drive of at least 0.2 m is needed (got {distance_m} m)")
    for i in range(2):
        track = own_track() if i == 0 else _flow_track(rec, _with(cam0, height, yaw), params)
        d = track.xy[-1] - track.xy[0]
        flow_len = float(np.hypot(*d))
        if flow_len < 1e-3:
            raise RecordingError(f"{rec.path}: the flow saw no motion; is this a drive?")
        height *= distance_m / flow_len
        # The flow says the robot went off at this angle; it drove straight ahead, so the camera is turned.
        yaw -= math.atan2(d[1], d[0])
    xy = track.xy
    # Per-segment estimates: their directions must agree (a straight drive, a flow that held), and against the
    # wheel (when there is one: a ratio, so the wheel's own diameter does not matter) their lengths too.
    ref_wheel = wheel if wheel is not None else (_encoder_distance_at(rec) if rec.encoder is not None else None)
    cut = np.linspace(0, len(rec) - 1, SEGMENTS + 1).round().astype(int)
    ratios, angles = [], []
    for a, b in itertools.pairwise(cut):
        seg = xy[b] - xy[a]
        if np.hypot(*seg) <= 0.02:
            continue
        angles.append(math.atan2(seg[1], seg[0]))
        if ref_wheel is not None and ref_wheel[b] - ref_wheel[a] > 0.02:
            ratios.append((ref_wheel[b] - ref_wheel[a]) / np.hypot(*seg))
    if wheel is not None:
        n = len(ratios)
        height_std = height * float(np.std(ratios, ddof=1)) / math.sqrt(n) if n > 2 else float("nan")
        yaw_std = float(np.std(angles, ddof=1)) / math.sqrt(len(angles)) if len(angles) > 2 else float("nan")
    else:
        along = math.sqrt(max(track.cov[0, 0], 0.0))
        height_std = height * math.hypot(along, distance_std_m) / distance_m
        yaw_std = math.sqrt(max(track.cov[1, 1], 0.0)) / distance_m

    n, with_flow = len(rec), int(track.valid.sum())
    verdict.test("frames_with_flow", with_flow >= MIN_FLOW_FRACTION * n,
                 f"only {with_flow} of {n} frames gave a flow fit ({_pct(with_flow / n)}; at least "
                 f"{_pct(MIN_FLOW_FRACTION)} needed): drive over a floor the camera sees, lit")  # fmt: skip
    spread_angle = float(np.std(angles, ddof=1)) if len(angles) > 2 else float("inf")
    verdict.test("segments_straight", spread_angle <= MAX_SEGMENT_ANGLE_SPREAD_RAD,
                 f"the drive's segments' headings scatter by {math.degrees(spread_angle):.2f}° (s.d.; at most "
                 f"{math.degrees(MAX_SEGMENT_ANGLE_SPREAD_RAD):.0f}°): drive straight, over floor seen all the "
                 "way")  # fmt: skip
    spread_scale = None
    if ref_wheel is not None:
        spread_scale = float(np.std(ratios, ddof=1) / np.mean(ratios)) if len(ratios) > 2 else float("inf")
        verdict.test("segments_agree_with_wheel", spread_scale <= MAX_SEGMENT_SCALE_SPREAD,
                     f"the flow's length against the wheel's differs by {_pct(spread_scale)} from segment to "
                     f"segment (at most {_pct(MAX_SEGMENT_SCALE_SPREAD)}): the flow lost the floor, or the wheel "
                     "slipped")  # fmt: skip
    off = height / ref.height_m - 1.0
    verdict.test("height_plausible", abs(off) <= PLAUSIBLE_HEIGHT_FRAC,
                 f"camera height {height:.4f} m is {_pct(off)} from the configured {ref.height_m:.4f} m (more "
                 f"than ±{_pct(PLAUSIBLE_HEIGHT_FRAC)})")  # fmt: skip
    dyaw = math.remainder(yaw - ref.yaw_rad, 2 * math.pi)
    verdict.test(
        "mount_yaw_plausible",
        abs(dyaw) <= PLAUSIBLE_YAW_RAD,
        f"mount yaw {math.degrees(yaw):.2f}° is {math.degrees(dyaw):+.2f}° from the configured "
        f"{math.degrees(ref.yaw_rad):.2f}° (more than ±{math.degrees(PLAUSIBLE_YAW_RAD):.0f}°)",
    )
    result = {
        "reference": "encoder" if wheel is not None else "distance",
        "distance_m": round(distance_m, 4),
        "height_m": round(height, 5),
        "height_std_m": round(height_std, 5),
        "mount_yaw_rad": round(yaw, 5),
        "mount_yaw_std_rad": round(yaw_std, 5),
        "mount_yaw_deg": round(math.degrees(yaw), 3),
        "frames": n,
        "frames_with_flow": with_flow,
        "segment_angle_spread_deg": round(math.degrees(spread_angle), 3) if len(angles) > 2 else None,
        "segment_scale_spread": None if spread_scale is None or math.isinf(spread_scale) else round(spread_scale, 5),
        "was": {"height_m": cam0.mount.height_m, "mount_yaw_rad": cam0.mount.yaw_rad},
    }
    if rec.encoder is not None:
        # The flow with the recording's own height: a ratio to the wheel's is taken, so the height does not matter.
        result.update(_encoder_latency_result(*_encoder_latency(rec, own_track()), verdict))
    return result


def _encoder_latency_result(latency: float, latency_std: float, verdict: Verdict) -> dict:
    """The encoder's latency as the result reports it: `encoder_latency_s` the value `--write` sets (None where
    too few windows tell it, where it is further off than the search, or where it is too uncertain to be worth
    setting: ENCODER_LATENCY_MAX_STD_S), `encoder_latency_measured_s` and its std what was measured."""
    if not _lag_checked(verdict, "encoder_latency_plausible", latency, latency_std, PLAUSIBLE_ENCODER_LATENCY_S,
                        "the encoder's samples", "the wheel was read", "the encoder"):  # fmt: skip
        return {"encoder_latency_s": None, "encoder_latency_measured_s": None, "encoder_latency_std_s": None}
    sure = latency_std <= ENCODER_LATENCY_MAX_STD_S
    measured = round(latency, 5)
    return {"encoder_latency_s": measured if sure else None, "encoder_latency_measured_s": measured,
            "encoder_latency_std_s": round(latency_std, 5)}  # fmt: skip


# -- wheel ------------------------------------------------------------------------------------------------------
def _wheel(rec: recording.Recording, distance_m: float, distance_std_m: float, ref: Configured,
           verdict: Verdict) -> dict:  # fmt: skip
    enc = rec.encoder
    assert enc is not None
    counts = int(enc.unwrapped_counts()[-1])
    cpr = enc.info.counts_per_rev
    if counts <= 0:
        raise RecordingError(f"{rec.path}: the wheel encoder counted {counts} over the drive; is it a drive "
                             "forwards, with the encoder on a driven wheel?")  # fmt: skip
    diameter = distance_m * cpr / (math.pi * counts)
    # A count's quantisation at either end (±1 count over the drive) and the distance's stated accuracy.
    rel_std = math.hypot(1.0 / counts, distance_std_m / distance_m)
    verdict.test("wheel_counts", counts >= MIN_WHEEL_COUNTS,
                 f"the wheel counted only {counts} (at least {MIN_WHEEL_COUNTS}): drive further")  # fmt: skip
    was = ref.wheel_diameter_m or enc.info.wheel_diameter_m
    off = diameter / was - 1.0
    verdict.test("wheel_plausible", abs(off) <= PLAUSIBLE_WHEEL_FRAC,
                 f"wheel diameter {1000 * diameter:.2f} mm is {_pct(off)} from the configured {1000 * was:.2f} mm "
                 f"(more than ±{_pct(PLAUSIBLE_WHEEL_FRAC)}): is --distance the drive's length?")  # fmt: skip
    return {
        "wheel_diameter_m": round(diameter, 6),
        "wheel_diameter_std_m": round(diameter * rel_std, 6),
        "counts": counts,
        "counts_per_rev": cpr,
        "was": {"wheel_diameter_m": enc.info.wheel_diameter_m},
    }


# -- gyro -------------------------------------------------------------------------------------------------------
def _runs(mask: np.ndarray) -> list[tuple[int, int]]:
    """[start, end) index ranges where mask is True."""
    edges = np.flatnonzero(np.diff(np.concatenate([[0], mask.astype(np.int8), [0]])))
    return list(zip(edges[::2].tolist(), edges[1::2].tolist(), strict=True))


def _standstill(rec: recording.Recording, track: FlowTrack) -> np.ndarray:
    """Frames where the robot stood still: the flow moved less than STILL_FLOW_M and the wheel not a count within
    STILL_WINDOW_S either side (a frame without a flow fit is not known to be still)."""
    t = rec.t_ns.astype(np.float64) * 1e-9
    lo = np.searchsorted(t, t - STILL_WINDOW_S)
    hi = np.searchsorted(t, t + STILL_WINDOW_S, side="right") - 1
    path = np.concatenate([[0.0], np.cumsum(np.hypot(*np.diff(track.xy, axis=0).T))])
    turned = np.concatenate([[0.0], np.cumsum(np.abs(np.diff(track.yaw)))])
    still = (path[hi] - path[lo] < STILL_FLOW_M) & (turned[hi] - turned[lo] < STILL_FLOW_M / 0.2)
    invalid = np.concatenate([[0], np.cumsum(~track.valid)])
    still &= invalid[hi + 1] - invalid[lo] == 0
    if rec.encoder is not None:
        counts = np.interp(t, rec.encoder.t_ns.astype(np.float64) * 1e-9, rec.encoder.unwrapped_counts())
        still &= np.abs(np.round(counts[hi]) - np.round(counts[lo])) == 0
    return still


def _gyro(rec: recording.Recording, track: FlowTrack, ref: Configured, verdict: Verdict) -> dict:
    imu = rec.imu
    if imu is None:
        raise RecordingError(f"{rec.path}: has no imu.csv; record with the IMU on (imu.driver) for --imu")
    wz = imu.gyro @ imu.info.rotation()[2]  # the yaw rate about the base frame's z axis
    ti = imu.t_ns.astype(np.float64) * 1e-9
    t = rec.t_ns.astype(np.float64) * 1e-9
    # Standstills, trimmed at both ends, and the IMU samples inside them.
    in_still = np.zeros(len(ti), bool)
    runs = []
    for a, b in _runs(_standstill(rec, track)):
        t0, t1 = t[a] + STILL_MARGIN_S, t[b - 1] - STILL_MARGIN_S
        if t1 - t0 >= MIN_STILL_RUN_S:
            runs.append((a, b))
            in_still |= (ti >= t0) & (ti <= t1)
    still_s = sum(t[b - 1] - t[a] - 2 * STILL_MARGIN_S for a, b in runs)
    if not verdict.test("standstill", still_s >= MIN_STANDSTILL_S and in_still.sum() >= 10,
                        f"the robot stood still for {still_s:.1f} s (at least {MIN_STANDSTILL_S:.0f} s needed, wheel "
                        "and floor both still): record a standstill before (and after) the turns"):  # fmt: skip
        return {"gyro_bias_rps": None, "gyro_scale": None, "standstill_s": round(still_s, 2)}
    samples = wz[in_still]
    bias = float(samples.mean())
    # White noise over the samples; where there are several standstills, their scatter too (the bias walks).
    bias_std = float(samples.std(ddof=1)) / math.sqrt(len(samples))
    means = [float(wz[(ti >= t[a] + STILL_MARGIN_S) & (ti <= t[b - 1] - STILL_MARGIN_S)].mean()) for a, b in runs]
    if len(means) > 1:
        bias_std = max(bias_std, float(np.std(means, ddof=1)) / math.sqrt(len(means)))
    verdict.test("gyro_bias_plausible", abs(bias) <= PLAUSIBLE_GYRO_BIAS_RPS,
                 f"gyro bias {math.degrees(bias):.2f} °/s is more than {math.degrees(PLAUSIBLE_GYRO_BIAS_RPS):.0f} "
                 "°/s: was the robot moved, or is imu.mount wrong?")  # fmt: skip
    out: dict[str, Any] = {"gyro_bias_rps": round(bias, 7), "gyro_bias_std_rps": round(bias_std, 7),
                           "gyro_bias_dps": round(math.degrees(bias), 4),
                           "standstill_s": round(still_s, 2)}  # fmt: skip
    # The turns: from the end of the first standstill to the start of the last; with one standstill, between it
    # and the recording's far end.
    (first_a, first_b), (last_a, _) = runs[0], runs[-1]
    if len(runs) > 1:
        a, b = first_b - 1, last_a
    elif first_a < len(t) - first_b:  # standing still at the start
        a, b = first_b - 1, len(t) - 1
    else:
        a, b = 0, first_a
    flow_turn = float(track.yaw[b] - track.yaw[a])
    out["turned_rad"] = round(flow_turn, 4)
    with_flow = float(track.valid[a : b + 1].mean()) if b > a else 0.0
    verdict.test("turns", abs(flow_turn) >= MIN_TURN_RAD,
                 f"the flow saw {math.degrees(abs(flow_turn)):.0f}° of turning (at least "
                 f"{math.degrees(MIN_TURN_RAD):.0f}° needed): drive full circles between the standstills")  # fmt: skip
    verdict.test("turns_with_flow", with_flow >= MIN_FLOW_FRACTION,
                 f"only {_pct(with_flow)} of the turns' frames gave a flow fit (at least "
                 f"{_pct(MIN_FLOW_FRACTION)}): turn over a floor the camera sees")  # fmt: skip
    if abs(flow_turn) < 0.5:  # nothing to take a ratio of
        out.update(gyro_scale=None, gyro_scale_std=None)
        return out
    # ∫ω dt at each frame time: the gyro's turn between any two frames, bias taken out.
    integral = np.concatenate([[0.0], np.cumsum(0.5 * (wz[1:] + wz[:-1]) * np.diff(ti))])
    gyro_at = np.interp(t, ti, integral) - bias * (t - t[0])
    scale = float((gyro_at[b] - gyro_at[a]) / flow_turn)
    cut = np.linspace(a, b, SEGMENTS + 1).round().astype(int)
    g = np.array([gyro_at[j] - gyro_at[i] for i, j in itertools.pairwise(cut)])
    f = np.array([track.yaw[j] - track.yaw[i] for i, j in itertools.pairwise(cut)])
    resid = g - scale * f
    # Uncertainty: the scatter of the segments about the one scale, the flow's heading error over the turns (its
    # own covariance and the share it is off beyond it) and the bias' over their time.
    flow_sd = math.hypot(math.sqrt(max(float(track.yaw_var[b] - track.yaw_var[a]), 0.0)),
                         FLOW_TURN_REL_SIGMA * abs(flow_turn))  # fmt: skip
    scatter = math.sqrt(len(g) * float(resid @ resid) / (len(g) - 1))
    scale_std = math.sqrt(scatter**2 + (scale * flow_sd) ** 2 + (bias_std * (t[b] - t[a])) ** 2) / abs(flow_turn)
    off = scale / ref.gyro_scale - 1.0
    verdict.test("gyro_scale_plausible", abs(off) <= PLAUSIBLE_GYRO_SCALE_FRAC,
                 f"gyro scale {scale:.4f} is {_pct(off)} from the configured {ref.gyro_scale:.4f} (more than "
                 f"±{_pct(PLAUSIBLE_GYRO_SCALE_FRAC)}): is imu.mount right?")  # fmt: skip
    out.update(gyro_scale=round(scale, 6), gyro_scale_std=round(scale_std, 6))
    latency, latency_std = _latency(t, ti, integral, bias, scale, track)
    if _lag_checked(verdict, "gyro_latency_plausible", latency, latency_std, PLAUSIBLE_LATENCY_S,
                    "the IMU's readings", "the motion", "the IMU"):  # fmt: skip
        out.update(latency_s=round(latency, 5), latency_std_s=round(latency_std, 5))
    else:
        out.update(latency_s=None, latency_std_s=None)
    return out


def _lag_checked(verdict: Verdict, check: str, lag: float, lag_std: float, plausible_s: float, stamped: str,
                 after: str, device: str) -> bool:  # fmt: skip
    """Whether _best_lag's (lag, lag_std) is a measurement to report; testing the check `check` (within
    ±plausible_s: else not one clock) unless too few windows told it (std inf). A lag beyond the search (std nan)
    fails the check and is not reported."""
    if math.isinf(lag_std):  # too few windows with a fit on both ends to tell
        return False
    beyond = math.isnan(lag_std)  # the best fit at the search's edge: further off than it looks
    verdict.test(check, not beyond and abs(lag) <= plausible_s,
                 f"{stamped} are stamped {_lag_text(lag, beyond)} after {after} (more than {1e3 * plausible_s:.0f} "
                 f"ms): are {device} and the camera on one clock?")  # fmt: skip
    return not beyond


def _lag_text(lag: float, beyond: bool) -> str:
    """A measured lag for a check's reason: '12.3 ms', or 'more than 50 ms' (either way) at the search's edge."""
    if beyond:
        return f"{'more' if lag > 0 else 'less'} than {'' if lag > 0 else '-'}{1e3 * LATENCY_SEARCH_S:.0f} ms"
    return f"{1e3 * lag:.1f} ms"


def _latency(t: np.ndarray, ti: np.ndarray, integral: np.ndarray, bias: float, scale: float,
             track: FlowTrack) -> tuple[float, float]:  # fmt: skip
    """How late the IMU stamps its readings (s) and its standard error: the L whose moved windows of the gyro's
    calibrated turn agree best with the flow's turn over LATENCY_WINDOW_S. A window where the rate changes by Δω
    tells L as L·Δω: the turns' onsets and ends do; the standstills and the steady turns only add their noise."""
    k = max(1, round(LATENCY_WINDOW_S / float(np.median(np.diff(t)))))
    start = np.arange(len(t) - k)
    start = start[track.valid[start] & track.valid[start + k]]
    flow = track.yaw[start + k] - track.yaw[start]

    def misfit(lag: float) -> np.ndarray:
        gyro = np.interp(t + lag, ti, integral) - bias * (t - t[0])
        return (gyro[start + k] - gyro[start]) / scale - flow

    return _best_lag(misfit, k)


def _best_lag(misfit: Callable[[float], np.ndarray], k: int) -> tuple[float, float]:
    """The lag (s) that minimises |misfit(lag)|² (least squares on a grid of ±LATENCY_SEARCH_S, refined by a
    parabola through the best three) and its standard error; (0, inf) where there are too few windows or the cost
    is flat (or falls towards an edge by no more than its noise), (±LATENCY_SEARCH_S, nan) where the least cost is
    clearly at the grid's edge (the lag is further off than the search). k: how many of misfit's windows overlap
    each (they are counted k times over)."""
    grid = np.arange(-LATENCY_SEARCH_S, LATENCY_SEARCH_S + 0.5 * LATENCY_STEP_S, LATENCY_STEP_S)
    cost = np.array([float(d @ d) for d in map(misfit, grid)])
    j = int(np.argmin(cost))
    if len(misfit(0.0)) < 3:
        return 0.0, math.inf
    if not 0 < j < len(grid) - 1:
        # No minimum inside the search: the lag is beyond it, that way, if the edge's cost is clearly below the cost
        # of no lag (by more than 2 σ of the residual's variance, counted k-fold); else the drive does not tell the
        # lag (a flat cost: steady speed throughout, or nothing moved), which is no reason to fail a calibration.
        d = misfit(float(grid[j]))
        noise = float(d @ d) / max(len(d) - 1, 1)
        if cost[len(grid) // 2] - cost[j] <= 4.0 * k * noise:
            return 0.0, math.inf
        return float(grid[j]), math.nan
    curve = cost[j - 1] - 2.0 * cost[j] + cost[j + 1]
    if curve <= 0.0:
        return 0.0, math.inf
    # The parabola's vertex lies within a step of the grid's best point (cost[j] is the least of the three).
    lag = float(grid[j] + 0.5 * LATENCY_STEP_S * (cost[j - 1] - cost[j + 1]) / curve)
    d = misfit(lag)
    # The residual's variance over the curvature of the cost (Σ of the regressor's squares); the windows overlap
    # k-fold, so their count overstates what is known k times.
    noise = float(d @ d) / (len(d) - 1)
    return lag, math.sqrt(noise * k / (curve / (2.0 * LATENCY_STEP_S**2)))


def _count_edges(te: np.ndarray, counts: np.ndarray, metres_per_count: float) -> tuple[np.ndarray, np.ndarray]:
    """When the wheel crossed its counts' edges, and where (m): each crossed between the sample before its count
    changed and the sample after; the k edges of a step of k counts (a wheel faster than a count a sample) spread
    evenly over that interval, as a steady speed crosses them, a single one at its middle. Count c spans
    [c, c + 1) counts of distance, so going up the edge into c is at c, going down the edge out of c is at c."""
    step = np.diff(counts)
    changed = np.flatnonzero(step != 0)
    k = np.abs(step[changed]).astype(np.intp)
    which = np.repeat(np.arange(len(changed)), k)  # the step each edge belongs to
    m = np.arange(len(which)) - np.repeat(np.cumsum(k) - k, k)  # 0 … k−1 within its step
    i, kk = changed[which], k[which]
    edge_t = te[i] + (m + 0.5) / kk * (te[i + 1] - te[i])
    up = step[i] > 0
    edge_c = np.where(up, counts[i] + m + 1, counts[i] - m)
    return edge_t, edge_c * metres_per_count


def _encoder_latency(rec: recording.Recording, track: FlowTrack) -> tuple[float, float]:
    """How late the encoder's samples are stamped (s) and its standard error: the L whose moved windows of the
    wheel's distance agree best with the flow's over ENCODER_LATENCY_WINDOW_S, the flow's scaled to the wheel's
    over the drive. A window where the speed changes by Δv tells L as L·Δv: the drive's start and stop do.

    The wheel's distance is taken where its count changes, not at every sample: there it is exactly on a count's
    edge (within a sample period), where between changes it is a count's width unknown, and that error is not
    independent of the speed. Read at the samples, a drive starting from rest shows its first count late by the
    distance to the next edge over the speed, which reads as a latency: ±1.5 ms on the simulator's 3 m drives."""
    enc = rec.encoder
    assert enc is not None
    t = rec.t_ns.astype(np.float64) * 1e-9
    te, counts = enc.t_ns.astype(np.float64) * 1e-9, enc.unwrapped_counts()
    edge_t, edge_m = _count_edges(te, counts, enc.info.metres_per_count)
    if len(edge_t) < 4:  # a wheel that hardly turned
        return 0.0, math.inf
    # The flow's distance along the drive (signed: a drive that backs up a little reads as the wheel does).
    ahead = track.xy[-1] - track.xy[0]
    norm = float(np.hypot(*ahead))
    if norm <= 0.0:
        return 0.0, math.inf
    path = np.concatenate([[0.0], np.cumsum(np.diff(track.xy, axis=0) @ (ahead / norm))])
    seen = track.valid
    # Each edge paired with the first one a window later, both within the frames (and with a fit at the frames
    # either side of each: the flow's distance is read between them).
    later = np.searchsorted(edge_t, edge_t + ENCODER_LATENCY_WINDOW_S)
    pair = np.flatnonzero(later < len(edge_t))
    a, b = pair, later[pair]
    inside = (edge_t[a] - LATENCY_SEARCH_S > t[0]) & (edge_t[b] + LATENCY_SEARCH_S < t[-1])
    a, b = a[inside], b[inside]
    frame_of = np.searchsorted(t, edge_t)
    ok = seen[frame_of[a] - 1] & seen[frame_of[a]] & seen[frame_of[b] - 1] & seen[frame_of[b]]
    a, b = a[ok], b[ok]
    flow_between = float(np.interp(edge_t[-1], t, path) - np.interp(edge_t[0], t, path))
    if len(a) < 3 or flow_between <= 0.0:
        return 0.0, math.inf
    wheel = edge_m[b] - edge_m[a]
    ratio = float(edge_m[-1] - edge_m[0]) / flow_between

    def misfit(lag: float) -> np.ndarray:
        flow = np.interp(edge_t - lag, t, path)  # the floor where the wheel was when its sample was read
        return wheel - ratio * (flow[b] - flow[a])

    # Each edge ends one window and starts another.
    return _best_lag(misfit, 2)


# -- the command ------------------------------------------------------------------------------------------------
def calibrate(
    rec_path: Path,
    *,
    distance_m: float | None = None,
    distance_std_m: float = 0.002,
    use_encoder: bool = False,
    imu: bool = False,
    against: Path | None = None,
    params: KeyframeParams | None = None,
) -> dict:
    """Calibrates what the arguments ask: the mount (and with --distance and an encoder the wheel) from a straight
    drive, the gyro (imu) from standstills and turns. Values are judged against the config at `against`, else
    against the recording's own calibration; the result's "check" holds the verdict."""
    rec = recording.load(rec_path, with_truth=False)
    ref = Configured.from_config(against) if against is not None else Configured.from_recording(rec)
    verdict = Verdict()
    result: dict[str, Any] = {"recording": str(rec_path), "against": ref.source}
    # The flow with the recording's own calibration, run once for the mount's first pass and the gyro.
    own_track = functools.cache(lambda: _flow_track(rec, rec.camera, params))
    if distance_m is not None or use_encoder:
        result.update(_mount(rec, distance_m, distance_std_m, use_encoder, params, ref, verdict, own_track))
        if distance_m is not None and rec.encoder is not None:
            result["wheel"] = _wheel(rec, distance_m, distance_std_m, ref, verdict)
    if imu:
        # The flow with the recording's own calibration: the mount's track is scaled by a height that may be
        # nonsense, and the standstill test measures metres.
        track = own_track()
        result.setdefault("frames", len(rec))
        result.setdefault("frames_with_flow", int(track.valid.sum()))
        result["gyro"] = _gyro(rec, track, ref, verdict)
    result["check"] = verdict.as_json()
    return result


def updates_of(result: dict) -> dict[str, float]:
    """The config keys a result sets: the mount, the wheel's diameter, the encoder's latency, the gyro's bias, scale
    and latency, those it has."""
    out: dict[str, float] = {}
    if "height_m" in result:
        out["camera.calibration.mount.height_m"] = result["height_m"]
        out["camera.calibration.mount.yaw_rad"] = result["mount_yaw_rad"]
    if "wheel" in result:
        out["encoder.wheel_diameter_m"] = result["wheel"]["wheel_diameter_m"]
    if result.get("encoder_latency_s") is not None:
        out["encoder.latency_s"] = result["encoder_latency_s"]
    gyro = result.get("gyro") or {}
    if gyro.get("gyro_bias_rps") is not None:
        out["imu.gyro_bias_rps"] = gyro["gyro_bias_rps"]
    if gyro.get("gyro_scale") is not None:
        out["imu.gyro_scale"] = gyro["gyro_scale"]
    if gyro.get("latency_s") is not None:
        out["imu.latency_s"] = gyro["latency_s"]
    return out


WRITTEN_KEYS = ("camera.calibration.mount.height_m", "camera.calibration.mount.yaw_rad", "encoder.wheel_diameter_m",
                "encoder.latency_s", "imu.gyro_bias_rps", "imu.gyro_scale", "imu.latency_s")  # fmt: skip


def check_config_to_write(path: Path) -> None:
    """Everything writing needs, checked before a calibration runs: the file exists, is valid, can take every key
    a calibration writes and may be replaced (ConfigMissing 66, ConfigError 78, OutputError 73)."""
    from robotd.offline.config_edit import check_can_set

    check_can_set(path, WRITTEN_KEYS)


def write_results(path: Path, result: dict, *, force: bool = False) -> list[str]:
    """Writes a result's values into the config at path, keeping its comments; returns the keys written.
    CalibrationRejected (65) if the result failed its check, unless force."""
    from robotd.offline.config_edit import set_values

    check = result["check"]
    if not check["passed"] and not force:
        raise CalibrationRejected(f"not writing {path}: the result fails its check ({'; '.join(check['reasons'])}); "
                                  "--force writes it anyway")  # fmt: skip
    updates = updates_of(result)
    if updates:
        set_values(path, updates)
    return list(updates)
