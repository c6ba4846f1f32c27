"""The flow worker: a separate process (spawned, not forked) running the Odometry object on ring frames.

It receives a FrameMessage per frame on one pipe (the frame itself stays in the shared-memory ring; the wheel
and IMU samples since the previous frame travel with it, some ahead of it in SamplesMessages when they are
many), steps the odometry and answers on another pipe with one of the WorkerReply types below. Those
NamedTuples are the one definition of what crosses the process boundary; the parent never unpacks a
positional tuple. FrameSender is how the parent writes to the worker's pipe without ever waiting on it.
"""

from __future__ import annotations

import contextlib
import gc
import multiprocessing as mp
import os
import pickle
import select
import signal
import struct
from collections import deque
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import NamedTuple

import numpy as np

from robotd.estimator.camera_model import CameraModel
from robotd.estimator.flow import KeyframeParams
from robotd.estimator.fusion import FusionParams
from robotd.estimator.imu import ImuSample
from robotd.estimator.se2 import compose
from robotd.estimator.wheel import ROBOT_WHEEL, WheelEncoder
from robotd.messages import Pose

SE2 = tuple[float, float, float]
NO_SAMPLES: tuple = ()  # sent with every frame that came without wheel (or IMU) samples


class FrameMessage(NamedTuple):
    """Parent → worker: frame seq is in the ring; wheel holds the (t_ns, position) samples since the last one,
    imu the ImuSamples."""

    seq: int
    wheel: Sequence[tuple[int, int]]
    imu: Sequence[ImuSample] = NO_SAMPLES


class SamplesMessage(NamedTuple):
    """Parent → worker: samples that go with the next frame, sent ahead of its FrameMessage because together
    they would not fit one atomic write to the pipe (FrameSender)."""

    wheel: Sequence[tuple[int, int]]
    imu: Sequence[ImuSample] = NO_SAMPLES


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
    gyro_bias_rps: float | None = None  # the gyro's yaw-rate bias the filter has learnt; None without an IMU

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
    imu_rotation: tuple[float, ...] | None = None  # the IMU's mount, R row-major (v_base = R @ v_imu); None: no IMU


def worker_main(spec: WorkerSpec, frames, results) -> None:
    """Process entry point: runs until it receives None or its pipe closes."""
    import cv2

    from robotd.daemon.ring import FrameRing
    from robotd.estimator.odometry import Odometry

    signal.signal(signal.SIGINT, signal.SIG_IGN)  # the daemon decides when the worker stops
    cv2.setNumThreads(1)
    cam = spec.camera
    ring = FrameRing(spec.ring_name, spec.slots, cam.height, cam.width, create=False)
    rotation = None if spec.imu_rotation is None else np.array(spec.imu_rotation, np.float64).reshape(3, 3)
    odo = Odometry(cam, estimator=spec.estimator, params=spec.params, fusion=spec.fusion,
                   wheel=spec.wheel, online_scale=spec.online_scale, fusion_params=spec.fusion_params,
                   imu_rotation=rotation)  # fmt: skip
    odo.seed_velocity(*spec.initial_velocity)
    buf = np.empty((cam.height, cam.width), np.uint8)
    # Samples of dropped frames, and those sent ahead in SamplesMessages, are kept for the next frame.
    wheel: list[tuple[int, int]] = []
    imu: list[ImuSample] = []
    gc.collect()
    gc.freeze()  # what set-up made lives on: keep it out of the collector's way on every frame
    results.send(WorkerReady(os.getpid()))
    try:
        while True:
            try:
                msg: FrameMessage | SamplesMessage | None = frames.recv()
            except EOFError:
                return
            if msg is None:
                return
            if msg.wheel:
                wheel.extend(msg.wheel)
            if msg.imu:
                imu.extend(msg.imu)
            if isinstance(msg, SamplesMessage):
                continue
            seq = msg.seq
            got = ring.read(seq, buf)
            if got is None:
                results.send(FrameDropped(seq))
                continue
            t_ns, arrival_ns = got
            p = odo.step(buf, t_ns, wheel, imu)
            if wheel:
                wheel = []
            if imu:
                imu = []
            results.send(PoseResult(seq, t_ns, arrival_ns, p.x_m, p.y_m, p.yaw_rad, p.vx_mps, p.yaw_rate_rps,
                                    p.cov.ravel().tolist(), p.quality, p.source, cv2.mean(buf)[0], p.slip,
                                    odo.slip_events, odo.flow_scale, odo.gyro_bias_rps))  # fmt: skip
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


PIPE_ATOMIC_BYTES = select.PIPE_BUF  # POSIX: a write of up to this many bytes to a pipe is all or nothing
_LENGTH = struct.Struct("!i")  # multiprocessing.Connection's framing: a 4-byte big-endian length, then the bytes
MAX_PENDING = 8192  # samples of each kind kept for a worker that cannot take them; beyond, the oldest go


def _framed(msg: FrameMessage | SamplesMessage) -> bytes:
    """msg as Connection.send would write it, so the worker's Connection.recv() reads it back."""
    data = pickle.dumps(msg, protocol=pickle.HIGHEST_PROTOCOL)
    return _LENGTH.pack(len(data)) + data


def encode_frame(seq: int, wheel: Sequence[tuple[int, int]], imu: Sequence[ImuSample],
                 limit: int = PIPE_ATOMIC_BYTES) -> list[tuple[FrameMessage | SamplesMessage, bytes]]:  # fmt: skip
    """The writes that hand frame seq and its samples over, each at most `limit` bytes: one FrameMessage, or
    when the samples do not fit, SamplesMessages carrying them in time order and the FrameMessage last."""
    out: list[tuple[FrameMessage | SamplesMessage, bytes]] = []

    def add(w: Sequence[tuple[int, int]], i: Sequence[ImuSample], last: bool) -> None:
        msg: FrameMessage | SamplesMessage = FrameMessage(seq, w, i) if last else SamplesMessage(w, i)
        data = _framed(msg)
        n = len(w) + len(i)
        if len(data) <= limit or n <= 1:  # one sample is a few dozen bytes: always far below PIPE_BUF
            out.append((msg, data))
            return
        h = n // 2  # the first half of the samples (wheel first) ahead, the rest with what follows
        hw = min(len(w), h)
        add(w[:hw], i[: h - hw], False)
        add(w[hw:], i[h - hw :], last)

    add(wheel, imu, True)
    return out


class FrameSender:
    """The parent's end of the frames pipe: never waits, and never leaves a message cut in half.

    The capture thread must never wait on the worker, so the pipe is non-blocking. A non-blocking write to a
    pipe is all-or-nothing only up to PIPE_BUF bytes (4 KiB on Linux): a longer message meeting a nearly full
    pipe is written in part, and the worker would read every later message out of step. So each write here is
    one whole message of at most PIPE_BUF bytes (encode_frame). When the pipe is full the frame is not handed
    over (send returns False, the frame counts as dropped), and the samples that did not get through are kept
    and go with the next frame: the fusion loses no sample while its worker lives.
    """

    def __init__(self, conn) -> None:
        self._conn = conn  # kept: it owns the descriptor
        self._fd = conn.fileno()
        os.set_blocking(self._fd, False)
        self._wheel: deque[tuple[int, int]] = deque(maxlen=MAX_PENDING)
        self._imu: deque[ImuSample] = deque(maxlen=MAX_PENDING)

    @property
    def pending(self) -> int:
        """Samples waiting for the next frame because the pipe was full."""
        return len(self._wheel) + len(self._imu)

    def send(self, seq: int, wheel: Sequence[tuple[int, int]], imu: Sequence[ImuSample] = NO_SAMPLES) -> bool:
        """Hands frame seq over with its samples (and any left from frames that could not be); False if the
        pipe is full. Raises OSError (BrokenPipeError) if the worker is gone."""
        if self._wheel or self._imu:
            self._wheel.extend(wheel)
            self._imu.extend(imu)
            wheel, imu = list(self._wheel), list(self._imu)
            self._wheel.clear()
            self._imu.clear()
        pieces = encode_frame(seq, wheel, imu)
        for k, (_, data) in enumerate(pieces):
            try:
                written = os.write(self._fd, data)
            except BlockingIOError:
                for msg, _ in pieces[k:]:  # what the worker did not get waits for the next frame
                    self._wheel.extend(msg.wheel)
                    self._imu.extend(msg.imu)
                return False
            if written != len(data):  # POSIX rules it out for len(data) <= PIPE_BUF
                raise OSError(f"a {len(data)}-byte write to the worker's pipe wrote {written} bytes")
        return True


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
        self._sender = FrameSender(self.frames)
        self.closed = False

    def send_frame(self, seq: int, wheel: Sequence[tuple[int, int]], imu: Sequence[ImuSample] = NO_SAMPLES) -> bool:
        """Tells the worker a frame is ready, with the wheel and IMU samples since the last one; False if it
        cannot take it (far behind, or gone)."""
        try:
            return self._sender.send(seq, wheel, imu)
        except OSError:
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
