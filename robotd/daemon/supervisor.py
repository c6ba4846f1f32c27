"""The flow worker's supervisor: starts the worker, hands it frames, reads its replies and restarts it when it
dies, with exponential back-off and a cap.

A worker that keeps dying (max_failures exits within failure_window_s) is not restarted again: the supervisor
reports ("failed", reason) to health and the rest of the daemon goes on serving health and the status query,
so the person at `journalctl` or a fleet monitor sees why instead of a daemon that restarts for ever.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import signal
import threading
import time
from collections import deque
from collections.abc import Callable, Sequence

from robotd.daemon.health import Counters, Problem
from robotd.daemon.worker import FrameDropped, PoseResult, WorkerProcess, WorkerReady, WorkerSpec
from robotd.estimator.imu import ImuSample

log = logging.getLogger(__name__)

StartWorker = Callable[[WorkerSpec], WorkerProcess]


def describe_exit(code: int | None) -> str:
    if code is None:
        return "its pipe closed"
    if code < 0:
        with contextlib.suppress(ValueError):
            return f"killed by {signal.Signals(-code).name}"
    return f"exit code {code}"


class WorkerSupervisor:
    """One worker at a time. Runs on the event loop, except send_frame(), which the capture thread calls.

    make_spec() is asked for each (re)start, so a new worker starts from the latest velocity. on_pose gets every
    PoseResult; on_lost is called when a worker dies (its frames in flight are lost), before the next starts;
    on_progress after every batch of replies and every death (the service checks whether a replay has ended).
    """

    def __init__(self, make_spec: Callable[[], WorkerSpec], counters: Counters, *,
                 on_pose: Callable[[PoseResult], None], on_lost: Callable[[], None] = lambda: None,
                 on_progress: Callable[[], None] = lambda: None, start_worker: StartWorker = WorkerProcess,
                 max_failures: int = 5, failure_window_s: float = 60.0, backoff_s: float = 0.1,
                 backoff_max_s: float = 5.0, ready_timeout_s: float = 60.0) -> None:  # fmt: skip
        self._make_spec = make_spec
        self.counters = counters
        self._on_pose = on_pose
        self._on_lost = on_lost
        self._on_progress = on_progress
        self._start_worker = start_worker
        self.max_failures = max_failures
        self.failure_window_s = failure_window_s
        self.backoff_s = backoff_s
        self.backoff_max_s = backoff_max_s
        # A restarted worker that is not ready this long after starting (hung importing, a stuck file system) is
        # killed, which counts as a death: restarted with back-off, or left failed at the cap. The first worker's
        # wait is the service's (wait_ready).
        self.ready_timeout_s = ready_timeout_s
        self._ready_check: asyncio.TimerHandle | None = None
        self._loop: asyncio.AbstractEventLoop | None = None
        self._lock = threading.Lock()  # the capture thread sends while the loop swaps workers
        self._worker: WorkerProcess | None = None
        self._restart: asyncio.TimerHandle | None = None
        self._failures: deque[float] = deque()
        self.settled = asyncio.Event()  # the first worker is ready, or the supervisor gave up
        self.failed: str | None = None
        self.closed = False
        self.last_seq_sent = -1
        self.last_seq_done = -1

    # -- the capture thread's side ---------------------------------------------------------------------------
    def send_frame(self, seq: int, wheel: Sequence[tuple[int, int]], imu: Sequence[ImuSample] = ()) -> bool:
        """Hands frame seq to the worker with the samples since the last one; False if there is none or it
        cannot take it (the frame is dropped)."""
        with self._lock:  # with the send: a worker's exit in between must find this frame counted as in flight
            sent = self._worker is not None and self._worker.send_frame(seq, wheel, imu)
            if sent:
                self.last_seq_sent = seq
        return sent

    # -- the loop's side -------------------------------------------------------------------------------------
    @property
    def idle(self) -> bool:
        """Every frame handed over has come back (processed or dropped)."""
        return self.last_seq_done >= self.last_seq_sent

    def problem(self) -> Problem | None:
        return None if self.failed is None else ("failed", self.failed)

    def start(self) -> None:
        self._loop = asyncio.get_running_loop()
        self._spawn()

    async def wait_ready(self, timeout_s: float) -> bool:
        """Waits until the first worker is ready (True) or the supervisor gave up (False)."""
        try:
            await asyncio.wait_for(self.settled.wait(), timeout=timeout_s)
        except TimeoutError:
            self._give_up(f"worker: not ready within {timeout_s:.0f} s of starting")
        return self.failed is None

    def _spawn(self) -> None:
        self._restart = None
        if self.closed or self.failed is not None:
            return
        worker = self._start_worker(self._make_spec())
        with self._lock:
            self._worker = worker
        assert self._loop is not None
        self._loop.add_reader(worker.results.fileno(), self._on_results, worker)
        self._loop.add_reader(worker.process.sentinel, self._on_exit, worker)
        log.info("flow worker started (pid %s)", worker.process.pid)

    def _detach(self, worker: WorkerProcess) -> None:
        assert self._loop is not None
        with self._lock:
            if self._worker is worker:
                self._worker = None
        for fd in (worker.process.sentinel, worker.results.fileno()):
            with contextlib.suppress(Exception):
                self._loop.remove_reader(fd)

    def _on_results(self, worker: WorkerProcess) -> None:
        conn = worker.results
        try:
            while conn.poll():
                msg = conn.recv()
                if isinstance(msg, PoseResult):
                    self._on_pose(msg)
                    self.last_seq_done = max(self.last_seq_done, msg.seq)
                elif isinstance(msg, FrameDropped):
                    self.counters.dropped_in_worker += 1
                    self.last_seq_done = max(self.last_seq_done, msg.seq)
                elif isinstance(msg, WorkerReady):
                    log.info("flow worker ready (pid %s)", msg.pid)
                    self.settled.set()
                    if self._ready_check is not None:
                        self._ready_check.cancel()
                        self._ready_check = None
        except (EOFError, OSError):
            return
        self._on_progress()

    def _on_exit(self, worker: WorkerProcess) -> None:
        assert self._loop is not None
        with contextlib.suppress(Exception):
            self._on_results(worker)  # what it sent before dying
        self._detach(worker)
        if self.closed:
            return
        worker.close(timeout_s=0.2)
        how = describe_exit(worker.exitcode)
        self.counters.dropped_in_worker += max(0, self.last_seq_sent - self.last_seq_done)
        self.last_seq_done = self.last_seq_sent
        self._on_lost()
        now = time.monotonic()
        self._failures.append(now)
        while self._failures and self._failures[0] < now - self.failure_window_s:
            self._failures.popleft()
        if self.failed is None:
            n = len(self._failures)
            if n >= self.max_failures:
                self._give_up(f"worker: died {n} times within {self.failure_window_s:.0f} s (last: {how}); "
                              "not restarted")  # fmt: skip
            else:
                delay = min(self.backoff_max_s, self.backoff_s * 2 ** (n - 1))
                log.warning("flow worker died (%s); restarting it in %.2f s", how, delay)
                self._restart = self._loop.call_later(delay, self._respawn)
        self._on_progress()

    def _respawn(self) -> None:
        self.counters.worker_restarts += 1
        self._spawn()
        with self._lock:
            worker = self._worker
        if worker is not None and self._loop is not None:
            self._ready_check = self._loop.call_later(self.ready_timeout_s, self._not_ready, worker)

    def _not_ready(self, worker: WorkerProcess) -> None:
        self._ready_check = None
        with self._lock:
            current = self._worker is worker
        if current and not self.closed:
            log.warning("flow worker (pid %s) not ready %.0f s after its restart; killing it",
                        worker.process.pid, self.ready_timeout_s)  # fmt: skip
            worker.process.kill()  # its exit comes through the sentinel, as any death's

    def _give_up(self, reason: str) -> None:
        if self.failed is not None:
            return
        self.failed = reason
        log.error("flow worker failed: %s; the daemon goes on without poses", reason)
        self.settled.set()
        with self._lock:
            worker = self._worker
        if worker is not None:  # one that never got ready
            self._detach(worker)
            worker.close(timeout_s=0.2)

    def close(self) -> None:
        if self.closed:
            return
        self.closed = True
        for timer in (self._restart, self._ready_check):
            if timer is not None:
                timer.cancel()
        self._restart = self._ready_check = None
        with self._lock:
            worker = self._worker
        if worker is not None:
            self._detach(worker)
            worker.close()
