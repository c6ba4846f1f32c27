"""`robotd foxglove`: a Foxglove WebSocket server (foxglove-sdk) showing robots live, bridged from their Zenoh keys.

Topics, per robot (<id> its robot_id), created when the robot is first heard from:
  /<id>/pose          foxglove.PoseInFrame in odom, every pose
  /<id>/tf            foxglove.FrameTransforms: odom → base_link, every pose
  /<id>/path          foxglove.PosesInFrame in odom: the path so far, a pose every PATH_STEP_M (thinned to at
                      most PATH_MAX_POSES on a long drive), twice a second
  /<id>/robotd/pose   robotd's Pose as JSON (quality, source, slip, covariance, speeds), every pose
  /<id>/health        robotd's Health as JSON, once a second
  /<id>/imu           the IMU as JSON, the schema of export-mcap's /imu (robotd.Imu), every reading
  /<id>/camera/image  foxglove.CompressedImage (jpeg), the camera preview
  /<id>/camera/info   robotd's ImageInfo as JSON (grey level, LED duty) beside each preview
Foxglove's own schemas go protobuf-encoded, robotd's models as JSON with their JSON schema (pydantic's).

Frames: with --robot naming one robot, odom, base_link, imu and camera, the names of export-mcap (and of the
daemon's ROS 2 /tf but for imu_link, camera_link); with a wildcard, each robot's own tree, <id>/odom → <id>/base_link,
so that a fleet's transforms do not overwrite each other. base_link → camera and base_link → imu come from the
mounts in the daemon's configuration, which its status queryable (robotd/<id>/status) answers with: asked when
the robot appears (again every STATUS_RETRY_S until it answers) and re-sent on /<id>/tf every STATIC_EVERY_S, so
that a client that subscribes late gets them too.

Stamps: the daemon stamps with the robot's CLOCK_MONOTONIC; Foxglove's timeline, and its 3D panel's transform
look-ups, are wall-clock. Each robot's stamps are moved onto this laptop's clock by one offset taken at its
first message (so they keep the robot's own spacing) and taken again when one lands more than a second away
from its arrival (the robot rebooted, or the link stalled that long).

The preview is only subscribed on Zenoh while a Foxglove client subscribes to the robot's camera topic: the
daemon encodes JPEGs only while someone subscribes, and a bridge left running should not make it.

Zenoh's and the server's threads only put what arrived on a queue; the main thread parses with the shared
message models and logs to the channels (building Foxglove's messages only for channels someone subscribes to).
"""

from __future__ import annotations

import math
import queue
import signal
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import NamedTuple

from pydantic import ValidationError

from robotd.errors import Unavailable, UsageError
from robotd.estimator.se2 import rotation_to_quaternion, yaw_to_quaternion
from robotd.laptop.export_mcap import frame_transform, imu_message, planar_pose, timestamp_of, titled_schema
from robotd.laptop.listen import is_one_robot, open_session, zenoh_config
from robotd.messages import Health, ImageInfo, Imu, Pose, Status, key

PATH_STEP_M = 0.01  # a path pose per cm of travel (or per PATH_TURN_RAD of turn on the spot)
PATH_TURN_RAD = math.radians(2.0)
PATH_MAX_POSES = 2000  # past it every other pose goes and the step doubles: a long patrol costs what a short one does
PATH_EVERY_S = 0.5
REBASE_NS = 1_000_000_000
STATUS_RETRY_S = 5.0
STATIC_EVERY_S = 1.0
KINDS = ("pose", "health", "imu", "image")
CAMERA_TOPIC = "camera/image"
# Samples waiting for the main thread: 4 robots' poses and IMU for ~25 s. Past it new samples are dropped
# (counted), so a main thread that cannot keep up costs samples, never the laptop's memory.
INBOX_MAX = 100_000
MAX_EVENTS_PER_PUMP = 5000


class WallClock:
    """One robot's CLOCK_MONOTONIC stamps as this laptop's wall-clock nanoseconds (see the module's docstring)."""

    def __init__(self) -> None:
        self.offset_ns: int | None = None

    def wall_ns(self, t_ns: int, arrival_ns: int) -> int:
        if self.offset_ns is None or abs(t_ns + self.offset_ns - arrival_ns) > REBASE_NS:
            self.offset_ns = arrival_ns - t_ns
        return t_ns + self.offset_ns


class PathTrace:
    """The path so far as Foxglove poses: one each `step_m` of travel or `turn_rad` of turn, at most `max_poses`.
    When full, every other pose goes and the step doubles, so the whole path stays, ever coarser, at a bounded
    cost to keep and to send."""

    def __init__(self, step_m: float = PATH_STEP_M, turn_rad: float = PATH_TURN_RAD,
                 max_poses: int = PATH_MAX_POSES) -> None:  # fmt: skip
        self._steps = (step_m, turn_rad)
        self.step_m, self.turn_rad, self.max_poses = step_m, turn_rad, max_poses
        self.points: list[tuple[float, float, float]] = []  # (x, y, yaw) of each kept pose
        self.poses: list = []  # the same as foxglove.messages.Pose, made once per kept point
        self.changed = False

    def add(self, x: float, y: float, yaw: float) -> bool:
        if self.points:
            lx, ly, lyaw = self.points[-1]
            turn = abs(math.remainder(yaw - lyaw, math.tau))
            if math.hypot(x - lx, y - ly) < self.step_m and turn < self.turn_rad:
                return False
        self.points.append((x, y, yaw))
        self.poses.append(planar_pose(x, y, yaw))
        if len(self.poses) > self.max_poses:
            self.points, self.poses = self.points[::2], self.poses[::2]
            self.step_m *= 2.0
            self.turn_rad *= 2.0
        self.changed = True
        return True

    def clear(self) -> None:
        self.points, self.poses, self.changed = [], [], True
        self.step_m, self.turn_rad = self._steps


class Arrival(NamedTuple):
    """A Zenoh sample as it arrived (zenoh's thread → the main thread)."""

    key_expr: str
    payload: bytes
    attachment: bytes | None
    arrival_ns: int  # this laptop's wall clock


class Subscription(NamedTuple):
    """A Foxglove client subscribed to, or unsubscribed from, a topic (the server's thread → the main thread)."""

    client_id: int
    topic: str
    subscribed: bool


class StatusReply(NamedTuple):
    """A daemon's answer to robotd/<id>/status (zenoh's thread → the main thread)."""

    robot_id: str
    payload: bytes


@dataclass(eq=False)
class RobotTopics:
    """One robot's channels, frames, clock, path and counts."""

    robot_id: str
    channels: dict
    frames: dict[str, str]
    clock: WallClock = field(default_factory=WallClock)
    path: PathTrace = field(default_factory=PathTrace)
    counts: dict[str, int] = field(default_factory=lambda: dict.fromkeys(KINDS, 0))
    gaps: int = 0
    restarts: int = 0
    last_seq: int = -1
    last_pose: Pose | None = None
    last_stamp_ns: int = 0
    path_sent_at: float = 0.0
    mounts: list | None = None  # [(child frame, xyz, quaternion xyzw)] from the daemon's status, once it answered
    status_asked_at: float = -math.inf
    static_sent_at: float = -math.inf

    def close(self) -> None:
        for ch in self.channels.values():
            ch.close()


def _robot_topics(ctx, robot_id: str, one_robot: bool) -> RobotTopics:
    import foxglove
    from foxglove import channels as ch

    from robotd.laptop.export_mcap import IMU_SCHEMA  # one /imu schema for the live and the recorded IMU

    p = f"/{robot_id}"
    channels = {
        "pose": ch.PoseInFrameChannel(f"{p}/pose", context=ctx),
        "tf": ch.FrameTransformsChannel(f"{p}/tf", context=ctx),
        "path": ch.PosesInFrameChannel(f"{p}/path", context=ctx),
        "robotd_pose": foxglove.Channel(f"{p}/robotd/pose", schema=titled_schema(Pose), context=ctx),
        "health": foxglove.Channel(f"{p}/health", schema=titled_schema(Health), context=ctx),
        "imu": foxglove.Channel(f"{p}/imu", schema=IMU_SCHEMA, context=ctx),
        "image": ch.CompressedImageChannel(f"{p}/{CAMERA_TOPIC}", context=ctx),
        "image_info": foxglove.Channel(f"{p}/camera/info", schema=titled_schema(ImageInfo), context=ctx),
    }
    names = ("odom", "base_link", "imu", "camera")
    frames = {n: n if one_robot else f"{robot_id}/{n}" for n in names}
    return RobotTopics(robot_id, channels, frames)


class Bridge:
    """robotd's Zenoh keys of the robots matching `robot` onto the channels of a foxglove Context.

    attach() declares the Zenoh subscribers; the SDK's server calls on_subscribe/on_unsubscribe (it is the
    server's listener); pump() does the work, on one thread."""

    def __init__(self, robot: str, ctx) -> None:
        self.robot = robot
        self.ctx = ctx
        self.one_robot = is_one_robot(robot)
        self.robots: dict[str, RobotTopics] = {}
        self.inbox: queue.Queue[Arrival | Subscription | StatusReply] = queue.Queue(INBOX_MAX)
        self.malformed = 0
        self.dropped = 0  # samples that found the inbox full
        self.clients: set[int] = set()
        self._session = None
        self._subs: list = []
        self._camera_clients: dict[str, set[int]] = {}
        self._image_subs: dict[str, object] = {}

    # zenoh's threads
    def on_sample(self, sample) -> None:
        att = sample.attachment
        try:
            self.inbox.put_nowait(Arrival(str(sample.key_expr), sample.payload.to_bytes(),
                                          att.to_bytes() if att is not None else None, time.time_ns()))  # fmt: skip
        except queue.Full:  # zenoh's thread must not wait: the sample is lost, and counted
            self.dropped += 1

    # the server's threads (the SDK calls these as its ServerListener)
    def on_subscribe(self, client, channel) -> None:
        self.inbox.put(Subscription(client.id, channel.topic, True))

    def on_unsubscribe(self, client, channel) -> None:
        self.inbox.put(Subscription(client.id, channel.topic, False))

    def _on_status_reply(self, robot_id: str):
        def on_reply(reply) -> None:  # zenoh's thread
            if reply.ok is not None:
                self.inbox.put(StatusReply(robot_id, reply.ok.payload.to_bytes()))

        return on_reply

    # main thread
    def attach(self, session) -> None:
        self._session = session
        self._subs = [session.declare_subscriber(key(self.robot, k), self.on_sample) for k in ("pose", "health", "imu")]

    def detach(self) -> None:
        for s in [*self._subs, *self._image_subs.values()]:
            s.undeclare()
        self._subs, self._image_subs = [], {}
        self._session = None  # about to close: a last pump() must not ask it for anything

    def pump(self, timeout_s: float) -> int:
        """Handles what arrived, waiting at most timeout_s for the first; the number of events handled."""
        n = 0
        try:
            event = self.inbox.get(timeout=timeout_s)
            while True:
                self._handle(event)
                n += 1
                if n >= MAX_EVENTS_PER_PUMP:  # paths and mounts go out even while events pour in
                    break
                event = self.inbox.get_nowait()
        except queue.Empty:
            pass
        now = time.monotonic()
        self._send_paths(now)
        self._send_mounts(now)
        return n

    def _handle(self, event: Arrival | Subscription | StatusReply) -> None:
        if isinstance(event, Arrival):
            parts = event.key_expr.split("/")
            if len(parts) != 3 or parts[2] not in KINDS:
                return
            r = self._robot(parts[1])
            try:
                getattr(self, f"_on_{parts[2]}")(r, event.payload, event.attachment, event.arrival_ns)
            except ValidationError:
                self.malformed += 1
        elif isinstance(event, StatusReply):
            self._on_status(event.robot_id, event.payload)
        else:
            self.clients.add(event.client_id)
            parts = event.topic.split("/", 2)  # "", <id>, "camera/image"
            if len(parts) == 3 and parts[2] == CAMERA_TOPIC and parts[1] in self.robots:
                self._camera_subscription(parts[1], event.client_id, event.subscribed)

    def _robot(self, robot_id: str) -> RobotTopics:
        r = self.robots.get(robot_id)
        if r is None:
            r = self.robots[robot_id] = _robot_topics(self.ctx, robot_id, self.one_robot)
            print(f"robotd foxglove: {robot_id} appeared: topics /{robot_id}/…", file=sys.stderr, flush=True)
        return r

    def _camera_subscription(self, robot_id: str, client_id: int, subscribed: bool) -> None:
        clients = self._camera_clients.setdefault(robot_id, set())
        (clients.add if subscribed else clients.discard)(client_id)
        if clients and robot_id not in self._image_subs and self._session is not None:
            self._image_subs[robot_id] = self._session.declare_subscriber(key(robot_id, "image"), self.on_sample)
        elif not clients and robot_id in self._image_subs:
            self._image_subs.pop(robot_id).undeclare()

    def _on_pose(self, r: RobotTopics, payload: bytes, _att, arrival_ns: int) -> None:
        from foxglove.messages import FrameTransforms, PoseInFrame

        p = Pose.model_validate_json(payload)
        r.counts["pose"] += 1
        if r.last_seq >= 0:
            if p.seq > r.last_seq + 1:
                r.gaps += p.seq - r.last_seq - 1
            elif p.seq <= r.last_seq:
                r.restarts += 1  # the daemon started again, and its odom with it: a new path
                r.path.clear()
        r.last_seq = p.seq
        r.last_pose = p
        wall = r.last_stamp_ns = r.clock.wall_ns(p.t_ns, arrival_ns)
        r.path.add(p.x_m, p.y_m, p.yaw_rad)
        ch, fr = r.channels, r.frames
        if ch["pose"].has_sinks() or ch["tf"].has_sinks():
            stamp, pose = timestamp_of(wall), planar_pose(p.x_m, p.y_m, p.yaw_rad)
            if ch["pose"].has_sinks():
                ch["pose"].log(PoseInFrame(timestamp=stamp, frame_id=fr["odom"], pose=pose))
            if ch["tf"].has_sinks():
                q = yaw_to_quaternion(p.yaw_rad)
                tf = frame_transform(wall, fr["odom"], fr["base_link"], (p.x_m, p.y_m, 0.0), q)
                ch["tf"].log(FrameTransforms(transforms=[tf]))
        if ch["robotd_pose"].has_sinks():
            ch["robotd_pose"].log(payload)  # validated: the daemon's JSON is the schema's

    def _on_health(self, r: RobotTopics, payload: bytes, _att, _arrival_ns: int) -> None:
        Health.model_validate_json(payload)
        r.counts["health"] += 1
        r.channels["health"].log(payload)

    def _on_imu(self, r: RobotTopics, payload: bytes, _att, arrival_ns: int) -> None:
        m = Imu.model_validate_json(payload)
        r.counts["imu"] += 1
        if not r.channels["imu"].has_sinks():
            return
        wall = r.clock.wall_ns(m.t_ns, arrival_ns)
        r.channels["imu"].log(imu_message(m.t_ns, m.gyro_rps, m.accel_mps2, wall, r.frames["imu"]))

    def _on_image(self, r: RobotTopics, payload: bytes, attachment: bytes | None, arrival_ns: int) -> None:
        from foxglove.messages import CompressedImage

        if attachment is None:  # the contract: every preview carries its ImageInfo
            self.malformed += 1
            return
        info = ImageInfo.model_validate_json(attachment)
        r.counts["image"] += 1
        wall = r.clock.wall_ns(info.t_ns, arrival_ns)
        r.channels["image"].log(CompressedImage(timestamp=timestamp_of(wall), frame_id=r.frames["camera"], data=payload,
                                                format="jpeg"))  # fmt: skip
        r.channels["image_info"].log(attachment)

    def _on_status(self, robot_id: str, payload: bytes) -> None:
        r = self.robots.get(robot_id)
        if r is None or r.mounts is not None:
            return
        try:
            status = Status.model_validate_json(payload)
        except ValidationError:
            self.malformed += 1
            r.mounts = []  # do not ask again and again
            return
        try:
            r.mounts = mounts_from_status(status)
        except (ValidationError, KeyError, TypeError):  # a configuration without the mounts: none to show
            r.mounts = []

    def _send_mounts(self, now: float) -> None:
        from foxglove.messages import FrameTransforms

        for r in self.robots.values():
            if r.mounts is None:
                if self._session is not None and now - r.status_asked_at >= STATUS_RETRY_S:
                    r.status_asked_at = now
                    self._session.get(key(r.robot_id, "status"), self._on_status_reply(r.robot_id))
                continue
            ch = r.channels["tf"]
            if r.mounts and now - r.static_sent_at >= STATIC_EVERY_S and ch.has_sinks():
                r.static_sent_at = now
                stamp = time.time_ns()
                base = r.frames["base_link"]
                ch.log(FrameTransforms(transforms=[frame_transform(stamp, base, r.frames[child], xyz, q)
                                                   for child, xyz, q in r.mounts]))  # fmt: skip

    def _send_paths(self, now: float) -> None:
        from foxglove.messages import PosesInFrame

        for r in self.robots.values():
            if not r.path.changed or now - r.path_sent_at < PATH_EVERY_S or r.last_pose is None:
                continue
            ch = r.channels["path"]
            if ch.has_sinks():
                p = r.last_pose  # the path reaches the robot, not only its last kept pose
                poses = [*r.path.poses, planar_pose(p.x_m, p.y_m, p.yaw_rad)]
                ch.log(PosesInFrame(timestamp=timestamp_of(r.last_stamp_ns), frame_id=r.frames["odom"], poses=poses))
                r.path.changed = False
                r.path_sent_at = now

    def summary(self, elapsed_s: float) -> dict:
        robots = {rid: {**r.counts, "gaps": r.gaps, "restarts": r.restarts, "path_poses": len(r.path.poses)}
                  for rid, r in sorted(self.robots.items())}  # fmt: skip
        bridged = {k: sum(r.counts[k] for r in self.robots.values()) for k in KINDS}
        return {"duration_s": round(elapsed_s, 3), "robots": robots, "bridged": bridged, "malformed": self.malformed,
                "dropped": self.dropped,
                "clients": len(self.clients)}  # fmt: skip

    def close(self) -> None:
        self.detach()
        for r in self.robots.values():
            r.close()


def mounts_from_status(status: Status) -> list[tuple[str, tuple, tuple]]:
    """base_link → camera and, with an IMU, base_link → imu: [(child frame name, translation xyz, rotation
    quaternion xyzw)]. From the mounts the daemon works with (a replay's or a simulated drive's own calibration,
    as its /tf has them); from its configuration when it is older than Status.mounts. The IMU's place is not
    configured, only its axes: at base_link's origin, as export-mcap puts it."""
    from robotd.config import ImuMount, Mount
    from robotd.estimator import camera_model, imu

    if status.mounts is not None:
        m, im = status.mounts.camera, status.mounts.imu
    else:
        cfg = status.config
        m = Mount.model_validate(cfg["camera"]["calibration"]["mount"])
        has_imu = cfg.get("imu", {}).get("driver", "none") != "none"
        im = ImuMount.model_validate(cfg["imu"]["mount"]) if has_imu else None
    r_cam = camera_model.mount_rotation(camera_model.Mount(m.x_m, m.y_m, m.height_m, m.pitch_rad, m.yaw_rad))
    out = [("camera", (m.x_m, m.y_m, m.height_m), rotation_to_quaternion(r_cam))]
    if im is not None:
        r_imu = imu.mount_rotation(im.roll_rad, im.pitch_rad, im.yaw_rad)
        out.append(("imu", (0.0, 0.0, 0.0), rotation_to_quaternion(r_imu)))
    return out


def start_server(ctx, listener, host: str, port: int):
    """The SDK's WebSocket server; a port in use is Unavailable (69), an address not of this machine UsageError."""
    import foxglove

    try:
        return foxglove.start_server(name="robotd", host=host, port=port, context=ctx, server_listener=listener)
    except RuntimeError as e:  # FoxgloveError: Failed to bind port: <the OS's reason>
        reason = str(e).removeprefix("FoxgloveError: ").removeprefix("Failed to bind port: ")
        if "in use" in reason:
            raise Unavailable(f"--port {port}: {host}:{port} is already in use (another robotd foxglove?); stop "
                              "it or give another --port") from None  # fmt: skip
        raise UsageError(f"--host {host} --port {port}: cannot serve there: {reason}") from None


def serve(*, robot: str, connect: list[str], zenoh_file: Path | None, host: str, port: int,
          duration_s: float | None) -> dict:  # fmt: skip
    try:
        import foxglove
    except ImportError:
        raise Unavailable("robotd foxglove needs foxglove-sdk: pip install -e '.[laptop]'") from None
    conf = zenoh_config(connect, zenoh_file)
    ctx = foxglove.Context()
    bridge = Bridge(robot, ctx)
    stopping = False

    def on_term(*_: object) -> None:
        nonlocal stopping
        stopping = True

    previous = signal.signal(signal.SIGTERM, on_term)
    t0 = time.monotonic()
    try:
        server = start_server(ctx, bridge, host, port)
        try:
            with open_session(conf) as session:
                bridge.attach(session)
                print(f"robotd foxglove: serving ws://{host}:{server.port} (in Foxglove: Open connection → "
                      f"Foxglove WebSocket) for robotd/{robot}/…", file=sys.stderr, flush=True)  # fmt: skip
                try:
                    while not stopping and (duration_s is None or time.monotonic() - t0 < duration_s):
                        bridge.pump(0.05)
                except KeyboardInterrupt:
                    pass
                bridge.detach()
            bridge.pump(0.0)  # what arrived before the subscribers went
        finally:
            server.stop()
        return bridge.summary(time.monotonic() - t0)
    finally:
        bridge.close()
        signal.signal(signal.SIGTERM, previous)
