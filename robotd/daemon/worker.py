"""The flow worker: a separate process (spawned, not forked) running the Odometry object on ring frames.

It receives a FrameMessage per frame on one pipe (the frame itself stays in the shared-memory ring), steps the
odometry and answers on another pipe with one of the WorkerReply types below. Those NamedTuples are the one
definition of what crosses the process boundary; the parent never unpacks a positional tuple.
"""

from __future__ import annotations

import contextlib
import gc
import multiprocessing as mp
import os
import signal
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import NamedTuple

import numpy as np

from robotd.estimator.camera_model import CameraModel
from robotd.estimator.flow import KeyframeParams
from robotd.estimator.fusion import FusionParams
from robotd.estimator.se2 import compose
from robotd.estimator.wheel import ROBOT_WHEEL, WheelEncoder
from robotd.messages import Pose

SE2 = tuple[float, float, float]
NO_SAMPLES: tuple[tuple[int, int], ...] = ()  # sent with every frame that came without wheel samples


class FrameMessage(NamedTuple):
    """Parent → worker: frame seq is in the ring; wheel holds the (t_ns, position) samples since the last one."""

    seq: int
    wheel: Sequence[tuple[int, int]]


class WorkerReady(NamedTuple):
    """Worker → parent, once: imports and set-up are done, frames can come."""

    pid: int


class FrameDropped(NamedTuple):
    """Worker → parent: frame seq was overwritten in the ring before the worker could copy it."""

    seq: int


class PoseResult(NamedTuple):
    """Worker → parent: the pose after frame seq, in the frame this worker started from."""

    seq: int
    t_ns: int
    arrival_ns: int  # when the capture thread committed the frame (CLOCK_MONOTONIC), for latency
    x_m: float
    y_m: float
    yaw_rad: float
    vx_mps: float
    yaw_rate_rps: float
    cov: list[float]
    quality: float
    source: str
    grey_level: float  # the frame's mean, for the illuminator's loop
    slip: bool
    slip_events: int  # since this worker started
    flow_scale: float

    def to_pose(self, origin: SE2 = (0.0, 0.0, 0.0)) -> Pose:
        """The published Pose: this worker's pose composed onto origin (the last pose before it started)."""
        x, y, yaw = compose(origin, (self.x_m, self.y_m, self.yaw_rad)) if origin != (0.0, 0.0, 0.0) else (
            self.x_m, self.y_m, self.yaw_rad)  # fmt: skip
        return Pose(t_ns=self.t_ns, seq=self.seq, x_m=x, y_m=y, yaw_rad=yaw, vx_mps=self.vx_mps,
                    yaw_rate_rps=self.yaw_rate_rps, cov=self.cov, quality=min(1.0, max(0.0, self.quality)),
                    source=self.source, slip=self.slip)  # type: ignore[arg-type]  # fmt: skip


WorkerReply = PoseResult | FrameDropped | WorkerReady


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
    gc.collect()
    gc.freeze()  # what set-up made lives on: keep it out of the collector's way on every frame
    results.send(WorkerReady(os.getpid()))
    try:
        while True:
            try:
                msg: FrameMessage | None = frames.recv()
            except EOFError:
                return
            if msg is None:
                return
            seq = msg.seq
            if msg.wheel:
                wheel.extend(msg.wheel)
            got = ring.read(seq, buf)
            if got is None:
                results.send(FrameDropped(seq))
                continue
            t_ns, arrival_ns = got
            p = odo.step(buf, t_ns, wheel)
            if wheel:
                wheel = []
            results.send(PoseResult(seq, t_ns, arrival_ns, p.x_m, p.y_m, p.yaw_rad, p.vx_mps, p.yaw_rate_rps,
                                    p.cov.ravel().tolist(), p.quality, p.source, cv2.mean(buf)[0], p.slip,
                                    odo.slip_events, odo.flow_scale))  # fmt: skip
    finally:
        ring.close()


@contextlib.contextmanager
def _single_threaded_math():
    """The worker's environment: one BLAS/OpenMP thread. The filter's matrices are 9×9; a BLAS thread pool
    could only compete with the capture thread and the event loop for the Pi's cores."""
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


WorkerMain = Callable[[WorkerSpec, object, object], None]


class WorkerProcess:
    """One worker process and its two pipes; close() stops it (politely, then by force) and is idempotent.

    target is the process's entry point: worker_main, or in tests one that misbehaves on purpose.
    """

    def __init__(self, spec: WorkerSpec, target: WorkerMain = worker_main) -> None:
        ctx = mp.get_context("spawn")
        frames_rx, self.frames = ctx.Pipe(duplex=False)
        self.results, results_tx = ctx.Pipe(duplex=False)
        self.process = ctx.Process(target=target, args=(spec, frames_rx, results_tx), name="robotd-flow")
        self.process.daemon = True
        with _single_threaded_math():
            self.process.start()
        frames_rx.close()
        results_tx.close()
        # The capture thread must never wait on the worker: a full pipe means the worker is far behind.
        os.set_blocking(self.frames.fileno(), False)
        self.closed = False

    def send_frame(self, seq: int, wheel: Sequence[tuple[int, int]]) -> bool:
        """Tells the worker a frame is ready, with the wheel samples since the last one; False if it cannot
        take it (far behind, or gone)."""
        try:
            self.frames.send(FrameMessage(seq, wheel))
            return True
        except (BlockingIOError, BrokenPipeError, OSError):
            return False

    @property
    def exitcode(self) -> int | None:
        return self.process.exitcode

    def close(self, timeout_s: float = 1.0) -> None:
        if self.closed:
            return
        self.closed = True
        # Without blocking: a hung worker with a full pipe must not hang the daemon's shutdown; join and terminate
        # below end it either way.
        with contextlib.suppress(OSError):
            self.frames.send(None)
        self.process.join(timeout_s)
        if self.process.is_alive():
            self.process.terminate()
            self.process.join(timeout_s)
        for conn in (self.frames, self.results):
            conn.close()
