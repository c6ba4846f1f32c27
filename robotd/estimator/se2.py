"""SE(2): poses and motions as (x, y, yaw), their composition and Jacobians, and yaw ↔ quaternion.

Frames (see docs/estimator.md): the base frame has x forward, y left, z up, origin at the rear-axle centre on the
floor; yaw counter-clockwise.
"""

from __future__ import annotations

import math

import numpy as np

# SE(2): a pose or motion is (x, y, yaw); compose(a, b) is "b expressed in a's frame, then a".


def wrap_angle(a: float) -> float:
    """Angle folded into [-pi, pi)."""
    return (a + math.pi) % (2.0 * math.pi) - math.pi


def compose(a: tuple[float, float, float], b: tuple[float, float, float]) -> tuple[float, float, float]:
    """a ⊕ b: the pose b, given in the frame of pose a, expressed in a's parent frame."""
    ax, ay, ath = a
    c, s = math.cos(ath), math.sin(ath)
    return (ax + c * b[0] - s * b[1], ay + s * b[0] + c * b[1], wrap_angle(ath + b[2]))


def inverse(a: tuple[float, float, float]) -> tuple[float, float, float]:
    """The pose that undoes a: compose(a, inverse(a)) is the identity."""
    ax, ay, ath = a
    c, s = math.cos(ath), math.sin(ath)
    return (-c * ax - s * ay, s * ax - c * ay, wrap_angle(-ath))


def between(a: tuple[float, float, float], b: tuple[float, float, float]) -> tuple[float, float, float]:
    """The motion from a to b, in a's frame: compose(a, between(a, b)) == b."""
    return compose(inverse(a), b)


def compose_jacobians(a: tuple[float, float, float], b: tuple[float, float, float]) -> tuple[np.ndarray, np.ndarray]:
    """Jacobians of compose(a, b) with respect to a and to b, for covariance propagation."""
    _, _, ath = a
    c, s = math.cos(ath), math.sin(ath)
    ja = np.array([[1.0, 0.0, -s * b[0] - c * b[1]], [0.0, 1.0, c * b[0] - s * b[1]], [0.0, 0.0, 1.0]])
    jb = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
    return ja, jb


def yaw_to_quaternion(yaw: float) -> tuple[float, float, float, float]:
    """(qx, qy, qz, qw) of a rotation by yaw about z."""
    return (0.0, 0.0, math.sin(yaw / 2.0), math.cos(yaw / 2.0))


def rotation_to_quaternion(r: np.ndarray) -> tuple[float, float, float, float]:
    """(qx, qy, qz, qw) of a 3×3 rotation matrix (Shepperd's method: stable for every rotation)."""
    t = np.trace(r)
    if t > 0:
        s = 2.0 * math.sqrt(1.0 + t)
        return ((r[2, 1] - r[1, 2]) / s, (r[0, 2] - r[2, 0]) / s, (r[1, 0] - r[0, 1]) / s, 0.25 * s)
    i = int(np.argmax(np.diag(r)))
    j, k = (i + 1) % 3, (i + 2) % 3
    s = 2.0 * math.sqrt(1.0 + r[i, i] - r[j, j] - r[k, k])
    q = [0.0, 0.0, 0.0, (r[k, j] - r[j, k]) / s]
    q[i] = 0.25 * s
    q[j] = (r[j, i] + r[i, j]) / s
    q[k] = (r[k, i] + r[i, k]) / s
    return q[0], q[1], q[2], q[3]


def quaternion_to_yaw(qx: float, qy: float, qz: float, qw: float) -> float:
    """The yaw of a quaternion (its rotation about z; roll and pitch are ignored)."""
    return math.atan2(2.0 * (qw * qz + qx * qy), 1.0 - 2.0 * (qy * qy + qz * qz))
