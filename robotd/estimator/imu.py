"""An IMU reading and the IMU's mount: the types the odometry, the recordings and the drivers share.

Readings stay in the IMU's own axes everywhere they are stored or sent (imu.csv, the drivers, the worker); the
mount turns them into the base frame (REP-103: x forward, y left, z up) where they are used.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np


class ImuSample(NamedTuple):
    t_ns: int  # CLOCK_MONOTONIC, the clock of the frames and the encoder
    gyro: tuple[float, float, float]  # angular rate, rad/s, IMU axes
    accel: tuple[float, float, float]  # specific force, m/s², IMU axes


def mount_rotation(roll_rad: float, pitch_rad: float, yaw_rad: float) -> np.ndarray:
    """R (3×3) with v_base = R @ v_imu, for the IMU's axes given as ZYX Euler angles relative to the base frame."""
    cr, sr = math.cos(roll_rad), math.sin(roll_rad)
    cp, sp = math.cos(pitch_rad), math.sin(pitch_rad)
    cy, sy = math.cos(yaw_rad), math.sin(yaw_rad)
    rz = np.array([[cy, -sy, 0.0], [sy, cy, 0.0], [0.0, 0.0, 1.0]])
    ry = np.array([[cp, 0.0, sp], [0.0, 1.0, 0.0], [-sp, 0.0, cp]])
    rx = np.array([[1.0, 0.0, 0.0], [0.0, cr, -sr], [0.0, sr, cr]])
    return rz @ ry @ rx
