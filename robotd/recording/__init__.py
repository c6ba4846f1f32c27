"""The robotd-recording/1 format: a directory with recording.yaml, frames.npy, frames.csv and optionally
encoder.csv, imu.csv and truth.tum. See the README for the exact layout.

imu.csv (optional) has the header `t_ns,gx,gy,gz,ax,ay,az`: angular rate in rad/s and specific force in m/s² in
the IMU's own axes, t_ns on the frames' and encoder's clock. With it, recording.yaml has
`imu: {rate_hz: 200.0, mount: {roll_rad: 0.0, pitch_rad: 0.0, yaw_rad: 0.0}}`, the IMU's axes relative to the
base frame (REP-103: x forward, y left, z up; base = R_z(yaw) R_y(pitch) R_x(roll) · imu); one without the
other is an error.

The reader checks everything it can before any frame is used and reports the first problem as one sentence
naming the file; the writer appends frames so that long drives never sit in memory.
"""

from robotd.recording.model import (
    FORMAT,
    IMU_HEADER,
    IMU_MOUNT_KEYS,
    MOUNT_KEYS,
    NPY_HEADER_BYTES,
    EncoderStream,
    ImuInfo,
    ImuSample,
    ImuStream,
    Recording,
)
from robotd.recording.reader import camera_from_yaml, imu_from_yaml, load
from robotd.recording.writer import RecordingWriter, camera_to_yaml, imu_to_yaml

__all__ = [
    "FORMAT",
    "IMU_HEADER",
    "IMU_MOUNT_KEYS",
    "MOUNT_KEYS",
    "NPY_HEADER_BYTES",
    "EncoderStream",
    "ImuInfo",
    "ImuSample",
    "ImuStream",
    "Recording",
    "RecordingWriter",
    "camera_from_yaml",
    "camera_to_yaml",
    "imu_from_yaml",
    "imu_to_yaml",
    "load",
]
