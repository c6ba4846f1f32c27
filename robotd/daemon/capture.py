"""The camera's side of the daemon: the capture thread and the supervisor that restarts it.

The capture thread only writes frames into the shared-memory ring and hands their numbers on (on_frame). The
supervisor, on the event loop, restarts a camera that stalls (no frame for camera.stall_timeout_s) or fails
(raised, or will not open), with back-off; meanwhile it reports "degraded" or "failed" to health and the rest
of the daemon goes on.
"""

from __future__ import annotations

import asyncio
import concurrent.futures
import contextlib
import logging
import threading
import time
from collections.abc import Callable

from robotd.daemon.health import Counters, Problem
from robotd.daemon.ring import FrameRing
from robotd.hardware.camera import Camera

log = logging.getLogger(__name__)

FIRST_FRAME_TIMEOUT_S = 2.0  # after a camera (re)opens, before it counts as stalled
BACKOFF_S, BACKOFF_MAX_S = 0.5, 5.0  # between attempts to open a camera that fails
POLL_S = 0.05  # how often the supervisor looks
CLOSE_WAIT_S = 10.0  # for a camera still opening or closing when the daemon stops


class Capture:
    """The capture thread: camera → ring slot → on_frame(seq).

    One Capture per (re)start of the camera; sequence numbers go on from the last one's. A driver must let
    close() interrupt a read that hangs (the fake's stall does); a frame read after close() is not committed.
    on_finished(capture) is called on the capture thread when it ends, for whatever reason.
    """

    def __init__(self, camera: Camera, ring: FrameRing, *, on_frame: Callable[[int], None],
                 on_finished: Callable[[Capture], None], start_seq: int = 0) -> None:  # fmt: skip
        self.camera, self.ring = camera, ring
        self._on_frame = on_frame
        self._on_finished = on_finished
        self.start_seq = start_seq
        self._stop = threading.Event()
        self.error: Exception | None = None
        self.finished = threading.Event()
        self._thread = threading.Thread(target=self._run, name="robotd-capture", daemon=True)

    @property
    def stopped(self) -> bool:
        return self._stop.is_set()

    def start(self) -> None:
        self.camera.open()
        self._thread.start()

    def _run(self) -> None:
        seq = self.start_seq
        ring, camera, stop, on_frame = self.ring, self.camera, self._stop, self._on_frame
        try:
            while not stop.is_set():
                t_ns = camera.read_into(ring.begin(seq))
                if stop.is_set():
                    break  # closed under a hanging read: this frame belongs to nobody
                if t_ns is None:
                    break  # end of a replay
                ring.commit(seq, t_ns, time.monotonic_ns())
                on_frame(seq)
                seq += 1
        except Exception as e:
            self.error = e
        finally:
            self.finished.set()
            self._on_finished(self)

    def close(self) -> None:
        self._stop.set()
        with contextlib.suppress(Exception):
            self.camera.close()  # first: it unblocks a read that hangs
        if self._thread.is_alive():
            self._thread.join(timeout=1.0)


class CameraSupervisor:
    """Owns the current Capture; frame_captured() is its capture thread's callback.

    on_frame(seq) hands a frame on (to the worker and the recorder); on_change() is called on the loop when the
    camera's problem changes (health publishes at once: a stall is news); on_end() when a replay has ended.
    """

    def __init__(self, camera: Camera, counters: Counters, *, stall_timeout_s: float,
                 on_frame: Callable[[int], None], on_change: Callable[[], None] = lambda: None,
                 on_end: Callable[[], None] = lambda: None) -> None:  # fmt: skip
        self.camera = camera
        self.counters = counters
        self.stall_timeout_s = stall_timeout_s
        self._on_frame = on_frame
        self._on_change = on_change
        self._on_end = on_end
        self._loop: asyncio.AbstractEventLoop | None = None
        self._ring: FrameRing | None = None
        self._capture: Capture | None = None
        self._next_seq = 0
        self._last_frame_mono = 0.0
        self._frames_at_start = 0
        self._problem: Problem | None = None
        self.ended = False  # a replay's last frame has been captured
        # The camera opening or closing in a thread (it can take seconds): cancelling run() does not stop that
        # thread, so close() waits for it, or it could start a capture on a ring that is gone.
        self._in_thread: concurrent.futures.Future | None = None
        self._thread = concurrent.futures.ThreadPoolExecutor(1, thread_name_prefix="camera-open")

    def problem(self) -> Problem | None:
        return self._problem

    # -- the capture thread's side ---------------------------------------------------------------------------
    def frame_captured(self, seq: int) -> None:
        self.counters.frames_captured += 1
        self._last_frame_mono = time.monotonic()
        self._next_seq = seq + 1
        self._on_frame(seq)

    def _capture_finished(self, capture: Capture) -> None:
        if self._loop is not None:
            with contextlib.suppress(RuntimeError):  # the loop has closed: nobody is waiting for the news
                self._loop.call_soon_threadsafe(self._on_capture_finished, capture)

    # -- the loop's side -------------------------------------------------------------------------------------
    def start(self, ring: FrameRing) -> None:
        """Opens the camera and starts capturing; a camera that will not open is retried by run()."""
        self._loop = asyncio.get_running_loop()
        self._ring = ring
        try:
            self._start_capture()
        except Exception as e:
            self._set_problem(("failed", f"camera: {e}"))
        else:
            log.info("camera started (%s)", type(self.camera).__name__)

    def _on_capture_finished(self, capture: Capture) -> None:
        if capture is not self._capture or capture.error is not None or capture.stopped:
            return  # a camera fault (run() restarts it) or a capture it stopped itself
        self.ended = True
        log.info("camera: the replay has ended")
        self._on_end()

    def _start_capture(self) -> None:
        assert self._ring is not None
        capture = Capture(self.camera, self._ring, on_frame=self.frame_captured,
                          on_finished=self._capture_finished, start_seq=self._next_seq)  # fmt: skip
        capture.start()  # opens the camera: raises if it cannot
        self._last_frame_mono = time.monotonic()
        self._frames_at_start = self.counters.frames_captured
        self._capture = capture

    def _stop_capture(self) -> None:
        capture, self._capture = self._capture, None
        if capture is not None:
            capture.close()

    def _set_problem(self, problem: Problem | None) -> None:
        if problem == self._problem:
            return
        if problem is None:
            log.info("camera recovered: frames again")
        else:
            log.warning("camera %s: %s", problem[0], problem[1].removeprefix("camera: "))
        self._problem = problem
        self._on_change()

    async def run(self) -> None:
        """The supervision loop; returns at the end of a replay."""
        backoff = BACKOFF_S
        timeout = self.stall_timeout_s
        while True:
            await asyncio.sleep(POLL_S)
            capture = self._capture
            if capture is None:
                try:
                    await self._off_loop(self._start_capture)
                except Exception as e:
                    self._set_problem(("failed", f"camera: {e}; retrying in {backoff:.1f} s"))
                    await asyncio.sleep(backoff)
                    backoff = min(BACKOFF_MAX_S, backoff * 2)
                    continue
                self.counters.camera_restarts += 1
                log.info("camera restarted (restart %d)", self.counters.camera_restarts)
                continue
            if capture.finished.is_set():
                if capture.error is None:
                    return  # the end of a replay
                self._set_problem(("failed", f"camera: {capture.error}"))
                self._stop_capture()
                continue
            stalled = time.monotonic() - self._last_frame_mono
            # A camera just (re)started may take a while for its first frame (libcamera starts the sensor).
            first = self.counters.frames_captured == self._frames_at_start
            if stalled > (max(timeout, FIRST_FRAME_TIMEOUT_S) if first else timeout):
                self._set_problem(("degraded", f"camera: no frame for {stalled:.2f} s; restarting it"))
                await self._off_loop(self._stop_capture)
                continue
            backoff = BACKOFF_S
            if self._problem is not None and self.counters.frames_captured > self._frames_at_start:
                self._set_problem(None)

    async def _off_loop(self, call: Callable[[], None]) -> None:
        self._in_thread = self._thread.submit(call)
        await asyncio.wrap_future(self._in_thread)

    def close(self) -> None:
        if self._in_thread is not None:
            try:
                self._in_thread.result(timeout=CLOSE_WAIT_S)
            except concurrent.futures.TimeoutError:
                log.warning("camera: still opening or closing after %.0f s; closing it anyway", CLOSE_WAIT_S)
            except Exception:  # its failure was run()'s to report
                pass
        self._thread.shutdown(wait=False)
        self._stop_capture()
