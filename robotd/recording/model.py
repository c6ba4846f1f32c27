"""What a robotd-recording/1 holds: the format's constants and the streams a loaded recording hands out."""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from robotd.estimator.camera_model import CameraModel
from robotd.estimator.imu import ImuSample, mount_rotation
from robotd.estimator.wheel import WheelEncoder, shortest_step
from robotd.tum import Trajectory

FORMAT = "robotd-recording/1"
NPY_HEADER_BYTES = 128  # fixed, so the frame count can be rewritten in place while appending
MOUNT_KEYS = ("x_m", "y_m", "height_m", "pitch_rad", "yaw_rad")  # camera.mount in recording.yaml, all required
IMU_HEADER = ["t_ns", "gx", "gy", "gz", "ax", "ay", "az"]
IMU_MOUNT_KEYS = ("roll_rad", "pitch_rad", "yaw_rad")  # imu.mount in recording.yaml, all required


@dataclass(frozen=True)
class EncoderStream:
    """Encoder samples: t_ns (M,) int64 and the absolute positions as read, (M,) int64."""

    t_ns: np.ndarray
    position: np.ndarray
    info: WheelEncoder

    def unwrapped_counts(self) -> np.ndarray:
        """Signed cumulative counts from the first sample; steps are taken the short way round."""
        step = shortest_step(np.diff(self.position), self.info.counts_per_rev)
        return np.concatenate([[0], np.cumsum(step)])

    def distance_m(self) -> np.ndarray:
        return self.unwrapped_counts() * self.info.metres_per_count


@dataclass(frozen=True)
class ImuInfo:
    """The IMU's nominal sample rate and its axes relative to the base frame (REP-103, ZYX Euler angles)."""

    rate_hz: float = 200.0
    roll_rad: float = 0.0
    pitch_rad: float = 0.0
    yaw_rad: float = 0.0

    def rotation(self) -> np.ndarray:
        """R (3×3) with v_base = R @ v_imu."""
        return mount_rotation(self.roll_rad, self.pitch_rad, self.yaw_rad)


@dataclass(frozen=True)
class ImuStream:
    """IMU samples: t_ns (M,) int64, gyro (M, 3) rad/s and accel (M, 3) m/s², both float64 in the IMU's axes."""

    t_ns: np.ndarray
    gyro: np.ndarray
    accel: np.ndarray
    info: ImuInfo

    def __len__(self) -> int:
        return len(self.t_ns)


@dataclass(frozen=True)
class Recording:
    path: Path
    camera: CameraModel
    fps: float
    frames: np.ndarray  # (N, H, W) uint8, memory-mapped
    t_ns: np.ndarray  # (N,) int64
    encoder: EncoderStream | None
    truth: Trajectory | None
    metadata: dict[str, Any]
    imu: ImuStream | None = None

    def __len__(self) -> int:
        return len(self.t_ns)

    def wheel_by_frame(self) -> Iterator[list[tuple[int, int]]]:
        """For each frame in turn, the encoder samples (t_ns, position) taken since the previous frame and up
        to its own time: what a live daemon would have handed the odometry with that frame."""
        t = self.encoder.t_ns.tolist() if self.encoder is not None else []
        p = self.encoder.position.tolist() if self.encoder is not None else []
        j = 0
        for frame_t in self.t_ns.tolist():
            k = j
            while j < len(t) and t[j] <= frame_t:
                j += 1
            yield list(zip(t[k:j], p[k:j], strict=True))

    def imu_by_frame(self) -> Iterator[list[ImuSample]]:
        """For each frame in turn, the IMU samples taken since the previous frame and up to its own time (like
        wheel_by_frame); empty lists throughout when the recording has no IMU."""
        if self.imu is None:
            for _ in range(len(self.t_ns)):
                yield []
            return
        t = self.imu.t_ns.tolist()
        g = [tuple(r) for r in self.imu.gyro.tolist()]
        a = [tuple(r) for r in self.imu.accel.tolist()]
        j = 0
        for frame_t in self.t_ns.tolist():
            k = j
            while j < len(t) and t[j] <= frame_t:
                j += 1
            yield [ImuSample(t[i], g[i], a[i]) for i in range(k, j)]


# ---------------------------------------------------------------------------------------------------------------
# Reading
