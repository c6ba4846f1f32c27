#!/usr/bin/env python3
"""The fusion lab: the flow estimator once per recording, cached; then only the filter, in seconds.

    .venv/bin/python tools/fusion_lab.py [--set KEY=VALUE ...] [--no-imu] [--kinds K,K] [--no-mc] [--jobs N]
                                         [--json OUT.jsonl] [--check] [--root /work/drives] REC|tuning|heldout ...

The first run over a recording replays the flow (the real `Odometry` with fusion off, so the flow is built as
replay builds it) and pickles its FlowSteps beside the recording, with the flow's own time per frame, as
REC/flowsteps-<key>.pkl (the newest three keys kept, so that two checkouts can share the drives). The key is a
hash of the recording (recording.yaml, frames.csv, encoder.csv and imu.csv by content; frames.npy by size and
modification time), of robotd/estimator/flow/*.py, camera_model.py and se2.py, of KeyframeParams() and of the
OpenCV version: change any of them and the flow is run again.

Every run after that builds the real `Odometry` (fusion on, `FusionParams(**overrides)`, the recording's wheel,
`imu_rotation=rec.imu.info.rotation()` when the recording has an IMU and --no-imu is not given) and replaces its
`estimator` attribute by `CachedFlow`, whose step(frame, t_ns) hands back the cached FlowStep and whose reset()
rewinds. The frames, the encoder samples (rec.wheel_by_frame()) and the IMU samples (rec.imu_by_frame(), when
Odometry.step takes imu_samples) go in as in replay. Anything else the filter asks of the flow estimator is
passed to a real, idle one and reported (`flow_feedback`): the cache is faithful only while the flow does not
depend on the filter; `--check` runs the whole Odometry without the cache on each drive and reports the largest
pose difference.

Per drive: flow alone end and worst error along the drive (% of path: the worst position error over all frames
over the path length), fused end and worst, fused - flow (worst, percentage points), fused yaw end and worst,
NEES inside its 95 % band (robotd.bench.fusion's pose_nees and NEES_BAND; frames after the 10th), slip events,
frames without flow, and the filter's ms per frame (Odometry.step's CPU time, time.thread_time, less the cached
flow's; the flow's own, measured when it was cached, beside it). Drives run in
parallel processes, two at most. A set name (tuning, heldout, fresh) means its rendered drives under --root.
"""

from __future__ import annotations

import argparse
import ast
import hashlib
import inspect
import json
import math
import os
import pickle
import statistics
import sys
import time
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

import cv2
import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from robotd import recording  # noqa: E402
from robotd.bench.drives import DEFAULT_ROOT, SETS, catalogue, resolve  # noqa: E402
from robotd.bench.fusion import NEES_BAND, errors_along, pose_nees  # noqa: E402
from robotd.estimator.flow import KeyframeParams  # noqa: E402
from robotd.estimator.odometry import Odometry  # noqa: E402
from robotd.estimator.params import FusionParams  # noqa: E402
from robotd.offline.evaluate import relative_to_start, truth_at  # noqa: E402

CACHE = "flowsteps"  # REC/flowsteps-<key>.pkl
CACHE_KEEP = 3
CACHE_VERSION = 1
FLOW_SOURCES = [*sorted((ROOT / "robotd/estimator/flow").glob("*.py")),
                ROOT / "robotd/estimator/camera_model.py", ROOT / "robotd/estimator/se2.py"]  # fmt: skip


def flow_key(rec_path: Path) -> str:
    """Changes when the recording or the flow estimator does."""
    h = hashlib.sha256(f"v{CACHE_VERSION} cv2 {cv2.__version__} {KeyframeParams()!r}".encode())
    for src in FLOW_SOURCES:
        h.update(src.name.encode() + src.read_bytes())
    for name in ("recording.yaml", "frames.csv", "encoder.csv", "imu.csv"):
        p = rec_path / name
        h.update(name.encode() + (p.read_bytes() if p.exists() else b"-"))
    st = (rec_path / "frames.npy").stat()
    h.update(f"frames.npy {st.st_size} {st.st_mtime_ns}".encode())
    return h.hexdigest()


def _odometry(rec: recording.Recording, *, fusion: bool, overrides: dict | None = None,
              use_imu: bool = True) -> Odometry:  # fmt: skip
    """The Odometry as replay builds it, plus the IMU's mount when there is one and it is wanted."""
    kw: dict = {}
    if rec.encoder is not None:
        kw["wheel"] = rec.encoder.info
    if fusion and overrides:
        kw["fusion_params"] = FusionParams(**overrides)
    if fusion and use_imu and rec.imu is not None and "imu_rotation" in inspect.signature(Odometry).parameters:
        kw["imu_rotation"] = rec.imu.info.rotation()
    return Odometry(rec.camera, estimator="keyframe", fusion=fusion and rec.encoder is not None, **kw)


def flow_steps(rec_path: Path, rec: recording.Recording) -> tuple[list, float, bool]:
    """The cached FlowSteps of a recording (computed and cached when missing or stale), the flow's ms per frame,
    and whether they were computed now. One cache file per key, REC/flowsteps-<key>.pkl, so that two checkouts
    (the committed filter's and a work in progress) can share the drives; the newest CACHE_KEEP are kept."""
    key = flow_key(rec_path)
    cache = rec_path / f"{CACHE}-{key[:16]}.pkl"
    if cache.exists():
        try:
            with open(cache, "rb") as f:
                data = pickle.load(f)
            if data.get("key") == key:
                return data["steps"], data["flow_ms"], False
        except Exception:  # a broken cache is recomputed
            pass
    odo = _odometry(rec, fusion=False)
    steps, spent = [], 0.0
    frames, stamps = rec.frames, rec.t_ns.tolist()
    for i in range(len(rec)):
        frame = np.array(frames[i])
        t0 = time.thread_time()
        pose = odo.step(frame, stamps[i])
        spent += time.thread_time() - t0
        steps.append(pose.flow)
    flow_ms = 1e3 * spent / len(rec)
    tmp = cache.with_suffix(f".tmp{os.getpid()}")
    with open(tmp, "wb") as f:
        pickle.dump({"key": key, "steps": steps, "flow_ms": flow_ms}, f, protocol=pickle.HIGHEST_PROTOCOL)
    tmp.replace(cache)
    old = sorted(rec_path.glob(f"{CACHE}-*.pkl"), key=lambda p: p.stat().st_mtime, reverse=True)[CACHE_KEEP:]
    for p in old:
        p.unlink(missing_ok=True)
    return steps, flow_ms, True


class CachedFlow:
    """Stands in for the flow estimator: the cached FlowSteps in order; reset() rewinds."""

    def __init__(self, steps: list, real) -> None:
        object.__setattr__(self, "_steps", steps)
        object.__setattr__(self, "_real", real)
        object.__setattr__(self, "_i", 0)
        object.__setattr__(self, "spent", 0.0)
        object.__setattr__(self, "feedback", set())
        object.__setattr__(self, "name", getattr(real, "name", "keyframe"))

    def step(self, frame, t_ns: int, *args, **kwargs):
        t0 = time.thread_time()
        if args or kwargs:
            self.feedback.add("step(extra arguments)")
        f = self._steps[self._i]
        if f.t_ns != t_ns:
            raise RuntimeError(f"cached flow is for t_ns {f.t_ns}, asked for {t_ns}: stale cache?")
        object.__setattr__(self, "_i", self._i + 1)
        object.__setattr__(self, "spent", self.spent + time.thread_time() - t0)
        return f

    def reset(self) -> None:
        object.__setattr__(self, "_i", 0)

    def __getattr__(self, name: str):
        value = getattr(self._real, name)
        if callable(value):
            self.feedback.add(name)
        return value

    def __setattr__(self, name: str, value) -> None:
        self.feedback.add(f"set {name}")
        setattr(self._real, name, value)


def run_filter(rec: recording.Recording, steps: list, overrides: dict, use_imu: bool, fusion: bool = True,
               cached: bool = True) -> tuple[dict, np.ndarray]:  # fmt: skip
    """The Odometry over the recording with the cached flow (or, cached=False, the real one)."""
    odo = _odometry(rec, fusion=fusion, overrides=overrides, use_imu=use_imu)
    stand_in = None
    if cached:
        stand_in = CachedFlow(steps, odo.estimator)
        odo.estimator = stand_in
    odo.reset()
    takes_imu = "imu_samples" in inspect.signature(odo.step).parameters
    feed_imu = fusion and use_imu and takes_imu and rec.imu is not None
    wheel, imu = rec.wheel_by_frame(), rec.imu_by_frame()
    ref = relative_to_start(truth_at(rec.truth, rec.t_ns))
    n = len(rec)
    xy, yaw, poses = np.empty((n, 2)), np.empty(n), np.empty((n, 3))
    spent, inside, below, counted, invalid = 0.0, 0, 0, 0, 0
    frames, stamps = rec.frames, rec.t_ns.tolist()
    for i in range(n):
        frame = np.array(frames[i])
        enc = next(wheel)
        ims = next(imu)
        kw = {"imu_samples": ims} if feed_imu else {}
        t0 = time.thread_time()
        p = odo.step(frame, stamps[i], enc if odo.fusion else (), **kw)
        spent += time.thread_time() - t0
        xy[i], yaw[i] = (p.x_m, p.y_m), p.yaw_rad
        poses[i] = p.x_m, p.y_m, p.yaw_rad
        invalid += not p.flow.valid
        if fusion and i > 10:
            nees = pose_nees(p, ref, i)
            if nees is not None:
                counted += 1
                inside += NEES_BAND[0] <= nees <= NEES_BAND[1]
                below += nees < NEES_BAND[0]
    res = errors_along(xy, yaw, ref)
    filter_s = spent - (stand_in.spent if stand_in is not None else 0.0)
    res.update(
        {
            "fused": bool(odo.fusion),
            "imu": feed_imu,
            "slip_events": odo.slip_events,
            "frames_without_flow": invalid,
            "ms_per_frame": round(1e3 * filter_s / n, 4),
            "nees_steps": counted,
            "nees_inside": inside,
            "nees_below": below,
            "nees_in_band": round(inside / counted, 4) if counted else None,
            "flow_feedback": sorted(stand_in.feedback) if stand_in is not None else [],
        }
    )
    return res, poses


def lab_drive(args: tuple[str, dict, bool, bool]) -> dict:
    rec_path, overrides, use_imu, check = Path(args[0]), args[1], args[2], args[3]
    cv2.setNumThreads(1)
    rec = recording.load(rec_path)
    steps, flow_ms, computed = flow_steps(rec_path, rec)
    flow, _ = run_filter(rec, steps, overrides, use_imu, fusion=False)
    fused, fused_poses = run_filter(rec, steps, overrides, use_imu, fusion=True)
    row = {
        "drive": rec_path.name,
        "frames": len(rec),
        "path_m": flow["path_m"],
        "flow_end_pct": flow["end_pct"],
        "flow_worst_pct": flow["worst_pct"],
        "flow_yaw_worst_deg": flow["yaw_worst_deg"],
        "fused_end_pct": fused["end_pct"],
        "fused_worst_pct": fused["worst_pct"],
        "fused_minus_flow_pp": round(fused["worst_pct"] - flow["worst_pct"], 4),
        "yaw_end_deg": fused["yaw_end_deg"],
        "yaw_worst_deg": fused["yaw_worst_deg"],
        "nees_in_band": fused["nees_in_band"],
        "nees_steps": fused["nees_steps"],
        "nees_inside": fused["nees_inside"],
        "nees_below": fused["nees_below"],  # under the band: the covariance claims more error than there is
        "slip_events": fused["slip_events"],
        "frames_without_flow": fused["frames_without_flow"],
        "filter_ms": fused["ms_per_frame"],
        "flow_ms": round(flow_ms, 4),
        "imu": fused["imu"],
        "fused": fused["fused"],
        "flow_cached": not computed,
        "flow_feedback": fused["flow_feedback"],
    }
    if check:
        _, real = run_filter(rec, steps, overrides, use_imu, fusion=True, cached=False)
        d = np.abs(real - fused_poses)
        row["check_max_dpos_m"] = float(d[:, :2].max())
        row["check_max_dyaw_rad"] = float(d[:, 2].max())
    return row


def parse_overrides(items: list[str]) -> dict:
    out = {}
    for item in items:
        key, sep, text = item.partition("=")
        if not sep:
            raise SystemExit(f"--set wants KEY=VALUE, not {item!r}")
        try:
            value = ast.literal_eval(text)
        except (ValueError, SyntaxError):
            value = {"true": True, "false": False}.get(text.lower(), text)
        out[key.strip()] = value
    FusionParams(**out)  # fail now, with pydantic's message, rather than in every worker
    return out


def _table(rows: list[dict]) -> str:
    cols = [("drive", "drive"), ("frames", "frames"), ("flow_end_pct", "flow end %"),
            ("flow_worst_pct", "flow worst %"), ("fused_end_pct", "fused end %"), ("fused_worst_pct", "fused worst %"),
            ("fused_minus_flow_pp", "fused-flow pp"), ("yaw_end_deg", "yaw end °"), ("yaw_worst_deg", "yaw worst °"),
            ("nees_in_band", "NEES in band"), ("slip_events", "slips"), ("frames_without_flow", "no flow"),
            ("filter_ms", "filter ms"), ("flow_ms", "flow ms")]  # fmt: skip
    lines = ["| " + " | ".join(h for _, h in cols) + " |", "|" + "---|" * len(cols)]
    for r in rows:
        lines.append("| " + " | ".join("—" if r.get(k) is None else str(r[k]) for k, _ in cols) + " |")
    steps = sum(r["nees_steps"] for r in rows)
    if rows:
        seen = [r for r in rows if r["fused_minus_flow_pp"] is not None]
        lines.append("")
        lines.append(
            f"{len(rows)} drives: fused worst median {statistics.median(r['fused_worst_pct'] for r in rows):.4f} %, "
            f"max {max(r['fused_worst_pct'] for r in rows):.4f} %; flow worst median "
            f"{statistics.median(r['flow_worst_pct'] for r in rows):.4f} %; fused - flow (worst) max "
            f"{max(r['fused_minus_flow_pp'] for r in seen):+.4f} pp; NEES in band pooled "
            + (f"{100 * sum(r['nees_inside'] for r in rows) / steps:.1f} % of {steps} steps" if steps else "—")
            + f"; filter {statistics.mean(r['filter_ms'] for r in rows):.3f} ms/frame (mean)"
        )
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                 formatter_class=argparse.RawDescriptionHelpFormatter)  # fmt: skip
    ap.add_argument("recordings", nargs="+", help="recording directories, or a set name: tuning, heldout, fresh")
    ap.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE",
                    help="a FusionParams field (repeatable)")  # fmt: skip
    ap.add_argument("--no-imu", action="store_true", help="neither IMU samples nor the IMU's mount to the filter")
    ap.add_argument("--kinds", help="with a set name: only these kinds (comma-separated)")
    ap.add_argument("--no-mc", action="store_true", help="with a set name: leave out the Monte-Carlo repeats")
    ap.add_argument("--root", type=Path, default=DEFAULT_ROOT, help="where the sets are rendered")
    ap.add_argument("--jobs", type=int, default=2, help="drives at once (at most 2)")
    ap.add_argument("--json", type=Path, help="append the rows, one JSON object a line, to this file")
    ap.add_argument("--check", action="store_true", help="also run the real Odometry, uncached, and compare")
    args = ap.parse_args(argv)
    overrides = parse_overrides(args.overrides)
    paths: list[Path] = []
    for item in args.recordings:
        if item in SETS:
            if item != "tuning":
                print(f"fusion_lab: {item} drives are for reported figures only; do not tune on them",
                      file=sys.stderr)  # fmt: skip
            kinds = set(args.kinds.split(",")) if args.kinds else None
            keep = {d.name for d in catalogue(item) if (kinds is None or d.kind in kinds) and not (args.no_mc and d.mc)}
            paths += [p for p in resolve(item, args.root) if p.name in keep]
        else:
            paths += resolve(item)
    if not paths:
        print("fusion_lab: no rendered drives", file=sys.stderr)
        return 1
    jobs = [(str(p), overrides, not args.no_imu, args.check) for p in paths]
    t0 = time.perf_counter()
    rows = []
    with ProcessPoolExecutor(max(1, min(2, args.jobs, len(jobs)))) as pool:
        for row in pool.map(lab_drive, jobs):
            rows.append(row)
            print(json.dumps(row), file=sys.stderr, flush=True)
    if args.json:
        with open(args.json, "a", encoding="utf-8") as f:
            for r in rows:
                f.write(json.dumps({**r, "overrides": overrides, "no_imu": args.no_imu}) + "\n")
    print(_table(rows))
    fb = sorted({x for r in rows for x in r["flow_feedback"]})
    if fb:
        print(f"WARNING: the filter used the flow estimator beyond step/reset ({', '.join(fb)}): the cache may "
              "not reproduce a replay; run with --check")  # fmt: skip
    print(f"({len(rows)} drives in {time.perf_counter() - t0:.1f} s; overrides {overrides or 'none'}"
          f"{'; no IMU' if args.no_imu else ''})")  # fmt: skip
    if any(math.isnan(r["fused_worst_pct"]) for r in rows):
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
