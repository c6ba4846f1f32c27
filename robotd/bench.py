"""`robotd bench`: estimator time per frame and accuracy on simulated drives, every estimator in one run.

Drives are rendered first (in parallel), then every estimator replays every drive one after another on one
core, so their timings are comparable. Accuracy is measured on floor textures the estimator was not tuned on
(TUNED_ON holds the ones it was), with every simulated effect on.
"""

from __future__ import annotations

import argparse
import datetime as dt
import json
import os
import platform
import statistics
import subprocess
import sys
import tempfile
import time
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass
from pathlib import Path

import cv2

from robotd.flow import ESTIMATORS
from robotd.replay import replay
from robotd.sim.simulate import SimSpec, simulate

TUNED_ON = ("gravel", "grass")
HELD_OUT = ("brick", "moon", "coffee", "astronaut", "rocket", "camera", "hubble_deep_field")
REPO = Path(__file__).resolve().parent.parent


@dataclass(frozen=True)
class Case:
    scenario: str
    texture: str
    width: int
    height: int
    fps: float
    seed: int

    @property
    def key(self) -> str:
        return f"{self.scenario}_{self.texture}_{self.width}x{self.height}_s{self.seed}"

    def spec(self) -> SimSpec:
        base = SimSpec(self.scenario, self.width, self.height, self.fps, (self.texture,), self.seed)
        return base.with_all_effects()


def cases(quick: bool) -> list[Case]:
    if quick:
        return [Case("straight-1m", "brick", 320, 240, 120.0, 1), Case("circle", "moon", 320, 240, 120.0, 2)]
    qvga_scenarios = ["straight-1m", "straight-3m", "straight-5m", "there-and-back", "circle", "s-curve", "square"]
    out = [Case(s, HELD_OUT[i % len(HELD_OUT)], 320, 240, 120.0, 10 + i) for i, s in enumerate(qvga_scenarios)]
    vga_scenarios = ["straight-3m", "circle", "s-curve"]
    out += [Case(s, HELD_OUT[(i + 3) % len(HELD_OUT)], 640, 480, 90.0, 40 + i) for i, s in enumerate(vga_scenarios)]
    return out


def _render(args: tuple[Case, Path]) -> str:
    case, root = args
    out = root / case.key
    if not (out / "truth.tum").exists():
        simulate(out, case.spec())
    return case.key


def _wall(cmd: list[str], repeats: int = 3) -> float:
    """Median wall time of a whole process, in seconds."""
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        subprocess.run(cmd, check=True, stdout=subprocess.DEVNULL)
        times.append(time.perf_counter() - t0)
    return statistics.median(times)


def run(quick: bool, workdir: Path) -> dict:
    cv2.setNumThreads(1)
    todo = cases(quick)
    t0 = time.perf_counter()
    with ProcessPoolExecutor(max_workers=min(2, os.cpu_count() or 1)) as pool:
        for i, key in enumerate(pool.map(_render, [(c, workdir) for c in todo]), 1):
            print(f"rendered {i}/{len(todo)}: {key}", file=sys.stderr, flush=True)
    print(f"rendering took {time.perf_counter() - t0:.0f} s", file=sys.stderr)
    rows = []
    for case in todo:
        for name in ESTIMATORS:
            s = replay(workdir / case.key, workdir / f"{case.key}.{name}.tum", estimator=name)
            rows.append({"case": case.key, "scenario": case.scenario, "texture": case.texture,
                         "resolution": f"{case.width}x{case.height}", "estimator": name, **s})  # fmt: skip
            print(f"{case.key:42s} {name:9s} {s['ms_per_frame']:7.3f} ms/frame  end {s['end_err_pct']:8.3f} %"
                  f"  yaw {s['yaw_err_deg']:+8.3f}°", file=sys.stderr, flush=True)  # fmt: skip
    # Whole-process comparison: `robotd replay` against a plain script of the paper's method, same recording.
    longest = max((c for c in todo if c.width == 320), key=lambda c: len((workdir / c.key / "frames.csv").read_text()))
    rec = workdir / longest.key
    robotd_cmd = [sys.executable, "-m", "robotd.cli", "replay", str(rec), "--out", str(workdir / "wall.tum")]
    paper_cmd = [sys.executable, str(REPO / "tools" / "paper_ksigma.py"), str(rec)]
    wall = {"recording": longest.key, "robotd_replay_s": _wall(robotd_cmd), "paper_script_s": _wall(paper_cmd)}
    wall["ratio"] = round(wall["robotd_replay_s"] / wall["paper_script_s"], 3)
    return {
        "date": dt.date.today().isoformat(),
        "machine": f"{platform.machine()} {platform.processor() or ''} python {platform.python_version()} "
        f"opencv {cv2.__version__}".strip(),
        "rows": rows,
        "wall": wall,
    }


def summarise(result: dict) -> list[dict]:
    out = []
    rows = result["rows"]
    for res in sorted({r["resolution"] for r in rows}, key=lambda r: int(r.split("x")[0])):
        base = [r for r in rows if r["resolution"] == res and r["estimator"] == "baseline"]
        base_ms = statistics.mean(r["ms_per_frame"] for r in base)
        for name in ESTIMATORS:
            sel = [r for r in rows if r["resolution"] == res and r["estimator"] == name]
            ms = statistics.mean(r["ms_per_frame"] for r in sel)
            errs = [r["end_err_pct"] for r in sel]
            out.append({
                "resolution": res,
                "estimator": name,
                "drives": len(sel),
                "ms_per_frame": round(ms, 3),
                "speedup_vs_baseline": round(base_ms / ms, 1),
                "end_err_pct_median": round(statistics.median(errs), 3),
                "end_err_pct_max": round(max(errs), 3),
                "yaw_err_deg_max": round(max(abs(r["yaw_err_deg"]) for r in sel), 3),
            })  # fmt: skip
    return out


def markdown(result: dict) -> str:
    lines = [
        f"Measured {result['date']} on {result['machine']}, one core (cv2.setNumThreads(1)); every effect on;"
        f" textures not tuned on.",
        "",
        "| resolution | estimator | drives | ms/frame | × faster than baseline | end error % (median) |"
        " end error % (worst) | final yaw error ° (worst) |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for s in summarise(result):
        lines.append(
            f"| {s['resolution']} | {s['estimator']} | {s['drives']} | {s['ms_per_frame']} |"
            f" {s['speedup_vs_baseline']} | {s['end_err_pct_median']} | {s['end_err_pct_max']} |"
            f" {s['yaw_err_deg_max']} |"
        )
    lines += ["", "| drive | texture | resolution | keyframe end error % | yaw error ° | ksigma end error % |"
              " baseline end error % |", "|---|---|---|---|---|---|---|"]  # fmt: skip
    by = {(r["case"], r["estimator"]): r for r in result["rows"]}
    for case in dict.fromkeys(r["case"] for r in result["rows"]):
        k, ks, b = by[(case, "keyframe")], by[(case, "ksigma")], by[(case, "baseline")]
        lines.append(
            f"| {k['scenario']} ({k['path_m']:.2f} m) | {k['texture']} | {k['resolution']} | {k['end_err_pct']} |"
            f" {k['yaw_err_deg']} | {ks['end_err_pct']} | {b['end_err_pct']} |"
        )
    w = result["wall"]
    lines += [
        "",
        f"Whole process on {w['recording']}: `robotd replay` {w['robotd_replay_s']:.2f} s, plain script of the"
        f" paper's method (tools/paper_ksigma.py) {w['paper_script_s']:.2f} s: ratio {w['ratio']}.",
    ]
    return "\n".join(lines)


def main(args: argparse.Namespace) -> int:
    if args.workdir:
        workdir = Path(args.workdir)
        workdir.mkdir(parents=True, exist_ok=True)
        result = run(args.quick, workdir)
    else:
        with tempfile.TemporaryDirectory(prefix="robotd-bench-") as tmp:
            result = run(args.quick, Path(tmp))
    if args.markdown:
        print(markdown(result))
    else:
        print(json.dumps({"date": result["date"], "summary": summarise(result), "wall": result["wall"]}))
    return 0
