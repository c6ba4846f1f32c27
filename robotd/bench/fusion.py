"""`robotd bench --fusion`: fused against flow alone on simulated drives, and the filter's consistency.

Hard drives have a featureless stretch of 0.6 m and a wheel slip of 12 cm; clean drives have neither. Every
effect is on and the textures are ones the estimator was not tuned on. Consistency is the normalised
estimation error squared (NEES) of the pose against truth, position and yaw (3 degrees of freedom), counted
inside its two-sided 95 % band.
"""

from __future__ import annotations

import statistics
import sys
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

import numpy as np

from robotd import recording
from robotd.estimator.se2 import wrap_angle
from robotd.offline.evaluate import compare, relative_to_start, truth_at
from robotd.offline.replay import run_odometry
from robotd.sim.floor import Band
from robotd.sim.simulate import SimSpec, Slip, simulate
from robotd.tum import Trajectory

NEES_BAND = (0.216, 9.348)  # chi-square, 3 dof, 2.5 % and 97.5 %
# The second six and four were added on 2026-12-12 (session 9), after the first ones' results had been seen and
# before these had been run: drives of the same kinds on other held-out floors.
HARD = [("straight-3m", "brick"), ("straight-5m", "moon"), ("s-curve", "camera"), ("there-and-back", "coffee"),
        ("straight-3m", "astronaut"), ("s-curve", "rocket"),
        ("straight-3m", "rocket"), ("straight-5m", "camera"), ("there-and-back", "hubble_deep_field"),
        ("s-curve", "moon"), ("straight-5m", "coffee"), ("there-and-back", "astronaut")]  # fmt: skip
CLEAN = [("straight-3m", "moon"), ("circle", "rocket"), ("s-curve", "brick"), ("square", "hubble_deep_field"),
         ("there-and-back", "brick"), ("straight-5m", "astronaut"), ("circle", "coffee"), ("square", "camera")]
# Online scale: clean drives whose recording claims 0.20 m while the camera sat higher or lower.
MISCALIBRATED = [("straight-3m", "brick", 0.21), ("square", "moon", 0.19), ("there-and-back", "camera", 0.21)]


def drive_spec(scenario: str, texture: str, seed: int, hard: bool) -> SimSpec:
    """A drive of the fusion bench: hard ones have a featureless stretch at x = 1.0…1.6 m and a 12 cm slip."""
    spec = SimSpec(scenario, textures=(texture,), seed=seed)
    if hard:
        spec = SimSpec(scenario, textures=(texture,), seed=seed, featureless=(Band(1.0, 1.6),),
                       slips=(Slip(1.8, 2.2, 0.12),))  # fmt: skip
    return spec.with_all_effects()


def pose_nees(p, ref: Trajectory, i: int) -> float | None:
    """The pose's error against truth, normalised by its published covariance (None where that is singular)."""
    e = np.array([p.x_m - ref.xy[i, 0], p.y_m - ref.xy[i, 1], wrap_angle(p.yaw_rad - ref.yaw[i])])
    try:
        return float(e @ np.linalg.solve(p.cov, e))
    except np.linalg.LinAlgError:
        return None


def _run(rec_path: Path, fusion: bool, online_scale: bool = False) -> tuple[dict, float]:
    rec = recording.load(rec_path)
    _, odo, steps = run_odometry(rec, fusion=fusion, online_scale=online_scale)
    ref = relative_to_start(truth_at(rec.truth, rec.t_ns))
    xy, yaw, inside, counted, nees_sum = np.empty((len(rec), 2)), np.empty(len(rec)), 0, 0, 0.0
    for i, p, _ in steps:
        xy[i], yaw[i] = (p.x_m, p.y_m), p.yaw_rad
        nees = pose_nees(p, ref, i) if fusion and i > 10 else None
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


def main(workdir: Path) -> str:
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
