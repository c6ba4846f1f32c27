"""Accuracy of an estimated trajectory against truth, in the terms the issues and the papers use."""

from __future__ import annotations

import math

import numpy as np

from robotd.estimator.se2 import between, wrap_angle
from robotd.tum import Trajectory


def relative_to_start(tr: Trajectory) -> Trajectory:
    """The trajectory expressed in its own first pose, so it starts at x = y = yaw = 0 like an estimate."""
    x0, y0, th0 = float(tr.xy[0, 0]), float(tr.xy[0, 1]), float(tr.yaw[0])
    c, s = math.cos(th0), math.sin(th0)
    d = tr.xy - (x0, y0)
    xy = np.column_stack([c * d[:, 0] + s * d[:, 1], -s * d[:, 0] + c * d[:, 1]])
    return Trajectory(tr.t_ns, xy, np.unwrap(tr.yaw - th0))


def truth_at(truth: Trajectory, t_ns: np.ndarray) -> Trajectory:
    """Truth at the estimate's timestamps (exact where they match, linear in between)."""
    t = np.asarray(t_ns, dtype=np.int64)
    if np.array_equal(truth.t_ns, t):
        return truth
    tt = (truth.t_ns - truth.t_ns[0]).astype(np.float64)
    q = (t - truth.t_ns[0]).astype(np.float64)
    xy = np.column_stack([np.interp(q, tt, truth.xy[:, 0]), np.interp(q, tt, truth.xy[:, 1])])
    return Trajectory(t, xy, np.interp(q, tt, np.unwrap(truth.yaw)))


def compare(est: Trajectory, truth: Trajectory) -> dict[str, float]:
    """end_err_pct (final position error / path length × 100), rms_m, yaw_err_deg (final), path_m."""
    ref = relative_to_start(truth_at(truth, est.t_ns))
    path = ref.path_length()
    err = np.linalg.norm(est.xy - ref.xy, axis=1)
    end = float(err[-1])
    final = between((float(ref.xy[-1, 0]), float(ref.xy[-1, 1]), float(ref.yaw[-1])),
                    (float(est.xy[-1, 0]), float(est.xy[-1, 1]), float(est.yaw[-1])))  # fmt: skip
    return {
        "path_m": round(path, 4),
        "end_err_m": round(end, 6),
        "end_err_pct": round(100.0 * end / path, 4) if path > 0 else float("nan"),
        "rms_m": round(float(np.sqrt(np.mean(err**2))), 6),
        "yaw_err_deg": round(math.degrees(wrap_angle(final[2])), 4),
    }
