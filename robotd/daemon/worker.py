"""The flow worker: a separate process (spawned, not forked) running the Odometry object on ring frames.

It receives frame sequence numbers on one pipe, copies each frame out of the shared-memory ring, steps the
odometry and sends a small result tuple back on another. The parent restarts it if it dies.
"""

from __future__ import annotations

import contextlib
import multiprocessing as mp
import os
import signal
from dataclasses import dataclass

import numpy as np

from robotd.estimator.camera_model import CameraModel
from robotd.estimator.flow import KeyframeParams
from robotd.estimator.fusion import FusionParams
from robotd.estimator.wheel import ROBOT_WHEEL, WheelEncoder

RESULT_POSE = 0
RESULT_DROPPED = 1
RESULT_READY = 2


@dataclass(frozen=True)
class WorkerSpec:
    ring_name: str
    slots: int
    camera: CameraModel
    estimator: str
    params: KeyframeParams | None
    fusion: bool = False
    initial_velocity: tuple[float, float] = (0.0, 0.0)  # (vx, yaw rate) a restarted worker starts from
    wheel: WheelEncoder = ROBOT_WHEEL
    online_scale: bool = False
    fusion_params: FusionParams | None = None


def worker_main(spec: WorkerSpec, frames, results) -> None:
    """Process entry point: runs until it receives None or its pipe closes."""
    import cv2

    from robotd.daemon.ring import FrameRing
    from robotd.estimator.odometry import Odometry

    signal.signal(signal.SIGINT, signal.SIG_IGN)  # the daemon decides when the worker stops
    cv2.setNumThreads(1)
    cam = spec.camera
    ring = FrameRing(spec.ring_name, spec.slots, cam.height, cam.width, create=False)
    odo = Odometry(cam, estimator=spec.estimator, params=spec.params, fusion=spec.fusion,
                   wheel=spec.wheel,
                   online_scale=spec.online_scale, fusion_params=spec.fusion_params)  # fmt: skip
    odo.seed_velocity(*spec.initial_velocity)
    buf = np.empty((cam.height, cam.width), np.uint8)
    wheel: list[tuple[int, int]] = []  # samples of dropped frames are kept for the next one
    results.send((RESULT_READY, -1))  # imports and set-up done: frames can come
    try:
        while True:
            try:
                seq = frames.recv()
            except EOFError:
                return
            if seq is None:
                return
            seq, samples = seq  # a frame's number and the wheel samples that came since the last frame
            wheel.extend(samples)
            got = ring.read(seq, buf)
            if got is None:
                results.send((RESULT_DROPPED, seq))
                continue
            t_ns, arrival_ns = got
            p = odo.step(buf, t_ns, wheel)
            wheel = []
            grey = cv2.mean(buf)[0]
            results.send(
                (RESULT_POSE, seq, t_ns, arrival_ns, p.x_m, p.y_m, p.yaw_rad, p.vx_mps, p.yaw_rate_rps,
                 p.cov.ravel().tolist(), p.quality, p.source, grey, p.slip, odo.slip_events, odo.flow_scale)
            )
    finally:
        ring.close()


@contextlib.contextmanager
def _single_threaded_math():
    """The worker's environment: one BLAS/OpenMP thread. The filter's matrices are 9×9; a BLAS thread pool
    could only compete with the capture thread and the event loop for the Pi's cores. (A precaution: on this
    machine it made no measurable difference to the daemon's CPU share or latency.)"""
    names = ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS")
    saved = {n: os.environ.get(n) for n in names}
    os.environ.update(dict.fromkeys(names, "1"))
    try:
        yield
    finally:
        for n, v in saved.items():
            if v is None:
                os.environ.pop(n, None)
            else:
                os.environ[n] = v


class WorkerProcess:
    """One worker process and its two pipes; close() stops it (politely, then by force) and is idempotent."""

    def __init__(self, spec: WorkerSpec) -> None:
        ctx = mp.get_context("spawn")
        frames_rx, self.frames = ctx.Pipe(duplex=False)
        self.results, results_tx = ctx.Pipe(duplex=False)
        self.process = ctx.Process(target=worker_main, args=(spec, frames_rx, results_tx), name="robotd-flow")
        self.process.daemon = True
        with _single_threaded_math():
            self.process.start()
        frames_rx.close()
        results_tx.close()
        # The capture thread must never wait on the worker: a full pipe means the worker is far behind.
        os.set_blocking(self.frames.fileno(), False)
        self.closed = False

    def send_frame(self, seq: int, wheel: list[tuple[int, int]]) -> bool:
        """Tells the worker a frame is ready, with the wheel samples since the last one; False if it cannot
        take it (far behind, or gone)."""
        try:
            self.frames.send((seq, wheel))
            return True
        except (BlockingIOError, BrokenPipeError, OSError):
            return False

    @property
    def alive(self) -> bool:
        return self.process.is_alive()

    def close(self, timeout_s: float = 1.0) -> None:
        if self.closed:
            return
        self.closed = True
        try:
            os.set_blocking(self.frames.fileno(), True)
            self.frames.send(None)
        except OSError:
            pass
        self.process.join(timeout_s)
        if self.process.is_alive():
            self.process.terminate()
            self.process.join(timeout_s)
        for conn in (self.frames, self.results):
            conn.close()
