"""TUM trajectory files: one pose a line, `t x y z qx qy qz qw`, t in seconds.

Times are written from integer nanoseconds with exactly nine decimals, never through a float, so a pose's
timestamp survives a round trip to the nanosecond.
"""

from __future__ import annotations

from collections.abc import Iterable
from dataclasses import dataclass
from decimal import Decimal, InvalidOperation
from pathlib import Path
from typing import TextIO

import numpy as np

from robotd.errors import TrajectoryError
from robotd.estimator.se2 import quaternion_to_yaw, yaw_to_quaternion


def format_time(t_ns: int) -> str:
    """Seconds with nine decimals from integer nanoseconds (exact)."""
    sign = "-" if t_ns < 0 else ""
    t = abs(int(t_ns))
    return f"{sign}{t // 1_000_000_000}.{t % 1_000_000_000:09d}"


def parse_time(text: str) -> int:
    """Integer nanoseconds from a decimal seconds string (exact for up to nine decimals)."""
    return int((Decimal(text) * 1_000_000_000).to_integral_value())


def format_pose(t_ns: int, x: float, y: float, yaw: float) -> str:
    qx, qy, qz, qw = yaw_to_quaternion(yaw)
    return f"{format_time(t_ns)} {x:.6f} {y:.6f} 0.000000 {qx:.9f} {qy:.9f} {qz:.9f} {qw:.9f}\n"


class TumWriter:
    """Writes poses as they come, flushing each line, so an interrupted run keeps what it wrote."""

    def __init__(self, out: TextIO) -> None:
        self._out = out

    def write(self, t_ns: int, x: float, y: float, yaw: float) -> None:
        self._out.write(format_pose(t_ns, x, y, yaw))


@dataclass(frozen=True)
class Trajectory:
    """Planar poses: t_ns (N,) int64, xy (N, 2) metres, yaw (N,) radians."""

    t_ns: np.ndarray
    xy: np.ndarray
    yaw: np.ndarray

    def __len__(self) -> int:
        return len(self.t_ns)

    def path_length(self) -> float:
        return float(np.sum(np.linalg.norm(np.diff(self.xy, axis=0), axis=1))) if len(self) > 1 else 0.0


def write_tum(path: Path, t_ns: Iterable[int], xy: np.ndarray, yaw: np.ndarray) -> None:
    with open(path, "w", encoding="utf-8") as f:
        for t, (x, y), th in zip(t_ns, np.asarray(xy), np.asarray(yaw), strict=True):
            f.write(format_pose(int(t), float(x), float(y), float(th)))


def read_tum(path: Path) -> Trajectory:
    """Reads a TUM file (comments with # allowed); raises TrajectoryError with the line at fault."""
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise TrajectoryError(f"{path}: no such trajectory file") from None
    except (OSError, UnicodeDecodeError) as e:
        raise TrajectoryError(f"{path}: cannot read it ({e})") from None
    ts, xy, yaw = [], [], []
    for lineno, line in enumerate(text.splitlines(), start=1):
        line = line.strip()
        if not line or line.startswith("#"):
            continue
        fields = line.split()
        if len(fields) != 8:
            raise TrajectoryError(f"{path} line {lineno}: expected 8 fields 't x y z qx qy qz qw', got {len(fields)}")
        try:
            t = parse_time(fields[0])
            x, y, _z, qx, qy, qz, qw = (float(v) for v in fields[1:])
        except (ValueError, InvalidOperation):
            raise TrajectoryError(f"{path} line {lineno}: not a number in {line!r}") from None
        ts.append(t)
        xy.append((x, y))
        yaw.append(quaternion_to_yaw(qx, qy, qz, qw))
    if not ts:
        raise TrajectoryError(f"{path}: holds no poses")
    return Trajectory(np.array(ts, dtype=np.int64), np.array(xy, dtype=np.float64), np.array(yaw))
