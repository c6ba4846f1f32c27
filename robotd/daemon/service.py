"""`robotd run`: wires the daemon's parts together and owns start-up and shut-down.

The devices come built (drivers.py); everything that holds a resource is entered into one AsyncExitStack in
dependency order and unwound in reverse: the LED (already off), Zenoh, the frame ring, the flow worker
(supervisor.py), the camera (capture.py), the control socket, the encoder, the IMU. The parts talk through callbacks
wired here: capture → frame handoff → worker → pose stream (poses.py) → Zenoh; health.py reads them all. The
loop also publishes the IMU's readings (robotd/<id>/imu), the camera preview (preview.py) and, with ros2.enabled,
the ROS 2 topics (ros2.py) on the same Zenoh session.
"""

from __future__ import annotations

import asyncio
import contextlib
import gc
import logging
import signal
import time
from collections import deque
from collections.abc import Callable
from pathlib import Path
from typing import Any

from robotd import __version__
from robotd.config import Config
from robotd.daemon.capture import CameraSupervisor
from robotd.daemon.control import ControlServer
from robotd.daemon.drivers import Drivers, build_drivers
from robotd.daemon.health import Counters, HealthReporter, LatencyWindow
from robotd.daemon.notify import Notifier
from robotd.daemon.poses import PoseStream
from robotd.daemon.preview import Preview
from robotd.daemon.publisher import Publisher
from robotd.daemon.recorder import Recorder
from robotd.daemon.ring import FrameRing
from robotd.daemon.ros2 import MOUNTS_PERIOD_S, Ros2Publisher
from robotd.daemon.supervisor import StartWorker, WorkerSupervisor
from robotd.daemon.worker import MAX_PENDING, NO_SAMPLES, WorkerProcess, WorkerSpec
from robotd.estimator.imu import ImuSample
from robotd.estimator.wheel import WheelOdometer
from robotd.hardware.encoder import EncoderSample
from robotd.messages import CameraMount, Imu, ImuMount, Mounts, Pose
from robotd.recording import Recording

log = logging.getLogger(__name__)

WORKER_START_TIMEOUT_S = 60.0  # a Pi 2 importing OpenCV from an SD card is slow
IMU_PUBLISH_S = 0.05  # the loop publishes the IMU's readings at least this often (and after every pose)
IMU_WAITING = 1024  # readings kept for the loop to publish (5 s at 200 Hz); beyond, the oldest go

OpenPublisher = Callable[..., Any]  # (robot_id, zenoh section, config=...) -> a Publisher-like context manager


def _asked_fps(d: Drivers) -> Callable[[], float]:
    """The rate asked of the camera, as health judges the frames: picamera2's after its clamp, which it may learn
    only when it opens (the probe at start could not open it), anything else's nominal rate."""
    return lambda: getattr(d.camera, "asked_fps", None) or d.nominal_fps


def _mounts(d: Drivers) -> Mounts:
    """The mounts the daemon works with, for the status query (the Foxglove bridge's base_link → camera, imu)."""
    m, imu = d.camera_model.mount, d.imu_info
    camera = CameraMount(x_m=m.x_m, y_m=m.y_m, height_m=m.height_m, pitch_rad=m.pitch_rad, yaw_rad=m.yaw_rad)
    if imu is None:
        return Mounts(camera=camera)
    return Mounts(camera=camera, imu=ImuMount(roll_rad=imu.roll_rad, pitch_rad=imu.pitch_rad, yaw_rad=imu.yaw_rad))


class Service:
    """The daemon. drivers are the built devices; open_publisher and start_worker are seams for tests (a Zenoh
    session that refuses, a worker that crashes at once)."""

    def __init__(self, cfg: Config, *, drivers: Drivers, notifier: Notifier | None = None,
                 open_publisher: OpenPublisher = Publisher,
                 start_worker: StartWorker = WorkerProcess) -> None:  # fmt: skip
        self.cfg = cfg
        self.drivers = drivers
        self.notifier = notifier or Notifier()
        self._open_publisher = open_publisher
        self.counters = Counters()
        self.odometer = WheelOdometer(cfg.encoder.wheel)  # the wheel's own distance, beside the estimate
        self._wheel: deque[tuple[int, int]] = deque()  # encoder thread → capture thread
        # IMU thread → capture thread. Bounded: a camera that stays down hands no frame over for as long as the
        # IMU goes on (200 a second); the newest wait, as many as the frame pipe's sender would keep (MAX_PENDING).
        self._imu: deque[ImuSample] = deque(maxlen=MAX_PENDING)
        self._imu_out: deque[ImuSample] = deque(maxlen=IMU_WAITING)  # IMU thread → loop, to publish
        self._publisher: Any = None
        self._ros: Ros2Publisher | None = None
        self.preview: Preview | None = None
        self._failed: set[str] = set()  # side outputs that have failed once (logged once each)
        self._recorder: Recorder | None = None
        self._ring: FrameRing | None = None
        self._stop = asyncio.Event()
        self.exit_reason = ""
        self.loop: asyncio.AbstractEventLoop | None = None
        window = LatencyWindow()
        self.poses = PoseStream(self.counters, window, drivers.illuminator, self.notifier)
        self.worker = WorkerSupervisor(self._worker_spec, self.counters, on_pose=self.poses.on_result,
                                       on_lost=self.poses.worker_lost, on_progress=self._maybe_finish,
                                       start_worker=start_worker, max_failures=cfg.worker.max_failures,
                                       failure_window_s=cfg.worker.failure_window_s,
                                       ready_timeout_s=WORKER_START_TIMEOUT_S)  # fmt: skip
        self.camera = CameraSupervisor(drivers.camera, self.counters, stall_timeout_s=cfg.camera.stall_timeout_s,
                                       on_frame=self._hand_over, on_change=self._publish_health_now,
                                       on_end=self._maybe_finish)  # fmt: skip
        self.health = HealthReporter(robot_id=cfg.robot_id, config=cfg.model_dump(mode="json"),
                                     counters=self.counters, window=window, nominal_fps=_asked_fps(drivers),
                                     illuminator=drivers.illuminator, encoder=drivers.encoder, imu=drivers.imu,
                                     problems=(self.worker.problem, self.camera.problem),
                                     finished=lambda: self.camera.ended, mounts=_mounts(drivers))  # fmt: skip

    # -- called from other threads ---------------------------------------------------------------------------
    def _hand_over(self, seq: int) -> None:
        """Capture thread: frame seq is in the ring; it goes to the worker (and a recording) with the wheel and
        IMU samples that came since the last frame."""
        n, m = len(self._wheel), len(self._imu)
        # deque.popleft is thread-safe against the drivers' appends; no list for a frame without samples
        wheel = [self._wheel.popleft() for _ in range(n)] if n else NO_SAMPLES
        imu = [self._imu.popleft() for _ in range(m)] if m else NO_SAMPLES
        recorder = self._recorder  # one read: the loop may swap it meanwhile
        preview = self.preview
        if preview is not None:
            preview.frame_captured(seq)
        if recorder is not None:
            recorder.offer(seq, wheel, imu)
        if not self.worker.send_frame(seq, wheel, imu):
            self.counters.dropped_at_capture += 1

    def _on_encoder(self, sample: EncoderSample) -> None:
        """Encoder thread: every sample goes to the worker's fusion, and to the odometer in health."""
        self.counters.encoder_samples += 1
        self.odometer.update(sample.position)
        self._wheel.append((sample.t_ns, sample.position))  # they travel to the worker with the next frame

    def _on_imu(self, sample: ImuSample) -> None:
        """IMU thread: every reading goes to the worker's filter with the next frame."""
        self.counters.imu_samples += 1
        self._imu.append(sample)
        self._imu_out.append(sample)

    # -- recordings (robotd record, through the control socket) ---------------------------------------------
    def start_recording(self, path: Path, duration_s: float | None) -> Recorder:
        if path.exists() and (not path.is_dir() or any(path.iterdir())):
            raise FileExistsError(f"{path} exists and is not an empty directory")
        assert self._ring is not None
        d = self.drivers
        meta = {"robot_id": self.cfg.robot_id, "robotd_version": __version__, "recorded_by": "robotd record",
                "started_utc": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())}  # fmt: skip
        recorder = Recorder(path, self._ring, d.camera_model, d.nominal_fps,
                            encoder=self.cfg.encoder.wheel if d.fuse_wheel else None, imu=d.imu_info,
                            duration_s=duration_s, metadata=meta)  # fmt: skip
        self._recorder = recorder
        log.info("recording to %s", path)
        return recorder

    def stop_recording(self, recorder: Recorder) -> None:
        if self._recorder is recorder:
            self._recorder = None
            log.info("recording to %s ends", recorder.path)
        recorder.stop()

    async def _start_control(self, stack: contextlib.AsyncExitStack) -> None:
        where = self.cfg.control.socket
        if where is None:
            return
        control = ControlServer(Path(where), self.start_recording, self.stop_recording)
        try:
            await control.start()
        except OSError as e:  # e.g. run by hand where /run/robotd does not exist: everything else still works
            log.warning("control socket %s not available (%s); `robotd record` is off", where, e)
            return
        log.info("control socket %s", where)
        stack.push_async_callback(control.close)

    # -- the loop's side -------------------------------------------------------------------------------------
    def _worker_spec(self) -> WorkerSpec:
        assert self._ring is not None
        e, est, d = self.cfg.encoder, self.cfg.estimator, self.drivers
        rotation = None if d.imu is None or d.imu_info is None else tuple(d.imu_info.rotation().ravel().tolist())
        return WorkerSpec(self._ring.name, self._ring.slots, d.camera_model, est.name, est.keyframe,
                          fusion=d.fuse_wheel, initial_velocity=self.poses.last_velocity, wheel=e.wheel,
                          online_scale=est.online_scale, fusion_params=self.cfg.fusion_params(),
                          imu_rotation=rotation)  # fmt: skip

    def _maybe_finish(self) -> None:
        # A replay ends when every frame sent to the worker has come back (processed or dropped).
        if self.camera.ended and self.worker.idle:
            self.stop("end of recording")

    def _publish_imu(self) -> None:
        """The IMU readings that came since the last call: robotd/<id>/imu (while someone subscribes) and ROS."""
        n = len(self._imu_out)
        if not n:
            return
        samples = [self._imu_out.popleft() for _ in range(n)]
        pub = self._publisher
        if pub.has_imu_subscribers():
            for s in samples:
                pub.publish_imu(Imu(t_ns=s.t_ns, gyro_rps=s.gyro, accel_mps2=s.accel).model_dump_json())
        if self._ros is not None:
            self._ros.publish_imu(samples)

    def _after_pose(self, pose: Pose, arrival_ns: int) -> None:
        # After the worker's whole batch of results: a pose waiting behind this one goes out on its JSON key first.
        assert self.loop is not None
        self.loop.call_soon(self._publish_beside, pose, arrival_ns)

    def _survive(self, what: str, publish: Callable[[], None]) -> None:
        """publish(); a failure is logged (once for each what) and the daemon goes on: a side output — ROS 2,
        the IMU key — must never cost a pose, nor stop for the rest of the run after one bad sample."""
        try:
            publish()
        except Exception:
            if what not in self._failed:
                self._failed.add(what)
                log.exception("%s failed (logged once; the daemon goes on)", what)

    def _publish_beside(self, pose: Pose, arrival_ns: int) -> None:
        """The ROS 2 topics of a pose published on robotd/<id>/pose, and the IMU readings that came meanwhile."""
        if getattr(self._publisher, "closed", True):
            return  # came in while the daemon shut down
        if self._ros is not None and not self._ros.closed:
            self._survive("publishing the pose on ROS 2", lambda: self._ros.publish_pose(pose, arrival_ns))
        if self._imu_out:
            self._survive("publishing IMU readings", self._publish_imu)

    async def _imu_loop(self) -> None:
        while True:  # when no pose comes (a camera down) the readings still go out
            await asyncio.sleep(IMU_PUBLISH_S)
            self._survive("publishing IMU readings", self._publish_imu)

    async def _mounts_loop(self) -> None:
        assert self._ros is not None
        while True:
            self._survive("re-sending the ROS 2 mounts", self._ros.publish_mounts)
            await asyncio.sleep(MOUNTS_PERIOD_S)

    def _publish_health_now(self) -> None:
        self.health.publish()

    async def _health_loop(self) -> None:
        while True:
            await asyncio.sleep(self.cfg.health.period_s)
            self.health.publish()

    async def _watchdog_loop(self) -> None:
        assert self.notifier.watchdog_s is not None
        while True:
            self.notifier.send("WATCHDOG=1")
            await asyncio.sleep(self.notifier.watchdog_s / 2)

    def stop(self, reason: str) -> None:
        """Asks the daemon to shut down (the first reason given is the one reported)."""
        self.exit_reason = self.exit_reason or reason
        self._stop.set()

    def _on_signal(self, sig: int) -> None:
        self.stop(signal.Signals(sig).name)

    async def run(self) -> int:
        self.loop = loop = asyncio.get_running_loop()
        for sig in (signal.SIGTERM, signal.SIGINT):
            loop.add_signal_handler(sig, self._on_signal, sig)
        d, cfg = self.drivers, self.cfg
        tasks: list[asyncio.Task] = []
        try:
            async with contextlib.AsyncExitStack() as stack:
                stack.callback(d.illuminator.close)  # built (and off) before anything else; dark last of all
                publisher = stack.enter_context(self._open_publisher(cfg.robot_id, cfg.zenoh,
                                                                     config=cfg.model_dump(mode="json")))  # fmt: skip
                log.info("zenoh session open; publishing under robotd/%s/", cfg.robot_id)
                self.health.sink = publisher
                self.poses.publish = publisher.publish_pose
                self._publisher = publisher
                cam = d.camera_model
                if cfg.ros2.enabled:  # closed before the session it publishes on
                    self._ros = Ros2Publisher(publisher.session, cfg.ros2, camera=cam.mount, imu=d.imu_info)
                    stack.callback(self._ros.close)
                if self._ros is not None or d.imu is not None:
                    self.poses.after_publish = self._after_pose
                self._ring = stack.enter_context(FrameRing(None, cfg.worker.ring_slots, cam.height, cam.width,
                                                           create=True))  # fmt: skip
                self.preview = Preview(self._ring, publisher, d.illuminator, hz=cfg.preview.hz,
                                       jpeg_quality=cfg.preview.jpeg_quality)  # fmt: skip
                stack.callback(self.preview.close)  # before the ring it reads closes
                self.worker.start()
                stack.callback(self.worker.close)
                # The spawned worker takes a moment to import OpenCV; frames before that would only be dropped.
                await self.worker.wait_ready(WORKER_START_TIMEOUT_S)
                gc.collect()
                gc.freeze()  # what start-up built lives for good: out of the collector's way while frames flow
                d.illuminator.on()
                self.camera.start(self._ring)
                stack.callback(self.camera.close)
                await self._start_control(stack)  # closed before the capture: a recording ends with its frames
                if d.imu is not None:  # before the encoder: a serial encoder feeds the IMU from its first line
                    d.imu.start(self._on_imu)
                    stack.callback(d.imu.close)
                    log.info("imu started (%s)", type(d.imu).__name__)
                if d.encoder is not None:
                    d.encoder.start(self._on_encoder)
                    stack.callback(d.encoder.close)
                    log.info("encoder started (%s)", type(d.encoder).__name__)
                self.health.publish()
                tasks.append(asyncio.create_task(self._health_loop()))
                tasks.append(asyncio.create_task(self.camera.run()))
                tasks.append(asyncio.create_task(self.preview.run()))
                if d.imu is not None:
                    tasks.append(asyncio.create_task(self._imu_loop()))
                if self._ros is not None:
                    tasks.append(asyncio.create_task(self._mounts_loop()))
                if self.notifier.watchdog_s:
                    tasks.append(asyncio.create_task(self._watchdog_loop()))
                log.info("running")
                await self._stop.wait()
                log.info("shutting down: %s", self.exit_reason)
                self.notifier.send("STOPPING=1")
                for t in tasks:
                    t.cancel()
                if d.imu is not None:  # its last readings out, and counted, before the last health
                    d.imu.close()
                    self._publish_imu()
                d.illuminator.off()
                self.health.publish("stopped")
        finally:
            for sig in (signal.SIGTERM, signal.SIGINT):
                loop.remove_signal_handler(sig)
            self.notifier.close()
            gc.unfreeze()
        log.info("stopped")
        return 0


def run(cfg: Config, replay: Path | Recording | None) -> int:
    with build_drivers(cfg, replay=replay) as drivers:
        return asyncio.run(Service(cfg, drivers=drivers).run())
