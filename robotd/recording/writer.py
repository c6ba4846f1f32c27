"""Writing robotd-recording/1 frame by frame, so that long drives never sit in memory."""

from __future__ import annotations

import math
import os
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
import yaml

from robotd.estimator.camera_model import CameraModel
from robotd.estimator.wheel import WheelEncoder
from robotd.recording.model import FORMAT, IMU_HEADER, IMU_MOUNT_KEYS, MOUNT_KEYS, NPY_HEADER_BYTES, ImuInfo


def camera_to_yaml(camera: CameraModel, fps: float) -> dict:
    i, m = camera.intrinsics, camera.mount
    return {
        "width": camera.width,
        "height": camera.height,
        "fps": float(fps),
        "readout_s": float(camera.readout_s),
        "intrinsics": {"fx": i.fx, "fy": i.fy, "cx": i.cx, "cy": i.cy},
        "distortion": [float(v) for v in camera.distortion],
        "mount": {k: getattr(m, k) for k in MOUNT_KEYS},
    }


def _npy_header(count: int, height: int, width: int) -> bytes:
    body = repr({"descr": "|u1", "fortran_order": False, "shape": (count, height, width)}).encode("ascii")
    pad = NPY_HEADER_BYTES - 10 - len(body) - 1
    if pad < 0:
        raise ValueError("frame count too large for the fixed .npy header")
    return b"\x93NUMPY\x01\x00" + (NPY_HEADER_BYTES - 10).to_bytes(2, "little") + body + b" " * pad + b"\n"


class RecordingWriter:
    """Writes a recording frame by frame. Use as a context manager; close() is idempotent.

    frames.npy keeps a fixed-size header whose frame count is rewritten on every flush, so a recording cut off
    after a flush is valid up to that point.
    """

    def __init__(
        self,
        path: str | os.PathLike,
        camera: CameraModel,
        fps: float,
        *,
        encoder: WheelEncoder | None = None,
        imu: ImuInfo | None = None,
        metadata: dict[str, Any] | None = None,
    ) -> None:
        self.path = Path(path)
        self.path.mkdir(parents=True, exist_ok=True)
        self.camera = camera
        self.count = 0
        self._last_t: int | None = None
        self._last_enc_t: int | None = None
        self._last_imu_t: int | None = None
        doc: dict[str, Any] = {"format": FORMAT, "complete": False, "camera": camera_to_yaml(camera, fps)}
        if encoder is not None:
            doc["encoder"] = {"counts_per_rev": encoder.counts_per_rev, "wheel_diameter_m": encoder.wheel_diameter_m}
        if imu is not None:
            doc["imu"] = imu_to_yaml(imu)
        doc.update(metadata or {})
        self._doc = doc
        self._write_meta()
        self._frames = open(self.path / "frames.npy", "wb")  # noqa: SIM115 - closed in close()
        self._frames.write(_npy_header(0, camera.height, camera.width))
        self._times = open(self.path / "frames.csv", "w", encoding="utf-8")  # noqa: SIM115
        self._times.write("t_ns\n")
        self._encoder = None
        if encoder is not None:
            self._encoder = open(self.path / "encoder.csv", "w", encoding="utf-8")  # noqa: SIM115
            self._encoder.write("t_ns,position\n")
        self._imu = None
        if imu is not None:
            self._imu = open(self.path / "imu.csv", "w", encoding="utf-8")  # noqa: SIM115
            self._imu.write(",".join(IMU_HEADER) + "\n")
        self.closed = False

    def add_frame(self, frame: np.ndarray, t_ns: int) -> None:
        if frame.shape != (self.camera.height, self.camera.width) or frame.dtype != np.uint8:
            want = f"{self.camera.height}×{self.camera.width}"
            raise ValueError(f"frame must be uint8 {want}, got {frame.dtype} {frame.shape}")
        if self._last_t is not None and t_ns <= self._last_t:
            raise ValueError(f"frame timestamps must increase: {t_ns} after {self._last_t}")
        self._frames.write(np.ascontiguousarray(frame).data)
        self._times.write(f"{int(t_ns)}\n")
        self._last_t = int(t_ns)
        self.count += 1

    @property
    def has_encoder(self) -> bool:
        return self._encoder is not None

    def add_encoder(self, t_ns: int, position: int) -> None:
        if self._encoder is None:
            raise ValueError("this recording was opened without an encoder section")
        if self._last_enc_t is not None and t_ns <= self._last_enc_t:
            raise ValueError(f"encoder timestamps must increase: {t_ns} after {self._last_enc_t}")
        self._encoder.write(f"{int(t_ns)},{int(position)}\n")
        self._last_enc_t = int(t_ns)

    @property
    def has_imu(self) -> bool:
        return self._imu is not None

    def add_imu(self, t_ns: int, gyro: Sequence[float], accel: Sequence[float]) -> None:
        """One IMU sample: angular rate (rad/s) and specific force (m/s²), three each, in the IMU's axes."""
        if self._imu is None:
            raise ValueError("this recording was opened without an imu section")
        if self._last_imu_t is not None and t_ns <= self._last_imu_t:
            raise ValueError(f"imu timestamps must increase: {t_ns} after {self._last_imu_t}")
        values = [float(v) for v in gyro] + [float(v) for v in accel]
        if len(values) != 6 or not all(math.isfinite(v) for v in values):
            raise ValueError(f"imu sample must be three finite rates and three finite forces, got {gyro}, {accel}")
        self._imu.write(f"{int(t_ns)}," + ",".join(repr(v) for v in values) + "\n")
        self._last_imu_t = int(t_ns)

    def flush(self) -> None:
        """Makes everything written so far a valid recording on disk."""
        self._frames.flush()
        end = self._frames.tell()
        self._frames.seek(0)
        self._frames.write(_npy_header(self.count, self.camera.height, self.camera.width))
        self._frames.seek(end)
        self._frames.flush()
        self._times.flush()
        if self._encoder is not None:
            self._encoder.flush()
        if self._imu is not None:
            self._imu.flush()

    def _write_meta(self) -> None:
        # Written aside and renamed, so recording.yaml is never half written.
        tmp = self.path / "recording.yaml.tmp"
        tmp.write_text(yaml.safe_dump(self._doc, sort_keys=False), encoding="utf-8")
        os.replace(tmp, self.path / "recording.yaml")

    def close(self) -> None:
        if self.closed:
            return
        self.flush()
        self._frames.close()
        self._times.close()
        if self._encoder is not None:
            self._encoder.close()
        if self._imu is not None:
            self._imu.close()
        self._doc["complete"] = True
        self._write_meta()
        self.closed = True

    def __enter__(self) -> RecordingWriter:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()



def imu_to_yaml(info: ImuInfo) -> dict:
    return {"rate_hz": float(info.rate_hz), "mount": {k: float(getattr(info, k)) for k in IMU_MOUNT_KEYS}}
