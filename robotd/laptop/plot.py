"""`robotd plot` and `robotd listen --plot`: a trajectory picture that reads at a glance, drawn headless.

Left, the path on the floor (metres, equal axes, start ● end ■), against truth when given. Right, the position
error over distance travelled (with truth) or the distance travelled over time (without), and the yaw over time.
"""

from __future__ import annotations

import math
import os
from pathlib import Path

import numpy as np

from robotd.errors import OutputError, Unavailable
from robotd.offline.evaluate import relative_to_start, truth_at
from robotd.tum import Trajectory


def _pyplot():
    try:
        import matplotlib
    except ImportError:
        raise Unavailable("plots need matplotlib: pip install 'robotd[laptop]'") from None
    matplotlib.use("Agg")  # headless: no screen on a robot or a CI machine
    import matplotlib.pyplot as plt

    return plt


def _distance(xy: np.ndarray) -> np.ndarray:
    return np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(xy, axis=0), axis=1))])


def plot(out: Path, tracks: dict[str, Trajectory], truth: Trajectory | None = None, title: str = "") -> Path:
    """Writes the picture to out (PNG), atomically: a viewer refreshing it never sees half a file."""
    plt = _pyplot()
    fig = plt.figure(figsize=(12, 6.5), layout="constrained")
    grid = fig.add_gridspec(2, 2, width_ratios=(1.15, 1))
    floor, top, bottom = fig.add_subplot(grid[:, 0]), fig.add_subplot(grid[0, 1]), fig.add_subplot(grid[1, 1])
    colours = plt.rcParams["axes.prop_cycle"].by_key()["color"]
    t0 = min(int(tr.t_ns[0]) for tr in tracks.values())
    worst, best = 0.0, math.inf
    for i, (name, tr) in enumerate(tracks.items()):
        c = colours[i % len(colours)]
        t = (tr.t_ns - t0) / 1e9
        floor.plot(tr.xy[:, 0], tr.xy[:, 1], color=c, lw=1.6, label=name)
        floor.plot(*tr.xy[0], "o", color=c, ms=6)
        floor.plot(*tr.xy[-1], "s", color=c, ms=6)
        bottom.plot(t, np.degrees(np.unwrap(tr.yaw)), color=c, lw=1.4, label=name)
        if truth is not None:
            ref = relative_to_start(truth_at(truth, tr.t_ns))
            err = np.linalg.norm(tr.xy - ref.xy, axis=1)
            travelled = _distance(ref.xy)
            pct = 100.0 * err[-1] / travelled[-1] if travelled[-1] > 0 else math.nan
            worst = max(worst, float(err.max()))
            best = min(best, float(err[len(err) // 10 :].max()))
            top.plot(travelled, np.maximum(1000.0 * err, 1e-3), color=c, lw=1.4,
                     label=f"{name}: end {1000 * err[-1]:.1f} mm = {pct:.2f} % of {travelled[-1]:.2f} m")  # fmt: skip
        else:
            top.plot(t, _distance(tr.xy), color=c, lw=1.4, label=name)
    if truth is not None:
        first = next(iter(tracks.values()))
        ref = relative_to_start(truth_at(truth, first.t_ns))
        floor.plot(ref.xy[:, 0], ref.xy[:, 1], "k--", lw=1.0, label="truth")
        bottom.plot((first.t_ns - t0) / 1e9, np.degrees(ref.yaw), "k--", lw=1.0, label="truth")
        top.set(xlabel="distance travelled [m]", ylabel="position error [mm]", title="error over distance")
        if worst > 30 * best > 0:  # estimators far apart: a log axis keeps the good one readable
            top.set_yscale("log")
    else:
        top.set(xlabel="time [s]", ylabel="distance travelled [m]", title="distance travelled")
    floor.set(xlabel="x [m] (start heading)", ylabel="y [m] (left)", title=title or "trajectory on the floor")
    floor.set_aspect("equal", adjustable="datalim")
    bottom.set(xlabel="time [s]", ylabel="yaw [°]", title="yaw")
    for ax in (floor, top, bottom):
        ax.grid(True, alpha=0.3)
        ax.legend(fontsize=8, loc="best")
    out = Path(out)
    tmp = out.with_name(f".{out.name}.tmp")
    try:
        fig.savefig(tmp, dpi=110, format="png")
        os.replace(tmp, out)
    except OSError as e:
        tmp.unlink(missing_ok=True)  # never leave the half-way file behind
        raise OutputError(f"cannot write {out}: {e.strerror or e}; name a PNG file in a writable directory") from None
    finally:
        plt.close(fig)
    return out
