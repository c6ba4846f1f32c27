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
import numpy as np

from robotd.errors import EXIT_USAGE
from robotd.estimator.flow import ESTIMATORS
from robotd.offline.replay import replay
from robotd.sim.simulate import SimSpec, simulate

TUNED_ON = ("gravel", "grass", "chelsea", "coins")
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
        return f"{self.scenario}_{self.texture}_{self.width}x{self.height}_{self.fps:g}fps_s{self.seed}"

    @property
    def mode(self) -> str:
        return f"{self.width}x{self.height} @ {self.fps:g} fps"

    def spec(self) -> SimSpec:
        base = SimSpec(self.scenario, self.width, self.height, self.fps, (self.texture,), self.seed)
        return base.with_all_effects()


# The stock camera stack's rate (the OV5647's 640×480 mode, config.yaml's default), beside a patched kernel's 120.
STOCK_FPS = 58.92


def cases(quick: bool) -> list[Case]:
    if quick:
        return [Case("straight-1m", "brick", 320, 240, 120.0, 1), Case("circle", "moon", 320, 240, 120.0, 2),
                Case("circle", "moon", 320, 240, STOCK_FPS, 2)]  # fmt: skip
    qvga_scenarios = ["straight-1m", "straight-3m", "straight-5m", "there-and-back", "circle", "s-curve", "square"]
    out = [Case(s, HELD_OUT[i % len(HELD_OUT)], 320, 240, 120.0, 10 + i) for i, s in enumerate(qvga_scenarios)]
    # The same drives at the stock rate: the floor moves twice as far a frame.
    out += [Case(s, HELD_OUT[i % len(HELD_OUT)], 320, 240, STOCK_FPS, 10 + i) for i, s in enumerate(qvga_scenarios)]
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
            s = replay(workdir / case.key, workdir / f"{case.key}.{name}.tum", estimator=name, fusion=False)
            rows.append({"case": case.key, "scenario": case.scenario, "texture": case.texture,
                         "resolution": f"{case.width}x{case.height}", "fps": case.fps, "mode": case.mode,
                         "estimator": name, **s})  # fmt: skip
            print(f"{case.key:42s} {name:9s} {s['ms_per_frame']:7.3f} ms/frame  end {s['end_err_pct']:8.3f} %"
                  f"  yaw {s['yaw_err_deg']:+8.3f}°", file=sys.stderr, flush=True)  # fmt: skip
    # Whole-process comparison: `robotd replay` against a plain script of the paper's method, same recording.
    longest = max((c for c in todo if c.width == 320), key=lambda c: len((workdir / c.key / "frames.csv").read_text()))
    rec = workdir / longest.key
    robotd_cmd = [sys.executable, "-m", "robotd.cli", "replay", str(rec), "--out", str(workdir / "wall.tum")]
    paper_cmd = [sys.executable, str(Path(__file__).with_name("paper_ksigma.py")), str(rec)]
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
    # One line per estimator and camera mode (size and frame rate: 58.92 fps is the stock camera stack's).
    modes = sorted({(r["resolution"], r.get("fps", 0.0)) for r in rows}, key=lambda m: (int(m[0].split("x")[0]), m[1]))
    for res, fps in modes:
        here = [r for r in rows if r["resolution"] == res and r.get("fps", 0.0) == fps]
        base = [r for r in here if r["estimator"] == "baseline"]
        base_ms = statistics.mean(r["ms_per_frame"] for r in base)
        for name in ESTIMATORS:
            sel = [r for r in here if r["estimator"] == name]
            ms = statistics.mean(r["ms_per_frame"] for r in sel)
            errs = [r["end_err_pct"] for r in sel]
            out.append({
                "resolution": res,
                "fps": fps,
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
        "| resolution | fps | estimator | drives | ms/frame | × faster than baseline | end error % (median) |"
        " end error % (worst) | final yaw error ° (worst) |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    for s in summarise(result):
        lines.append(
            f"| {s['resolution']} | {s['fps']:g} | {s['estimator']} | {s['drives']} | {s['ms_per_frame']} |"
            f" {s['speedup_vs_baseline']} | {s['end_err_pct_median']} | {s['end_err_pct_max']} |"
            f" {s['yaw_err_deg_max']} |"
        )
    lines += ["", "| drive | texture | mode | keyframe end error % | yaw error ° | ksigma end error % |"
              " baseline end error % |", "|---|---|---|---|---|---|---|"]  # fmt: skip
    by = {(r["case"], r["estimator"]): r for r in result["rows"]}
    for case in dict.fromkeys(r["case"] for r in result["rows"]):
        k, ks, b = by[(case, "keyframe")], by[(case, "ksigma")], by[(case, "baseline")]
        lines.append(
            f"| {k['scenario']} ({k['path_m']:.2f} m) | {k['texture']} | {k['mode']} | {k['end_err_pct']} |"
            f" {k['yaw_err_deg']} | {ks['end_err_pct']} | {b['end_err_pct']} |"
        )
    w = result["wall"]
    lines += [
        "",
        f"Whole process on {w['recording']}: `robotd replay` {w['robotd_replay_s']:.2f} s, plain script of the"
        f" paper's method (robotd/bench/paper_ksigma.py) {w['paper_script_s']:.2f} s: ratio {w['ratio']}.",
    ]
    return "\n".join(lines)


# ---------------------------------------------------------------------------------------------------------------
# The ARES paper's Table 4: straight drives of 1, 3 and 5 m, repeated, path length in pixels.


def _table4_drive(args: tuple[str, int, Path]) -> dict:
    from robotd import recording
    from robotd.estimator.flow.meanflow import KSIGMA, MeanFlow

    scenario, seed, root = args
    texture = HELD_OUT[seed % len(HELD_OUT)]
    out = root / f"t4_{scenario}_{seed}"
    if not (out / "truth.tum").exists():
        simulate(out, SimSpec(scenario, textures=(texture,), seed=seed).with_all_effects())
    rec = recording.load(out)
    paper = MeanFlow(rec.camera, KSIGMA, "ksigma")
    for i in range(len(rec)):
        paper.step(np.array(rec.frames[i]), int(rec.t_ns[i]))
    ours = replay(out, root / f"t4_{scenario}_{seed}.tum")
    # Image down is forward and image right is the robot's right: the paper's X is along the drive.
    return {
        "scenario": scenario,
        "x_px": float(paper.pixels[1]),
        "y_px": float(-paper.pixels[0]),
        "path_m": ours["path_m"],
        "ksigma_x_m": paper.position_m[0],
        "ours_err_pct": ours["end_err_pct"],
    }


def table4(reps: int, workdir: Path) -> str:
    cv2.setNumThreads(1)
    jobs = [(s, 1000 + 100 * k + r, workdir) for k, s in enumerate(("straight-1m", "straight-3m", "straight-5m"))
            for r in range(reps)]  # fmt: skip
    with ProcessPoolExecutor(max_workers=min(2, os.cpu_count() or 1)) as pool:
        rows = []
        for i, row in enumerate(pool.map(_table4_drive, jobs), 1):
            rows.append(row)
            print(f"table 4: {i}/{len(jobs)} drives", file=sys.stderr, flush=True)
    lines = [
        f"ARES Table 4 repeated in simulation ({reps} drives each, every effect on, 320×240, textures not tuned on),"
        f" {dt.date.today().isoformat()}:",
        "",
        "| path | ksigma X mean [px] | X std [px] | Y mean [px] | Y std [px] | ksigma length error % (mean ± std) |"
        " keyframe end error % (mean ± std) |",
        "|---|---|---|---|---|---|---|",
    ]
    for s in ("straight-1m", "straight-3m", "straight-5m"):
        sel = [r for r in rows if r["scenario"] == s]
        xs, ys = [r["x_px"] for r in sel], [r["y_px"] for r in sel]
        lerr = [100 * (r["ksigma_x_m"] - r["path_m"]) / r["path_m"] for r in sel]
        ours = [r["ours_err_pct"] for r in sel]
        lines.append(
            f"| {s[9:]} | {statistics.mean(xs):.1f} | {statistics.pstdev(xs):.2f} | {statistics.mean(ys):.2f} |"
            f" {statistics.pstdev(ys):.2f} | {statistics.mean(lerr):+.2f} ± {statistics.pstdev(lerr):.2f} |"
            f" {statistics.mean(ours):.3f} ± {statistics.pstdev(ours):.3f} |"
        )
    return "\n".join(lines)


def _print_daemon_rows(bench_daemon, rows: list[dict], markdown: bool) -> None:
    """The daemon bench's rows: JSON lines, or with --markdown the table (which goes to stderr otherwise)."""
    if not markdown:
        for row in rows:
            print(json.dumps(row))
    print(bench_daemon.table(rows), file=sys.stdout if markdown else sys.stderr)


def main(args: argparse.Namespace) -> int:
    if args.fusion:
        from robotd.bench import fusion as bench_fusion
        from robotd.bench.drives import catalogue

        drives = catalogue(args.drive_set)
        try:
            latency, encoder_latency = bench_fusion.latencies(args)
        except ValueError as e:
            print(f"robotd bench: {e}", file=sys.stderr)
            return EXIT_USAGE
        where = Path(args.workdir or tempfile.mkdtemp(prefix="robotd-bench-fusion-"))
        print(bench_fusion.main(where, drives, latency_ms=latency, encoder_latency_ms=encoder_latency))
        return 0
    if args.soak:
        from robotd.bench import daemon as bench_daemon

        # The 61 s patrol at 320×240 and 120 fps, played over and over for the minutes asked.
        spec = bench_daemon.DEFAULT_SPECS[0]
        loops = max(2, round(args.soak * 60 / 61))
        _print_daemon_rows(bench_daemon, bench_daemon.main(args.workdir, [spec], loops=loops), args.markdown)
        return 0
    if args.daemon:
        from robotd.bench import daemon as bench_daemon

        specs = bench_daemon.DEFAULT_SPECS[:1] if args.slow_subscriber else bench_daemon.DEFAULT_SPECS
        rows = bench_daemon.main(args.workdir, specs, slow_subscriber_ms=args.slow_subscriber or 0.0, ros2=args.ros2)
        _print_daemon_rows(bench_daemon, rows, args.markdown)
        return 0
    if args.table4:
        if args.workdir:
            Path(args.workdir).mkdir(parents=True, exist_ok=True)
            print(table4(args.reps, Path(args.workdir)))
        else:
            with tempfile.TemporaryDirectory(prefix="robotd-table4-") as tmp:
                print(table4(args.reps, Path(tmp)))
        return 0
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
