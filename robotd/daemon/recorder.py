"""`robotd record` on the daemon's side: a thread that copies frames out of the worker's ring, with the wheel
and IMU samples that came with them, into a robotd-recording/1 directory (imu.csv and the recording.yaml imu
section when the daemon has an IMU).

The camera keeps one owner (the capture thread); the recorder reads the same ring slots the flow worker reads,
seqlock-checked, so a recorder that falls a whole ring behind loses frames (counted) rather than slowing the
capture. Frames are appended and the writer flushes twice a second, and the recording says `complete: false`
until it is closed, so one cut off by a crash is still readable up to its last whole frame.
"""

from __future__ import annotations

import queue
import threading
import time
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from robotd.daemon.ring import FrameRing
from robotd.estimator.camera_model import CameraModel
from robotd.estimator.imu import ImuSample
from robotd.estimator.wheel import WheelEncoder
from robotd.recording import ImuInfo, RecordingWriter

FLUSH_EVERY_S = 0.5


class Recorder:
    """Started by the control socket, fed by the capture thread through offer(), stopped by stop()."""

    def __init__(self, path: Path, ring: FrameRing, camera: CameraModel, fps: float, *,
                 encoder: WheelEncoder | None, duration_s: float | None, metadata: dict,
                 imu: ImuInfo | None = None) -> None:  # fmt: skip
        # Opening the writer here, on the caller's thread, reports a path it cannot create at once.
        self._writer = RecordingWriter(path, camera, fps, encoder=encoder, imu=imu, metadata=metadata)
        self.path = path
        self._ring = ring
        self._duration_ns = None if duration_s is None else int(duration_s * 1e9)
        self._queue: queue.SimpleQueue[tuple[int, Sequence[tuple[int, int]], Sequence[ImuSample]] | None] = (
            queue.SimpleQueue())  # fmt: skip
        self._frame = np.empty((camera.height, camera.width), np.uint8)
        self.frames = 0
        self.lost = 0
        self.encoder_samples = 0
        self.imu_samples = 0
        self.imu_out_of_order = 0  # IMU samples not after the one before them: left out (the format needs order)
        self.error: str | None = None
        self.done = threading.Event()
        self._stopping = False
        self._thread = threading.Thread(target=self._run, name="robotd-recorder", daemon=True)
        self._thread.start()

    def offer(self, seq: int, wheel: Sequence[tuple[int, int]], imu: Sequence[ImuSample] = ()) -> None:
        """Capture thread: frame seq is in the ring, with the wheel and IMU samples taken since the previous one."""
        if not self._stopping:
            self._queue.put((seq, wheel, imu))

    def stop(self) -> None:
        self._stopping = True
        self._queue.put(None)

    def wait(self, timeout_s: float) -> bool:
        return self.done.wait(timeout_s)

    def summary(self) -> dict:
        s = {"path": str(self.path), "frames": self.frames, "frames_lost": self.lost,
             "encoder_samples": self.encoder_samples, "error": self.error}  # fmt: skip
        if self._writer.has_imu:
            s["imu_samples"] = self.imu_samples
            if self.imu_out_of_order:
                s["imu_out_of_order"] = self.imu_out_of_order
        return s

    def _run(self) -> None:
        w = self._writer
        first_t: int | None = None
        last_imu_t: int | None = None
        last_flush = time.monotonic()
        try:
            while True:
                item = self._queue.get()
                if item is None:
                    break
                seq, wheel, imu = item
                got = self._ring.read(seq, self._frame)
                if w.has_encoder:
                    for t_ns, position in wheel:  # kept even when the frame was lost: the distance stays right
                        w.add_encoder(t_ns, position)
                        self.encoder_samples += 1
                if w.has_imu:
                    for sample in imu:  # kept when the frame was lost, like the wheel's
                        if last_imu_t is not None and sample.t_ns <= last_imu_t:
                            self.imu_out_of_order += 1
                            continue
                        w.add_imu(sample.t_ns, sample.gyro, sample.accel)
                        last_imu_t = sample.t_ns
                        self.imu_samples += 1
                if got is None:
                    self.lost += 1
                    continue
                t_ns = got[0]
                first_t = t_ns if first_t is None else first_t
                if self._duration_ns is not None and t_ns - first_t >= self._duration_ns:
                    break
                w.add_frame(self._frame, t_ns)
                self.frames += 1
                if time.monotonic() - last_flush >= FLUSH_EVERY_S:
                    w.flush()
                    last_flush = time.monotonic()
        except Exception as e:  # a full disk, a vanished directory: end this recording, never the daemon
            self.error = f"{type(e).__name__}: {e}"
        finally:
            self._stopping = True
            try:
                w.close()
            except Exception as e:
                self.error = self.error or f"{type(e).__name__}: {e}"
            self.done.set()
