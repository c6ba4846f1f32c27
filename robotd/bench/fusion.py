"""`robotd bench --fusion`: issue 12's table, fused against flow alone on the catalogue's held-out drives.

The drives are robotd/bench/drives.py's HELD_OUT set (other seeds and other floors than the TUNING set the filter
is tuned on; every effect on, the IMU, a wheel 0.1-0.2 % off), or with `--set fresh` its FRESH set (new floors
and seeds, the chassis and the camera's pitch varied per drive), rendered into --workdir unless they are there
already: `robotd bench --fusion --workdir /work/drives/heldout` reuses the renders of
`python -m robotd.bench.drives render heldout`. Each drive is replayed (robotd.offline.replay.run_odometry, the
code `robotd replay` runs) with the flow alone and fused with the wheel and the gyro; the blank-floor S-bends
also fused without the gyro, to show what the gyro does there.

Per drive: end error and worst error along the drive (the largest position error over all frames), both in % of
the path; fused - flow alone (worst, percentage points); the fused yaw's worst error; the normalised estimation
error squared (NEES) of the pose against truth, position and yaw (3 degrees of freedom), counted inside its
two-sided 95 % band on the frames after the 10th; slip events; the cost per frame at 320×240 in the fused replay
(CPU time inside Odometry.step, one core: the flow estimator's share, the rest, which is the filter and the
gyro, and the total); and a verdict against issue 12's targets:

- fused worst ≤ 0.3 % of the path on every drive, ≤ 0.5 % on blank-sbend (with the gyro);
- fused worst ≤ flow alone worst + 0.02 points on every drive where the flow sees the floor throughout;
- flow alone worst ≤ 0.15 % on `fast` (1 m/s, 3 ms exposure);
- NEES inside its band on ≥ 90 % of steps, per drive kind (pooled over its drives and Monte-Carlo repeats) and
  over everything;
- flow + filter + gyro ≤ 0.45 ms a frame.

The worst error along the drive is judged throughout, also for the flow alone on `fast` (the issue's table gave end
errors; worst ≥ end). The replays run one at a time, and are timed in CPU time (time.thread_time), not wall time
as `robotd replay`'s ms_per_frame is: on the shared machine, under `nice` while others worked, the flow's wall
time a frame ranged over 0.4-1.8 ms between runs of the same drives, against 0.43-0.55 ms on the quiet machine,
where wall and CPU time agree to 3 %. CPU time is not stretched by waiting for a core, but still moves with the
caches and the clock that others' work shares.

`--imu-latency-ms LO:HI` replays each drive with its IMU's stamps moved later by a latency drawn from its name,
uniformly in LO..HI ms (a real chip's low-pass filter and a polled sample's age: an MPU-6050 at 200 Hz about
5 ms; the renders have none): the same renders, judged as a robot whose IMU stamps its samples late.
`--encoder-latency-ms LO:HI` does the same to the encoder's stamps (a serial microcontroller's line, stamped on
arrival), drawn independently; the replays are told nothing of it (encoder.latency_s 0), as a robot not calibrated.

`legacy_main` keeps the table this bench printed before issue 12 (hard and clean drives without IMU, judged at
their end; `python -m robotd.bench.fusion --legacy --workdir DIR`). Its drives are superseded by the catalogue's
kinds (hard: blank-slip and blank-sbend, clean: clean, miscalibrated: height3), and its floors had been looked at
after every change of the old filter.
"""

from __future__ import annotations

import argparse
import dataclasses
import inspect
import random
import statistics
import sys
import time
import zlib
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

import numpy as np

from robotd import recording
from robotd.bench.drives import HELD_OUT, KINDS, CatalogueDrive, catalogue, render_into
from robotd.estimator.se2 import wrap_angle
from robotd.offline.evaluate import compare, relative_to_start, truth_at
from robotd.offline.replay import run_odometry
from robotd.sim.floor import Band
from robotd.sim.simulate import SimSpec, Slip, simulate
from robotd.tum import Trajectory

NEES_BAND = (0.216, 9.348)  # chi-square, 3 dof, 2.5 % and 97.5 %
NEES_SKIP = 10  # the first frames: the start is exact, its covariance singular


@dataclasses.dataclass(frozen=True)
class Targets:
    worst_pct: float = 0.3
    worst_pct_sbend: float = 0.5  # the blank-floor S-bend, with the gyro
    over_flow_pp: float = 0.02  # fused worst - flow worst, where the flow sees the floor throughout
    flow_fast_pct: float = 0.15  # flow alone on the fast drive
    nees_in_band: float = 0.90
    total_ms: float = 0.45


TARGETS = Targets()


def pose_nees(p, ref: Trajectory, i: int) -> float | None:
    """The pose's error against truth, normalised by its published covariance (None where that is singular)."""
    e = np.array([p.x_m - ref.xy[i, 0], p.y_m - ref.xy[i, 1], wrap_angle(p.yaw_rad - ref.yaw[i])])
    try:
        return float(e @ np.linalg.solve(p.cov, e))
    except np.linalg.LinAlgError:
        return None


def errors_along(xy: np.ndarray, yaw: np.ndarray, ref: Trajectory) -> dict:
    """End and worst position error along the drive in % of the path, and the yaw's at the end and at worst."""
    path = ref.path_length()
    err = np.linalg.norm(xy - ref.xy, axis=1)
    yaw_err = np.degrees(np.abs(np.array([wrap_angle(float(a - b)) for a, b in zip(yaw, ref.yaw, strict=True)])))
    return {
        "path_m": round(path, 4),
        "end_pct": round(100 * float(err[-1]) / path, 4),
        "worst_pct": round(100 * float(err.max()) / path, 4),
        "yaw_end_deg": round(float(yaw_err[-1]), 3),
        "yaw_worst_deg": round(float(yaw_err.max()), 3),
    }


class _Timed:
    """A callable timed in the calling thread's CPU time (time.thread_time): what the work costs one core, not
    stretched by waiting for one while the shared machine runs other work."""

    def __init__(self, fn) -> None:
        self.fn, self.spent = fn, 0.0

    def __call__(self, *args, **kwargs):
        t0 = time.thread_time()
        try:
            return self.fn(*args, **kwargs)
        finally:
            self.spent += time.thread_time() - t0


class _TimedFlow:
    """The odometry's flow estimator with its step timed: what of Odometry.step's cost is the flow's."""

    def __init__(self, real) -> None:
        self.real, self.step = real, _Timed(real.step)

    def __getattr__(self, name: str):
        return getattr(self.real, name)


def replay_drive(rec: recording.Recording, *, fusion: bool, use_imu: bool = True) -> dict:
    """One replay of a recording as `robotd replay` runs it: errors along the drive, NEES, slips, and the CPU time
    a frame inside Odometry.step (`ms`), of which the flow estimator's (`flow_ms`)."""
    kw = {"use_imu": use_imu} if "use_imu" in inspect.signature(run_odometry).parameters else {}
    fused, odo, steps = run_odometry(rec, fusion=fusion, **kw)
    flow_est = _TimedFlow(odo.estimator)
    odo.estimator = flow_est
    odo.step = step = _Timed(odo.step)  # the replay calls odo.step: the whole step, in CPU time
    ref = relative_to_start(truth_at(rec.truth, rec.t_ns))
    n = len(rec)
    xy, yaw = np.empty((n, 2)), np.empty(n)
    counted, inside, below, invalid, wall = 0, 0, 0, 0, 0.0
    for i, p, took in steps:
        wall += took
        xy[i], yaw[i] = (p.x_m, p.y_m), p.yaw_rad
        invalid += not p.flow.valid
        if fused and i > NEES_SKIP:
            nees = pose_nees(p, ref, i)
            if nees is not None:
                counted += 1
                inside += NEES_BAND[0] <= nees <= NEES_BAND[1]
                below += nees < NEES_BAND[0]
    res = errors_along(xy, yaw, ref)
    res.update(
        {
            "fused": fused,
            "imu": bool(kw.get("use_imu", False) and fused and rec.imu is not None),
            "ms": 1e3 * step.spent / n,
            "flow_ms": 1e3 * flow_est.step.spent / n,
            "wall_ms": 1e3 * wall / n,  # as robotd replay's ms_per_frame
            "slip_events": odo.slip_events,
            "frames_without_flow": invalid,
            "nees_steps": counted,
            "nees_inside": inside,
            "nees_below": below,
        }
    )
    return res


def _row(drive: CatalogueDrive, flow: dict, fused: dict, gyro: bool) -> dict:
    return {
        "drive": drive.name + ("" if gyro else " (no gyro)"),
        "kind": drive.kind,
        "mc": drive.mc,
        "fps": drive.spec.fps,
        "gyro": gyro,
        "floor_seen": drive.floor_seen,
        "path_m": flow["path_m"],
        "flow_end_pct": flow["end_pct"],
        "flow_worst_pct": flow["worst_pct"],
        "fused_end_pct": fused["end_pct"],
        "fused_worst_pct": fused["worst_pct"],
        "over_flow_pp": round(fused["worst_pct"] - flow["worst_pct"], 4),
        "yaw_worst_deg": fused["yaw_worst_deg"],
        "flow_yaw_worst_deg": flow["yaw_worst_deg"],
        "nees_steps": fused["nees_steps"],
        "nees_inside": fused["nees_inside"],
        "nees_below": fused["nees_below"],
        "nees_in_band": round(fused["nees_inside"] / fused["nees_steps"], 4) if fused["nees_steps"] else None,
        "slip_events": fused["slip_events"],
        "frames_without_flow": fused["frames_without_flow"],
        "flow_ms": round(fused["flow_ms"], 4),
        "filter_ms": round(fused["ms"] - fused["flow_ms"], 4),
        "total_ms": round(fused["ms"], 4),
        "flow_alone_ms": round(flow["ms"], 4),
        "total_wall_ms": round(fused["wall_ms"], 4),
        "fused": fused["fused"],
        "imu": fused["imu"],
    }


def latency_range(text: str, flag: str = "--imu-latency-ms") -> tuple[float, float]:
    """--imu-latency-ms's (or --encoder-latency-ms's) LO:HI, in ms (ValueError, saying what is wrong, otherwise)."""
    try:
        lo, hi = (float(v) for v in text.split(":"))
    except ValueError:
        raise ValueError(f"{flag}: give LO:HI in ms (as {flag}=-2:10), not {text!r}") from None
    if not lo <= hi:
        raise ValueError(f"{flag}: LO must not exceed HI, not {text!r}")
    return lo, hi


def latencies(args) -> tuple[tuple[float, float] | None, tuple[float, float] | None]:
    """The IMU's and the encoder's LO:HI from a command line's --imu-latency-ms and --encoder-latency-ms (None
    where not given; ValueError on a malformed one)."""
    imu, encoder = args.imu_latency_ms, args.encoder_latency_ms
    return (None if imu is None else latency_range(imu),
            None if encoder is None else latency_range(encoder, "--encoder-latency-ms"))  # fmt: skip


def drawn_latency_s(drive: CatalogueDrive, latency_ms: tuple[float, float], sensor: str = "imu") -> float:
    """The latency a drive's IMU (or encoder) is replayed with under --imu-latency-ms (--encoder-latency-ms)
    LO:HI: uniform in LO..HI, drawn from its name (the same on every run and machine; the two sensors' draws
    independent)."""
    lo, hi = latency_ms
    key = drive.name if sensor == "imu" else f"{drive.name}:{sensor}"
    return 1e-3 * random.Random(zlib.crc32(key.encode())).uniform(lo, hi)


def with_latency(rec: recording.Recording, imu_s: float = 0.0, encoder_s: float = 0.0) -> recording.Recording:
    """The recording with its IMU's stamps imu_s later and its encoder's encoder_s later (the frames' as they
    are)."""
    if rec.imu is not None and imu_s != 0.0:
        rec = dataclasses.replace(rec, imu=dataclasses.replace(rec.imu, t_ns=rec.imu.t_ns + round(imu_s * 1e9)))
    if rec.encoder is not None and encoder_s != 0.0:
        moved = dataclasses.replace(rec.encoder, t_ns=rec.encoder.t_ns + round(encoder_s * 1e9))
        rec = dataclasses.replace(rec, encoder=moved)
    return rec


def evaluate(drive: CatalogueDrive, where: Path, latency_ms: tuple[float, float] | None = None,
             encoder_latency_ms: tuple[float, float] | None = None) -> list[dict]:  # fmt: skip
    """The rows of one rendered drive: flow alone against fused (with the gyro; the S-bend also without);
    latency_ms, encoder_latency_ms: the IMU's, the encoder's stamps moved later (drawn_latency_s)."""
    import cv2

    cv2.setNumThreads(1)
    rec = recording.load(where / drive.name)
    imu_s = 0.0 if latency_ms is None else drawn_latency_s(drive, latency_ms)
    encoder_s = 0.0 if encoder_latency_ms is None else drawn_latency_s(drive, encoder_latency_ms, "encoder")
    rec = with_latency(rec, imu_s, encoder_s)
    flow = replay_drive(rec, fusion=False)
    rows = [_row(drive, flow, replay_drive(rec, fusion=True, use_imu=True), True)]
    if drive.kind == "blank-sbend":
        rows.append(_row(drive, flow, replay_drive(rec, fusion=True, use_imu=False), False))
    return rows


def _evaluate_job(args: tuple[CatalogueDrive, str, tuple[float, float] | None, tuple[float, float] | None]
                  ) -> list[dict]:  # fmt: skip
    return evaluate(args[0], Path(args[1]), args[2], args[3])


def verdict(row: dict, t: Targets = TARGETS) -> list[str]:
    """The targets a row misses (empty: it meets them all). A row without the gyro is judged on nothing: it is
    there to show what the gyro does."""
    if not row["gyro"]:
        return []
    missed = []
    limit = t.worst_pct_sbend if row["kind"] == "blank-sbend" else t.worst_pct
    if row["fused_worst_pct"] > limit:
        missed.append(f"worst>{limit}")
    if row["floor_seen"] and row["over_flow_pp"] > t.over_flow_pp:
        missed.append("fused>flow")
    if row["kind"] == "fast" and row["flow_worst_pct"] > t.flow_fast_pct:
        missed.append(f"flow>{t.flow_fast_pct}")
    if row["nees_in_band"] is not None and row["nees_in_band"] < t.nees_in_band:
        missed.append("NEES")
    if row["total_ms"] > t.total_ms:
        missed.append("cost")
    return missed


def _pct(x: float | None) -> str:
    return "—" if x is None else f"{100 * x:.0f} %"


def table(rows: list[dict], t: Targets = TARGETS) -> str:
    """The per-drive table, the per-kind consistency and the summary, as markdown."""
    head = ("| drive | path m | flow end % | flow worst % | fused end % | fused worst % | fused − flow pp (worst) |"
            " fused yaw worst ° | NEES in band | slips | flow ms | filter+gyro ms | total ms | verdict |")  # fmt: skip
    lines = [head, "|" + "---|" * 14]
    ordered = [r for r in rows if not r["mc"]] + [r for r in rows if r["mc"]]
    for r in ordered:
        missed = verdict(r, t)
        v = "—" if not r["gyro"] else ("pass" if not missed else "FAIL: " + ", ".join(missed))
        lines.append(
            f"| {r['drive']} | {r['path_m']:.2f} | {r['flow_end_pct']:.3f} | {r['flow_worst_pct']:.3f} |"
            f" {r['fused_end_pct']:.3f} | {r['fused_worst_pct']:.3f} | {r['over_flow_pp']:+.3f} |"
            f" {r['yaw_worst_deg']:.2f} | {_pct(r['nees_in_band'])} | {r['slip_events']} | {r['flow_ms']:.3f} |"
            f" {r['filter_ms']:.3f} | {r['total_ms']:.3f} | {v} |"
        )
    judged = [r for r in rows if r["gyro"]]
    lines += ["", "| kind | drives | NEES in band (pooled) | fused worst % (max) | verdict |", "|---|---|---|---|---|"]
    for kind in [k for k in KINDS if any(r["kind"] == k for r in judged)]:
        sel = [r for r in judged if r["kind"] == kind]
        steps = sum(r["nees_steps"] for r in sel)
        share = sum(r["nees_inside"] for r in sel) / steps if steps else None
        fails = sum(bool(verdict(r, t)) for r in sel)
        ok = share is not None and share >= t.nees_in_band and not fails
        lines.append(f"| {kind} | {len(sel)} | {_pct(share)} | {max(r['fused_worst_pct'] for r in sel):.3f} |"
                     f" {'pass' if ok else f'FAIL ({fails} of {len(sel)} drives)'} |")  # fmt: skip
    steps = sum(r["nees_steps"] for r in judged)
    inside = sum(r["nees_inside"] for r in judged)
    mc_kinds = sorted({r["kind"] for r in judged if r["mc"]})
    mc = [r for r in judged if r["kind"] in mc_kinds]
    mc_steps = sum(r["nees_steps"] for r in mc)
    seen = [r for r in judged if r["floor_seen"]]
    fails = [r for r in judged if verdict(r, t)]
    lines.append("")
    if judged:
        med = statistics.median
        but_cost = [r for r in judged if set(verdict(r, t)) <= {"cost"}]
        text = (f"Held-out drives: {len(judged) - len(fails)} of {len(judged)} meet every target, {len(but_cost)} every"
                " one but the cost. Fused worst error:"
                f" median {med(r['fused_worst_pct'] for r in judged):.3f} %, max"
                f" {max(r['fused_worst_pct'] for r in judged):.3f} % (flow alone: median"
                f" {med(r['flow_worst_pct'] for r in judged):.3f} %, max {max(r['flow_worst_pct'] for r in judged):.3f}"
                " %).")  # fmt: skip
        if seen:
            text += (f" Where the floor is seen throughout, fused − flow alone (worst) is at most"
                     f" {max(r['over_flow_pp'] for r in seen):+.3f} points"
                     f" ({sum(r['over_flow_pp'] <= t.over_flow_pp for r in seen)} of {len(seen)} within"
                     f" +{t.over_flow_pp}).")  # fmt: skip
        lines.append(text)
        lines.append(f"Cost a frame at 320×240 (median over the drives): flow {med(r['flow_ms'] for r in judged):.3f}"
                     f" ms, filter and gyro {med(r['filter_ms'] for r in judged):.3f} ms, total"
                     f" {med(r['total_ms'] for r in judged):.3f} ms (target ≤ {t.total_ms}).")  # fmt: skip
    if steps:
        below = sum(r["nees_below"] for r in judged)
        above = steps - inside - below
        text = (f"NEES inside its 95 % band on {100 * inside / steps:.1f} % of all {steps} steps"
                f" ({100 * below / steps:.1f} % below it, the covariance too cautious; {100 * above / steps:.1f} %"
                " above, too sure)")  # fmt: skip
        if mc_steps:
            text += (f"; on {100 * sum(r['nees_inside'] for r in mc) / mc_steps:.1f} % of the {mc_steps} steps of the"
                     f" kinds with Monte-Carlo repeats ({', '.join(mc_kinds)}: {len(mc)} runs)")  # fmt: skip
        lines.append(text + ".")
    nogyro = [r for r in rows if not r["gyro"]]
    if nogyro:
        with_gyro = {r["drive"]: r for r in judged}
        parts = [f"{r['drive'].replace(' (no gyro)', '')} {r['fused_worst_pct']:.3f} % without the gyro, "
                 f"{with_gyro[r['drive'].replace(' (no gyro)', '')]['fused_worst_pct']:.3f} % with it"
                 for r in nogyro if r["drive"].replace(" (no gyro)", "") in with_gyro]  # fmt: skip
        lines.append("Blank-floor S-bend, fused worst: " + "; ".join(parts) + ".")
    return "\n".join(lines)


def main(workdir: Path, drives: list[CatalogueDrive] | None = None, jobs: int = 2,
         latency_ms: tuple[float, float] | None = None,
         encoder_latency_ms: tuple[float, float] | None = None) -> str:  # fmt: skip
    """Renders the drives (default: HELD_OUT) into workdir (keeping those there; `jobs` ≤ 2 at once), replays them
    one at a time (latency_ms, encoder_latency_ms: with the IMU's, the encoder's stamps late, drawn_latency_s),
    returns the tables."""
    drives = HELD_OUT if drives is None else drives
    t0 = time.perf_counter()
    for _ in render_into(drives, workdir, jobs):
        pass
    rows: list[dict] = []
    # One replay at a time, in a process of its own, as `robotd replay` runs.
    with ProcessPoolExecutor(1) as pool:
        for done in pool.map(_evaluate_job, [(d, str(workdir), latency_ms, encoder_latency_ms) for d in drives]):
            rows += done
            for r in done:
                print(f"bench --fusion: {r['drive']}: fused worst {r['fused_worst_pct']} % (flow "
                      f"{r['flow_worst_pct']} %)", file=sys.stderr, flush=True)  # fmt: skip
    late = "" if latency_ms is None else f", the IMU's stamps {latency_ms[0]:g}–{latency_ms[1]:g} ms late"
    if encoder_latency_ms is not None:
        late += f", the encoder's {encoder_latency_ms[0]:g}–{encoder_latency_ms[1]:g} ms late"
    head = (f"Fusion on the catalogue's held-out drives ({len(drives)} drives in {workdir}{late}), "
            f"{time.strftime('%Y-%m-%d')}, {time.perf_counter() - t0:.0f} s:")  # fmt: skip
    return head + "\n\n" + table(rows)


# ---------------------------------------------------------------------------------------------------------------
# The table before issue 12 (hard and clean drives, no IMU, judged at their end): legacy_main.

# The second six and four were added on 2026-12-12 (session 9), after the first ones' results had been seen and
# before these had been run: drives of the same kinds on other held-out floors.
HARD = [("straight-3m", "brick"), ("straight-5m", "moon"), ("s-curve", "camera"), ("there-and-back", "coffee"),
        ("straight-3m", "astronaut"), ("s-curve", "rocket"),
        ("straight-3m", "rocket"), ("straight-5m", "camera"), ("there-and-back", "hubble_deep_field"),
        ("s-curve", "moon"), ("straight-5m", "coffee"), ("there-and-back", "astronaut")]  # fmt: skip
CLEAN = [
    ("straight-3m", "moon"),
    ("circle", "rocket"),
    ("s-curve", "brick"),
    ("square", "hubble_deep_field"),
    ("there-and-back", "brick"),
    ("straight-5m", "astronaut"),
    ("circle", "coffee"),
    ("square", "camera"),
]
# Online scale: clean drives whose recording claims 0.20 m while the camera sat higher or lower.
MISCALIBRATED = [("straight-3m", "brick", 0.21), ("square", "moon", 0.19), ("there-and-back", "camera", 0.21)]


def drive_spec(scenario: str, texture: str, seed: int, hard: bool) -> SimSpec:
    """A drive of the old fusion bench: hard ones have a featureless stretch at x = 1.0…1.6 m and a 12 cm slip."""
    spec = SimSpec(scenario, textures=(texture,), seed=seed)
    if hard:
        spec = SimSpec(scenario, textures=(texture,), seed=seed, featureless=(Band(1.0, 1.6),),
                       slips=(Slip(1.8, 2.2, 0.12),))  # fmt: skip
    return spec.with_all_effects()


def _run(rec_path: Path, fusion: bool, online_scale: bool = False) -> tuple[dict, float]:
    rec = recording.load(rec_path)
    _, odo, steps = run_odometry(rec, fusion=fusion, online_scale=online_scale)
    ref = relative_to_start(truth_at(rec.truth, rec.t_ns))
    xy, yaw, inside, counted, nees_sum = np.empty((len(rec), 2)), np.empty(len(rec)), 0, 0, 0.0
    for i, p, _ in steps:
        xy[i], yaw[i] = (p.x_m, p.y_m), p.yaw_rad
        nees = pose_nees(p, ref, i) if fusion and i > NEES_SKIP else None
        if nees is not None:
            counted += 1
            inside += NEES_BAND[0] <= nees <= NEES_BAND[1]
            nees_sum += nees
    res = compare(Trajectory(rec.t_ns, xy, yaw), rec.truth)
    res["slip_events"] = odo.slip_events
    res["flow_scale"] = odo.flow_scale
    res["nees_steps"], res["nees_inside"], res["nees_sum"] = counted, inside, nees_sum
    return res, (inside / counted if counted else float("nan"))


def _case(args: tuple[str, str, int, bool, Path]) -> dict:
    scenario, texture, seed, hard, root = args
    out = root / f"{'hard' if hard else 'clean'}_{scenario}_{texture}_{seed}"
    if not (out / "truth.tum").exists():
        simulate(out, drive_spec(scenario, texture, seed, hard))
    fused, share = _run(out, True)
    flow, _ = _run(out, False)
    return {"drive": out.name, "hard": hard, "fused_pct": fused["end_err_pct"], "flow_pct": flow["end_err_pct"],
            "fused_yaw": fused["yaw_err_deg"], "flow_yaw": flow["yaw_err_deg"], "slips": fused["slip_events"],
            "nees_in_band": round(share, 3), "nees_steps": fused["nees_steps"], "nees_inside": fused["nees_inside"],
            "nees_sum": fused["nees_sum"]}  # fmt: skip


def _scale_case(args: tuple[str, str, int, float, Path]) -> dict:
    import yaml

    scenario, texture, seed, true_height, root = args
    out = root / f"miscalibrated_{scenario}_{texture}_{seed}_h{true_height}"
    if not (out / "truth.tum").exists():
        simulate(out, SimSpec(scenario, textures=(texture,), seed=seed, camera_height_m=true_height).with_all_effects())
        meta = yaml.safe_load((out / "recording.yaml").read_text())
        meta["camera"]["mount"]["height_m"] = 0.20
        (out / "recording.yaml").write_text(yaml.safe_dump(meta, sort_keys=False))
    off, _ = _run(out, True)
    on, _ = _run(out, True, online_scale=True)
    return {"drive": out.name, "true_scale": round(true_height / 0.20, 4), "estimated": round(on["flow_scale"], 4),
            "off_pct": off["end_err_pct"], "on_pct": on["end_err_pct"]}  # fmt: skip


def legacy_main(workdir: Path) -> str:
    """The table before issue 12: hard and clean drives (no IMU) judged at their end, and online scale."""
    workdir.mkdir(parents=True, exist_ok=True)
    jobs = [(s, t, 300 + i, True, workdir) for i, (s, t) in enumerate(HARD)]
    jobs += [(s, t, 400 + i, False, workdir) for i, (s, t) in enumerate(CLEAN)]
    with ProcessPoolExecutor(2) as pool:
        rows = []
        for r in pool.map(_case, jobs):
            rows.append(r)
            print(r, file=sys.stderr, flush=True)
    lines = ["| drive | fused end error % | flow alone % | fused yaw error ° | flow alone ° | slip events |"
             " NEES inside its 95 % band |", "|---|---|---|---|---|---|---|"]  # fmt: skip
    for r in rows:
        lines.append(f"| {r['drive']} | {r['fused_pct']} | {r['flow_pct']} | {r['fused_yaw']} | {r['flow_yaw']} |"
                     f" {r['slips']} | {100 * r['nees_in_band']:.0f} % |")  # fmt: skip
    hard = [r for r in rows if r["hard"]]
    clean = [r for r in rows if not r["hard"]]
    steady = [r for r in hard if "s-curve" not in r["drive"]]
    steps = sum(r["nees_steps"] for r in rows)
    lines += ["", f"Hard drives: fused median {statistics.median(r['fused_pct'] for r in hard):.3f} %, worst "
              f"{max(r['fused_pct'] for r in hard):.3f} %; flow alone median "
              f"{statistics.median(r['flow_pct'] for r in hard):.3f} %; fused ≤ 0.5 % on "
              f"{sum(r['fused_pct'] <= 0.5 for r in hard)} of {len(hard)} ({sum(r['fused_pct'] <= 0.5 for r in steady)}"
              f" of the {len(steady)} that are not S-curves). Clean drives: fused ≤ flow alone on "
              f"{sum(r['fused_pct'] <= r['flow_pct'] for r in clean)} of {len(clean)} (mean "
              f"{statistics.mean(r['fused_pct'] for r in clean):.4f} % against "
              f"{statistics.mean(r['flow_pct'] for r in clean):.4f} %, worst difference "
              f"{max(r['fused_pct'] - r['flow_pct'] for r in clean):+.4f} points). NEES inside its band on "
              f"{100 * sum(r['nees_inside'] for r in rows) / steps:.1f} % of all {steps} steps of all drives "
              f"(average NEES {sum(r['nees_sum'] for r in rows) / steps:.2f}; 3 is consistent); on ≥ 90 % of steps "
              f"in {sum(r['nees_in_band'] >= 0.9 for r in rows)} of {len(rows)} drives."]  # fmt: skip
    jobs = [(s, t, 500 + i, h, workdir) for i, (s, t, h) in enumerate(MISCALIBRATED)]
    with ProcessPoolExecutor(2) as pool:
        scale_rows = list(pool.map(_scale_case, jobs))
    lines += ["", "| miscalibrated drive (claims 0.20 m) | true flow scale | estimated | fused end error %, scale"
              " off | on |", "|---|---|---|---|---|"]  # fmt: skip
    for r in scale_rows:
        lines.append(f"| {r['drive']} | {r['true_scale']} | {r['estimated']} | {r['off_pct']} | {r['on_pct']} |")
    return "\n".join(lines)


def _cli(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m robotd.bench.fusion", description=__doc__.split("\n\n")[0])
    ap.add_argument("--workdir", type=Path, required=True, help="where the drives are (or are rendered)")
    ap.add_argument("--legacy", action="store_true", help="the table before issue 12")
    ap.add_argument("--kinds", help="only these kinds (comma-separated)")
    ap.add_argument("--no-mc", action="store_true", help="leave out the Monte-Carlo repeats")
    ap.add_argument("--set", default="heldout", choices=("heldout", "fresh"),
                    help="the held-out set (default heldout; fresh: the second, made 2026-12-17)")  # fmt: skip
    ap.add_argument("--imu-latency-ms", metavar="LO:HI",
                    help="the IMU's stamps moved later by a latency drawn per drive in LO..HI ms (a negative LO: "
                         "--imu-latency-ms=-2:10)")  # fmt: skip
    ap.add_argument("--encoder-latency-ms", metavar="LO:HI",
                    help="the encoder's stamps moved later by a latency drawn per drive in LO..HI ms (a serial "
                         "microcontroller's line; a negative LO: --encoder-latency-ms=-2:10)")  # fmt: skip
    args = ap.parse_args(argv)
    if args.legacy:
        print(legacy_main(args.workdir))
        return 0
    try:
        latency, encoder_latency = latencies(args)
    except ValueError as e:
        ap.error(str(e))
    kinds = set(args.kinds.split(",")) if args.kinds else set(KINDS)
    drives = [d for d in catalogue(args.set) if d.kind in kinds and not (args.no_mc and d.mc)]
    print(main(args.workdir, drives, latency_ms=latency, encoder_latency_ms=encoder_latency))
    return 0


if __name__ == "__main__":
    sys.exit(_cli())
