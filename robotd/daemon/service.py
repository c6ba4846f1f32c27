"""`robotd run`: the asyncio daemon that owns the camera, the encoder, the illuminator and the flow worker.

Start-up goes in dependency order and shut-down in reverse, through one AsyncExitStack: LED (off first), Zenoh,
frame ring, worker, encoder, capture. The capture thread only writes frames into the shared-memory ring and
tells the worker their numbers; the event loop publishes what the worker sends back, runs the illuminator's
loop, health, the systemd watchdog and restarts a worker that dies.
"""

from __future__ import annotations

import asyncio
import contextlib
import signal
import sys
import threading
import time
from collections import deque
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from robotd import __version__, recording
from robotd.config import Config
from robotd.daemon.control import ControlServer
from robotd.daemon.notify import Notifier
from robotd.daemon.publisher import Publisher
from robotd.daemon.recorder import Recorder
from robotd.daemon.ring import FrameRing
from robotd.daemon.worker import RESULT_DROPPED, RESULT_POSE, RESULT_READY, WorkerProcess, WorkerSpec
from robotd.errors import ConfigError
from robotd.estimator.camera_model import CameraModel, Intrinsics, Mount
from robotd.estimator.se2 import compose
from robotd.estimator.wheel import WheelOdometer
from robotd.hardware.camera import Camera, Picamera2Camera, ReplayCamera
from robotd.hardware.encoder import EncoderSample, GpioAce128, ReplayEncoder, SerialAce128
from robotd.hardware.illuminator import Illuminator
from robotd.messages import Health, Pose, Status
from robotd.recording import Recording

WORKER_START_TIMEOUT_S = 60.0  # a Pi 2 importing OpenCV from an SD card is slow
FIRST_FRAME_TIMEOUT_S = 2.0  # after a camera (re)opens, before it counts as stalled
ILLUMINATOR_EVERY = 8  # frames between steps of the LED loop: slower than the camera's exposure settles


@dataclass
class Counters:
    frames_captured: int = 0
    frames_processed: int = 0
    # Each counter has one writer: the capture thread counts frames it could not hand over, the loop the
    # frames the worker lost (overwritten in the ring, or in flight when it died).
    dropped_at_capture: int = 0
    dropped_in_worker: int = 0
    worker_restarts: int = 0
    camera_restarts: int = 0
    encoder_samples: int = 0
    started_ns: int = field(default_factory=time.monotonic_ns)

    @property
    def frames_dropped(self) -> int:
        return self.dropped_at_capture + self.dropped_in_worker


def camera_model_from_config(cfg: Config) -> CameraModel:
    c = cfg.camera.calibration
    i, m = c.intrinsics, c.mount
    return CameraModel(
        cfg.camera.width,
        cfg.camera.height,
        Intrinsics(i.fx, i.fy, i.cx, i.cy),
        Mount(m.x_m, m.y_m, m.height_m, m.pitch_rad, m.yaw_rad),
        tuple(c.distortion),
        c.readout_s,
    )


class Capture:
    """The capture thread: camera → ring slot → the worker is told the frame's number.

    One Capture per (re)start of the camera; sequence numbers go on from the last one's. A driver must let
    close() interrupt a read that hangs (the fake's stall does); a frame read after close() is not committed.
    """

    def __init__(self, camera: Camera, ring: FrameRing, service: Service, start_seq: int = 0) -> None:
        self.camera, self.ring, self.service = camera, ring, service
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
        try:
            while not self._stop.is_set():
                t_ns = self.camera.read_into(self.ring.begin(seq))
                if self._stop.is_set():
                    break  # closed under a hanging read: this frame belongs to nobody
                if t_ns is None:
                    break  # end of a replay
                arrival = time.monotonic_ns()
                self.ring.commit(seq, t_ns, arrival)
                self.service.frame_captured(seq)
                seq += 1
        except Exception as e:
            self.error = e
        finally:
            self.finished.set()
            self.service.capture_finished(self)

    def close(self) -> None:
        self._stop.set()
        with contextlib.suppress(Exception):
            self.camera.close()  # first: it unblocks a read that hangs
        if self._thread.is_alive():
            self._thread.join(timeout=1.0)


class Service:
    def __init__(
        self, cfg: Config, *, replay: Path | Recording | None = None, notifier: Notifier | None = None,
        pin_factory=None,
    ) -> None:
        self.cfg = cfg
        self.replay = replay
        # The recording --replay names (or camera.driver: replay), loaded once and validated before anything starts.
        self._recording: Recording | None = None
        source = replay if replay is not None else (cfg.camera.recording if cfg.camera.driver == "replay" else None)
        if cfg.camera.driver == "replay" and source is None:
            raise ConfigError("camera.recording: the replay camera driver needs a recording (or use --replay)")
        if isinstance(source, Recording):
            self._recording = source
        elif source is not None:
            self._recording = recording.load(source)
        self.notifier = notifier or Notifier()
        self.pin_factory = pin_factory  # gpiozero's; None: the default (or MockFactory with --replay / mock)
        self.counters = Counters()
        self._loop: asyncio.AbstractEventLoop | None = None
        self._stop = asyncio.Event()
        self._worker_ready = asyncio.Event()
        self._worker: WorkerProcess | None = None
        self._worker_lock = threading.Lock()
        self._latencies: deque[tuple[int, float]] = deque()
        self._recent: deque[int] = deque()
        self._last_seq_sent = -1
        self._last_seq_done = -1
        self._capture_done = False
        self._offset = (0.0, 0.0, 0.0)  # pose the current worker starts from (after a restart)
        self._last_pose = (0.0, 0.0, 0.0)
        self._last_velocity = (0.0, 0.0)
        self._wheel: deque[tuple[int, int]] = deque()
        self._ready = False
        self._grey = 0.0
        self._health: Health | None = None
        self._odometer = WheelOdometer(cfg.encoder.wheel)
        self._encoder = None
        self.camera_model = camera_model_from_config(cfg)
        self._nominal_fps = cfg.camera.fps
        self._slip_events = self._slip_events_before = 0
        self._recorder: Recorder | None = None
        self._flow_scale = 1.0
        self._capture: Capture | None = None
        self._camera: Camera | None = None
        self._next_seq = 0
        self._last_frame_mono = 0.0
        self._frames_at_start = 0
        self._camera_problem: tuple[str, str] | None = None  # (health state, reason) while the camera misbehaves
        self.exit_reason = ""

    # -- drivers, chosen once from the config -----------------------------------------------------------------
    def _make_camera(self) -> Camera:
        if self._recording is not None:
            rec = self._recording
            self.camera_model = rec.camera  # the recording's calibration, as `robotd replay` uses it
            self._nominal_fps = rec.fps
            # Beside a live encoder the frames carry CLOCK_MONOTONIC, the clock of its samples.
            return ReplayCamera(rec.frames, rec.t_ns, loops=self.cfg.camera.replay_loops,
                                monotonic=not self._wheel_from_recording)  # fmt: skip
        c = self.cfg.camera
        if c.driver == "sim":
            from robotd.hardware.sim import SimRig
            from robotd.sim.simulate import SimSpec

            s = c.sim
            spec = SimSpec(s.scenario, c.width, c.height, c.fps, (s.texture,), s.seed, s.speed_scale)
            self._rig = SimRig(spec.with_all_effects() if s.all_effects else spec)
            self.camera_model = self._rig.camera_model  # the simulator's exact calibration
            return self._rig.camera()
        return Picamera2Camera(c.width, c.height, c.fps, exposure_us=c.exposure_us, analogue_gain=c.analogue_gain,
                               sensor_size=c.sensor_size)  # fmt: skip

    def _make_encoder(self, camera: Camera):
        e = self.cfg.encoder
        if self._wheel_from_recording:
            rec = self._recording
            if rec.encoder is None:
                return None
            return ReplayEncoder(rec.encoder.t_ns, rec.encoder.position, rec_t0_ns=int(rec.t_ns[0]),
                                 mono_t0_ns=camera.mono_t0_ns, loops=camera.loops,  # type: ignore[attr-defined]
                                 period_ns=camera.period_ns)  # type: ignore[attr-defined]  # fmt: skip
        if e.driver == "sim":
            rig = getattr(self, "_rig", None)
            if rig is None:
                raise ConfigError("encoder.driver: 'sim' needs camera.driver: 'sim' (they share one drive)")
            return rig.encoder(e.poll_hz)
        if e.driver == "gpio":
            return GpioAce128(e.pins, poll_hz=e.poll_hz)
        if e.driver == "serial":
            return SerialAce128(e.port, baudrate=e.baudrate)
        return None

    @property
    def _wheel_from_recording(self) -> bool:
        """--replay plays camera and encoder from the recording; camera.driver: replay alone plays only the
        camera, with whatever encoder.driver names (replay: the same recording's encoder.csv)."""
        return self._recording is not None and (self.replay is not None or self.cfg.encoder.driver == "replay")

    def _encoder_expected(self) -> bool:
        """Whether wheel samples will come (so the worker fuses): decided before the worker starts."""
        if self._wheel_from_recording:
            return self._recording.encoder is not None
        return self.cfg.encoder.driver != "none"

    def _make_illuminator(self) -> Illuminator:
        i = self.cfg.illuminator
        factory = self.pin_factory
        if factory is None and (self.replay is not None or i.mock):
            from gpiozero.pins.mock import MockFactory, MockPWMPin

            factory = MockFactory(pin_class=MockPWMPin)
        self.pin_factory = factory
        return Illuminator(i.pin, band=i.band, max_duty=i.max_duty, start_duty=i.start_duty,
                           frequency_hz=i.frequency_hz, pin_factory=factory)  # fmt: skip

    # -- called from other threads --------------------------------------------------------------------------
    def frame_captured(self, seq: int) -> None:
        """Capture thread: a frame is in the ring."""
        self.counters.frames_captured += 1
        self._last_frame_mono = time.monotonic()
        self._next_seq = seq + 1
        wheel = []
        while self._wheel:  # deque.popleft is thread-safe against the encoder thread's append
            wheel.append(self._wheel.popleft())
        recorder = self._recorder  # one read: the loop may swap it meanwhile
        if recorder is not None:
            recorder.offer(seq, wheel)
        with self._worker_lock:
            sent = self._worker is not None and self._worker.send_frame(seq, wheel)
        if sent:
            self._last_seq_sent = seq
        else:
            self.counters.dropped_at_capture += 1

    def capture_finished(self, capture: Capture) -> None:
        if self._loop is not None:
            self._loop.call_soon_threadsafe(self._on_capture_finished, capture)

    def _on_encoder(self, sample: EncoderSample) -> None:
        """Encoder thread: every sample goes to the worker's fusion, and to the odometer in health."""
        self.counters.encoder_samples += 1
        self._odometer.update(sample.position)
        self._wheel.append((sample.t_ns, sample.position))  # they travel to the worker with the next frame

    # -- recordings (robotd record, through the control socket) ---------------------------------------------
    def start_recording(self, path: Path, duration_s: float | None) -> Recorder:
        if path.exists() and (not path.is_dir() or any(path.iterdir())):
            raise FileExistsError(f"{path} exists and is not an empty directory")
        e = self.cfg.encoder
        meta = {"robot_id": self.cfg.robot_id, "robotd_version": __version__, "recorded_by": "robotd record",
                "started_utc": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())}  # fmt: skip
        recorder = Recorder(path, self._ring, self.camera_model, self._nominal_fps,
                            encoder=e.wheel if self._has_encoder else None,
                            duration_s=duration_s, metadata=meta)  # fmt: skip
        self._recorder = recorder
        return recorder

    def stop_recording(self, recorder: Recorder) -> None:
        if self._recorder is recorder:
            self._recorder = None
        recorder.stop()

    async def _start_control(self, stack: contextlib.AsyncExitStack) -> None:
        where = self.cfg.control.socket
        if where is None:
            return
        control = ControlServer(Path(where), self.start_recording, self.stop_recording)
        try:
            await control.start()
        except OSError as e:  # e.g. run by hand where /run/robotd does not exist: everything else still works
            print(f"robotd: control socket {where} not available ({e}); `robotd record` is off", file=sys.stderr)
            return
        stack.push_async_callback(control.close)

    # -- event loop -----------------------------------------------------------------------------------------
    def _on_capture_finished(self, capture: Capture) -> None:
        if capture is not self._capture or capture.error is not None or capture.stopped:
            return  # a camera fault (the supervisor restarts it) or a capture it stopped itself
        self._capture_done = True  # the end of a replay
        self._maybe_finish()

    def _maybe_finish(self) -> None:
        # A replay ends when every frame sent to the worker has come back (processed or dropped).
        if self._capture_done and self._last_seq_done >= self._last_seq_sent:
            self.exit_reason = self.exit_reason or "end of recording"
            self._stop.set()

    def _start_worker(self) -> None:
        e = self.cfg.encoder
        spec = WorkerSpec(self._ring.name, self._ring.slots, self.camera_model, self.cfg.estimator.name,
                          self.cfg.estimator.keyframe, fusion=self._has_encoder,
                          initial_velocity=self._last_velocity, wheel=e.wheel,
                          online_scale=self.cfg.estimator.online_scale,
                          fusion_params=self.cfg.estimator.fusion)  # fmt: skip
        worker = WorkerProcess(spec)
        with self._worker_lock:
            self._worker = worker
        assert self._loop is not None
        self._loop.add_reader(worker.results.fileno(), self._on_results, worker)
        self._loop.add_reader(worker.process.sentinel, self._on_worker_exit, worker)

    def _on_worker_exit(self, worker: WorkerProcess) -> None:
        assert self._loop is not None
        self._loop.remove_reader(worker.process.sentinel)
        with contextlib.suppress(Exception):
            self._on_results(worker)  # what it sent before dying
        self._loop.remove_reader(worker.results.fileno())
        if self._stop.is_set():
            return
        # A crashed worker: continue from the last published pose with a new one.
        with self._worker_lock:
            self._worker = None
        worker.close(timeout_s=0.2)
        self.counters.worker_restarts += 1
        self._slip_events_before = self._slip_events
        self._offset = self._last_pose
        self.counters.dropped_in_worker += max(0, self._last_seq_sent - self._last_seq_done)
        self._last_seq_done = self._last_seq_sent
        self._start_worker()
        self._maybe_finish()

    def _on_results(self, worker: WorkerProcess) -> None:
        conn = worker.results
        try:
            while conn.poll():
                msg = conn.recv()
                if msg[0] == RESULT_POSE:
                    self._publish_pose(msg)
                elif msg[0] == RESULT_DROPPED:
                    self.counters.dropped_in_worker += 1
                elif msg[0] == RESULT_READY:
                    self._worker_ready.set()
                    continue
                self._last_seq_done = max(self._last_seq_done, msg[1])
        except (EOFError, OSError):
            return
        self._maybe_finish()

    def _publish_pose(self, msg: tuple) -> None:
        _, seq, t_ns, arrival_ns, x, y, yaw, vx, wz, cov, quality, source, grey, slip, slip_events, scale = msg
        self._flow_scale = scale
        self._slip_events = self._slip_events_before + slip_events
        px, py, pyaw = compose(self._offset, (x, y, yaw)) if self._offset != (0.0, 0.0, 0.0) else (x, y, yaw)
        self._last_pose = (px, py, pyaw)
        self._last_velocity = (vx, wz)
        pose = Pose(t_ns=t_ns, seq=seq, x_m=px, y_m=py, yaw_rad=pyaw, vx_mps=vx, yaw_rate_rps=wz, cov=cov,
                    quality=min(1.0, max(0.0, quality)), source=source, slip=slip)  # fmt: skip
        self._publisher.publish_pose(pose.model_dump_json())
        now = time.monotonic_ns()
        self._latencies.append((now, (now - arrival_ns) / 1e6))
        self._recent.append(now)
        self.counters.frames_processed += 1
        self._grey = grey
        if self.counters.frames_processed % ILLUMINATOR_EVERY == 0:
            self._illuminator.update(grey)
        if not self._ready:
            self._ready = True
            self.notifier.send("READY=1")

    def health(self, state: str | None = None) -> Health:
        now = time.monotonic_ns()
        horizon = now - int(1e9)
        while self._recent and self._recent[0] < horizon:
            self._recent.popleft()
        while self._latencies and self._latencies[0][0] < horizon:
            self._latencies.popleft()
        lat = np.array([v for _, v in self._latencies]) if self._latencies else np.zeros(1)
        fps = float(len(self._recent))
        reason = ""
        if state is None:
            state = "ok"
            if self._camera_problem is not None:
                state, reason = self._camera_problem
            elif fps < 0.5 * self._nominal_fps and not self._capture_done:
                state, reason = "degraded", f"{fps:.0f} frames a second, under half of {self._nominal_fps:.0f}"
        enc = self._encoder.stats if self._encoder is not None else None
        port_gone = self._encoder is not None and not getattr(self._encoder, "port_open", True)
        if state == "ok" and port_gone:
            state, reason = "degraded", "encoder: the serial port is gone; reopening it"
        return Health(
            state=state,  # type: ignore[arg-type]
            t_ns=now,
            fps=fps,
            frames_dropped=self.counters.frames_dropped,
            worker_restarts=self.counters.worker_restarts,
            latency_ms_p50=round(float(np.percentile(lat, 50)), 3),
            latency_ms_p99=round(float(np.percentile(lat, 99)), 3),
            led_duty=round(self._illuminator.duty, 4),
            encoder_invalid=(enc.invalid + enc.bad_lines) if enc else 0,
            encoder_bad_lines=enc.bad_lines if enc else 0,
            encoder_lost_lines=enc.lost_lines if enc else 0,
            encoder_reconnects=enc.reconnects if enc else 0,
            uptime_s=round((now - self.counters.started_ns) / 1e9, 3),
            frames=self.counters.frames_processed,
            encoder_samples=self.counters.encoder_samples,
            slip_events=self._slip_events,
            grey_level=round(self._grey, 2),
            flow_scale=round(self._flow_scale, 5),
            camera_restarts=self.counters.camera_restarts,
            reason=reason,
        )

    def _publish_health(self, state: str | None = None) -> Health:
        h = self.health(state)
        self._health = h
        self._publisher.publish_health(h.model_dump_json())
        cfg = self.cfg.model_dump(mode="json")
        status = Status(robot_id=self.cfg.robot_id, version=__version__, health=h, config=cfg)
        self._publisher.set_status(status.model_dump_json())
        return h

    async def _health_loop(self) -> None:
        while True:
            await asyncio.sleep(self.cfg.health.period_s)
            self._publish_health()

    async def _watchdog_loop(self) -> None:
        assert self.notifier.watchdog_s is not None
        while True:
            self.notifier.send("WATCHDOG=1")
            await asyncio.sleep(self.notifier.watchdog_s / 2)

    # -- the camera's supervisor ----------------------------------------------------------------------------
    def _start_capture(self) -> None:
        assert self._camera is not None
        capture = Capture(self._camera, self._ring, self, start_seq=self._next_seq)
        capture.start()  # opens the camera: raises if it cannot
        self._last_frame_mono = time.monotonic()
        self._frames_at_start = self.counters.frames_captured
        self._capture = capture

    def _stop_capture(self) -> None:
        capture, self._capture = self._capture, None
        if capture is not None:
            capture.close()

    def _camera_state(self, problem: tuple[str, str] | None) -> None:
        if problem != self._camera_problem:
            self._camera_problem = problem
            if hasattr(self, "_publisher"):
                self._publish_health()  # now, not at the next period: a stall is news

    async def _camera_supervisor(self) -> None:
        """Restarts a camera that stalls (no frame for camera.stall_timeout_s) or fails (raised, or will not
        open), with back-off; health says degraded or failed meanwhile and the rest of the daemon goes on."""
        backoff = 0.5
        timeout = self.cfg.camera.stall_timeout_s
        while True:
            await asyncio.sleep(0.05)
            capture = self._capture
            if capture is None:
                try:
                    await asyncio.get_running_loop().run_in_executor(None, self._start_capture)
                except Exception as e:
                    self._camera_state(("failed", f"camera: {e}; retrying in {backoff:.1f} s"))
                    await asyncio.sleep(backoff)
                    backoff = min(5.0, backoff * 2)
                    continue
                self.counters.camera_restarts += 1
                continue
            if capture.finished.is_set():
                if capture.error is None:
                    return  # the end of a replay
                self._camera_state(("failed", f"camera: {capture.error}"))
                self._stop_capture()
                continue
            stalled = time.monotonic() - self._last_frame_mono
            # A camera just (re)started may take a while for its first frame (libcamera starts the sensor).
            first = self.counters.frames_captured == self._frames_at_start
            if stalled > (max(timeout, FIRST_FRAME_TIMEOUT_S) if first else timeout):
                self._camera_state(("degraded", f"camera: no frame for {stalled:.2f} s; restarting it"))
                await asyncio.get_running_loop().run_in_executor(None, self._stop_capture)
                continue
            backoff = 0.5
            if self._camera_problem is not None and self.counters.frames_captured > self._frames_at_start:
                self._camera_state(None)  # frames again

    # -------------------------------------------------------------------------------------------------------
    async def run(self) -> int:
        self._loop = loop = asyncio.get_running_loop()
        for sig in (signal.SIGTERM, signal.SIGINT):
            loop.add_signal_handler(sig, self._on_signal, sig)
        tasks: list[asyncio.Task] = []
        try:
            async with contextlib.AsyncExitStack() as stack:
                # The LED first (and off), so nothing that fails later can leave it lit.
                self._illuminator = stack.enter_context(self._make_illuminator())
                camera = self._make_camera()
                if self.cfg.camera.faults:
                    from robotd.hardware.faults import FaultyCamera

                    camera = FaultyCamera(camera, self.cfg.camera.faults)
                self._publisher = stack.enter_context(Publisher(self.cfg.robot_id, self.cfg.zenoh))
                cam = self.camera_model
                self._ring = stack.enter_context(FrameRing(None, self.cfg.worker.ring_slots, cam.height, cam.width,
                                                           create=True))  # fmt: skip
                self._has_encoder = self._encoder_expected()
                self._start_worker()
                stack.callback(self._stop_worker)
                # The spawned worker takes a moment to import OpenCV; frames before that would only be dropped.
                await asyncio.wait_for(self._worker_ready.wait(), timeout=WORKER_START_TIMEOUT_S)
                self._camera = camera
                self._illuminator.on()
                try:
                    self._start_capture()
                except Exception as e:  # a camera that will not open: the supervisor keeps trying
                    self._camera_problem = ("failed", f"camera: {e}")
                stack.callback(self._stop_capture)
                await self._start_control(stack)  # closed before the capture: a recording ends with its frames
                self._encoder = self._make_encoder(camera)
                if self._encoder is not None:
                    self._encoder.start(self._on_encoder)
                    stack.push(self._encoder.__exit__)
                self._publish_health()
                tasks.append(asyncio.create_task(self._health_loop()))
                tasks.append(asyncio.create_task(self._camera_supervisor()))
                if self.notifier.watchdog_s:
                    tasks.append(asyncio.create_task(self._watchdog_loop()))
                await self._stop.wait()
                self.notifier.send("STOPPING=1")
                for t in tasks:
                    t.cancel()
                self._illuminator.off()
                self._publish_health("stopped")
        finally:
            for sig in (signal.SIGTERM, signal.SIGINT):
                loop.remove_signal_handler(sig)
            self.notifier.close()
        return 0

    def _on_signal(self, sig: int) -> None:
        self.exit_reason = signal.Signals(sig).name
        self._stop.set()

    def _stop_worker(self) -> None:
        with self._worker_lock:
            worker, self._worker = self._worker, None
        if worker is not None and self._loop is not None:
            for fd in (worker.process.sentinel, worker.results.fileno()):
                with contextlib.suppress(Exception):
                    self._loop.remove_reader(fd)
            worker.close()


def run(cfg: Config, replay: Path | Recording | None) -> int:
    return asyncio.run(Service(cfg, replay=replay).run())
