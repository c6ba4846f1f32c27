"""`robotd export-mcap REC [--est EST.tum] -o OUT.mcap`: a recording as Foxglove opens it.

Topics (Foxglove's own schemas, protobuf-encoded, through foxglove-sdk):
  /camera/image        foxglove.RawImage (mono8), every frame
  /camera/calibration  foxglove.CameraCalibration (plumb_bob), once a second
  /tf                  foxglove.FrameTransform: odom → base_link every pose, base_link → camera (the mount),
                       base_link → imu (the IMU's mount, when the recording has one)
  /odometry/pose       foxglove.PoseInFrame in "odom": the estimate
  /truth/pose          foxglove.PoseInFrame in "odom": truth.tum, when the recording has one
and, in JSON with the JSON schema of robotd's shared message models (robotd.messages):
  /robotd/pose         robotd Pose (quality, source, slip, covariance), every frame
  /robotd/health       robotd Health, once a second
  /encoder             the wheel: t_ns, position, distance_m
  /imu                 the IMU (when the recording has imu.csv), every sample: timestamp, frame_id "imu",
                       angular_velocity {x, y, z} in rad/s and linear_acceleration {x, y, z} (specific force) in
                       m/s², in the IMU's own axes as recorded (the /tf base_link → imu turns them into the base's)

With --est the poses are that file's; without it the estimator runs here over the recording (fused when it
has an encoder, with its gyro when it has an IMU), which also yields /robotd/pose and /robotd/health — health
as this replay measured it. Wheel and IMU samples are exported up to the last frame's time, as the odometry
gets them.
Times are the recording's own clock (CLOCK_MONOTONIC on the robot), the same as in its TUM files.
"""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path

import numpy as np

from robotd import recording
from robotd.errors import OutputError, TrajectoryError, Unavailable
from robotd.estimator.camera_model import CameraModel, mount_rotation
from robotd.estimator.se2 import rotation_to_quaternion, yaw_to_quaternion
from robotd.messages import Health, Pose
from robotd.offline.evaluate import relative_to_start, truth_at
from robotd.tum import read_tum

ODOM, BASE, CAMERA, IMU = "odom", "base_link", "camera", "imu"

_VECTOR3 = {"type": "object", "properties": {a: {"type": "number"} for a in "xyz"}, "required": ["x", "y", "z"]}
IMU_SCHEMA = {
    "type": "object",
    "title": "robotd.Imu",
    "description": "one IMU sample in the IMU's own axes (frame_id imu)",
    "properties": {
        "timestamp": {"type": "object", "properties": {"sec": {"type": "integer"}, "nsec": {"type": "integer"}},
                      "required": ["sec", "nsec"]},
        "frame_id": {"type": "string"},
        "t_ns": {"type": "integer", "description": "the recording's clock (CLOCK_MONOTONIC on the robot)"},
        "angular_velocity": {**_VECTOR3, "description": "rad/s"},
        "linear_acceleration": {**_VECTOR3, "description": "specific force, m/s²"},
    },
    "required": ["timestamp", "frame_id", "angular_velocity", "linear_acceleration"],
}  # fmt: skip


class _Channels:
    def __init__(self, ctx, has_truth: bool, has_encoder: bool, has_robotd: bool, has_imu: bool = False) -> None:
        import foxglove
        from foxglove import channels as ch

        self.image = ch.RawImageChannel("/camera/image", context=ctx)
        self.calibration = ch.CameraCalibrationChannel("/camera/calibration", context=ctx)
        self.tf = ch.FrameTransformChannel("/tf", context=ctx)
        self.pose = ch.PoseInFrameChannel("/odometry/pose", context=ctx)
        self.truth = ch.PoseInFrameChannel("/truth/pose", context=ctx) if has_truth else None
        self.encoder = None
        if has_encoder:
            schema = {"type": "object", "title": "robotd.Encoder",
                      "properties": {"t_ns": {"type": "integer"}, "position": {"type": "integer"},
                                     "distance_m": {"type": "number"}}}  # fmt: skip
            self.encoder = foxglove.Channel("/encoder", schema=schema, context=ctx)
        self.imu = foxglove.Channel("/imu", schema=IMU_SCHEMA, context=ctx) if has_imu else None
        self.robotd_pose = self.robotd_health = None
        if has_robotd:
            self.robotd_pose = foxglove.Channel("/robotd/pose", schema=titled_schema(Pose), context=ctx)
            self.robotd_health = foxglove.Channel("/robotd/health", schema=titled_schema(Health), context=ctx)


# The Foxglove messages robotd builds, shared with the live bridge (robotd/laptop/foxglove.py).
def titled_schema(model) -> dict:
    """A pydantic model's JSON schema, titled robotd.<Model> as Foxglove shows it."""
    schema = model.model_json_schema()
    schema["title"] = f"robotd.{model.__name__}"
    return schema


def imu_message(t_ns: int, gyro, accel, stamp_ns: int | None = None, frame_id: str = IMU) -> dict:
    """An IMU reading on IMU_SCHEMA; stamped at stamp_ns (the reading's own t_ns by default)."""
    g, a, s = gyro, accel, t_ns if stamp_ns is None else stamp_ns
    return {"timestamp": {"sec": s // 1_000_000_000, "nsec": s % 1_000_000_000},
            "frame_id": frame_id, "t_ns": t_ns,
            "angular_velocity": {"x": g[0], "y": g[1], "z": g[2]},
            "linear_acceleration": {"x": a[0], "y": a[1], "z": a[2]}}  # fmt: skip


def timestamp_of(t_ns: int):
    from foxglove.messages import Timestamp

    return Timestamp(sec=t_ns // 1_000_000_000, nsec=t_ns % 1_000_000_000)


def planar_pose(x: float, y: float, yaw: float):
    """A foxglove Pose on the floor (z 0) turned by yaw."""
    from foxglove.messages import Pose as FgPose
    from foxglove.messages import Quaternion, Vector3

    qx, qy, qz, qw = yaw_to_quaternion(yaw)
    return FgPose(position=Vector3(x=x, y=y, z=0.0), orientation=Quaternion(x=qx, y=qy, z=qz, w=qw))


def _pose_in_frame(t_ns: int, x: float, y: float, yaw: float):
    from foxglove.messages import PoseInFrame

    return PoseInFrame(timestamp=timestamp_of(t_ns), frame_id=ODOM, pose=planar_pose(x, y, yaw))


def frame_transform(t_ns: int, parent: str, child: str, xyz, q):
    from foxglove.messages import FrameTransform, Quaternion, Vector3

    return FrameTransform(timestamp=timestamp_of(t_ns), parent_frame_id=parent, child_frame_id=child,
                          translation=Vector3(x=float(xyz[0]), y=float(xyz[1]), z=float(xyz[2])),
                          rotation=Quaternion(x=q[0], y=q[1], z=q[2], w=q[3]))  # fmt: skip


def _calibration(t_ns: int, cam: CameraModel):
    from foxglove.messages import CameraCalibration

    i = cam.intrinsics
    d = list(cam.distortion) + [0.0] * max(0, 5 - len(cam.distortion))
    return CameraCalibration(timestamp=timestamp_of(t_ns), frame_id=CAMERA, width=cam.width, height=cam.height,
                             distortion_model="plumb_bob", D=d[:5], K=[i.fx, 0.0, i.cx, 0.0, i.fy, i.cy, 0.0, 0.0, 1.0],
                             R=[1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0],
                             P=[i.fx, 0.0, i.cx, 0.0, 0.0, i.fy, i.cy, 0.0, 0.0, 0.0, 1.0, 0.0])  # fmt: skip


def export(rec_path: Path, out: Path, est_path: Path | None = None, *, fusion: bool = True,
           progress: Callable[[int, int], None] | None = None) -> dict:  # fmt: skip
    try:
        import foxglove
        from foxglove.messages import RawImage
    except ImportError:
        raise Unavailable("export-mcap needs foxglove-sdk: pip install 'robotd[laptop]'") from None

    rec = recording.load(rec_path)
    n = len(rec)
    est = read_tum(est_path) if est_path is not None else None
    est_at: dict[int, int] = {}
    if est is not None:
        est_at = {int(t): k for k, t in enumerate(est.t_ns.tolist())}
        if not est_at.keys() & set(rec.t_ns.tolist()):
            raise TrajectoryError(f"{est_path}: none of its timestamps is a frame of {rec_path}; "
                                  "is it the trajectory of this recording?")  # fmt: skip
    steps = None
    if est is None:
        from robotd.offline.replay import run_odometry

        _, odo, steps = run_odometry(rec, fusion=fusion)
    truth = relative_to_start(truth_at(rec.truth, rec.t_ns)) if rec.truth is not None else None

    ctx = foxglove.Context()
    try:
        writer = foxglove.open_mcap(out, allow_overwrite=True, context=ctx)
    except Exception as e:
        raise OutputError(f"cannot write {out}: {e}") from None
    c = _Channels(ctx, truth is not None, rec.encoder is not None, est is None, rec.imu is not None)
    cam = rec.camera
    m = cam.mount
    mount_q = rotation_to_quaternion(mount_rotation(m))
    imu_q = rotation_to_quaternion(rec.imu.info.rotation()) if rec.imu is not None else None
    imu = rec.imu_by_frame()  # likewise for the IMU
    stamps = rec.t_ns.tolist()
    wheel = rec.wheel_by_frame()  # the samples up to each frame's time, as the odometry gets them
    enc_dist = rec.encoder.distance_m().tolist() if rec.encoder is not None else []
    j = 0  # encoder samples logged so far
    counts = {"frames": 0, "poses": 0, "health": 0, "encoder": 0, "imu": 0}
    second: list[tuple[float, float, str]] = []  # (step ms, quality, source) in the current second
    second_start = next_calibration = stamps[0]
    try:
        for i in range(n):
            t = stamps[i]
            for t_enc, position in next(wheel):
                c.encoder.log({"t_ns": t_enc, "position": position, "distance_m": enc_dist[j]}, log_time=t_enc)
                j += 1
            for sample in next(imu):
                c.imu.log(imu_message(sample.t_ns, sample.gyro, sample.accel), log_time=sample.t_ns)
                counts["imu"] += 1
            frame = np.ascontiguousarray(rec.frames[i])
            c.image.log(RawImage(timestamp=timestamp_of(t), frame_id=CAMERA, width=cam.width, height=cam.height,
                                 encoding="mono8", step=cam.width, data=frame.tobytes()), log_time=t)  # fmt: skip
            counts["frames"] += 1
            if t >= next_calibration:
                next_calibration = t + 1_000_000_000
                c.calibration.log(_calibration(t, cam), log_time=t)
                c.tf.log(frame_transform(t, BASE, CAMERA, (m.x_m, m.y_m, m.height_m), mount_q), log_time=t)
                if imu_q is not None:  # the format gives the IMU's axes, not its place: at base_link's origin
                    c.tf.log(frame_transform(t, BASE, IMU, (0.0, 0.0, 0.0), imu_q), log_time=t)
            pose_xyyaw = None
            if steps is not None:
                _, p, took = next(steps)
                pose_xyyaw = (p.x_m, p.y_m, p.yaw_rad)
                c.robotd_pose.log(Pose(t_ns=t, seq=i, x_m=p.x_m, y_m=p.y_m, yaw_rad=p.yaw_rad, vx_mps=p.vx_mps,
                                       yaw_rate_rps=p.yaw_rate_rps, cov=p.cov.ravel().tolist(),
                                       quality=min(1.0, max(0.0, p.quality)), source=p.source,
                                       slip=p.slip).model_dump(mode="json"), log_time=t)  # fmt: skip
                second.append((1e3 * took, p.quality, p.source))
                if t - second_start >= 1_000_000_000 or i == n - 1:
                    _log_health(c, t, second, (t - stamps[0]) / 1e9, i + 1, j, odo.slip_events, counts["imu"],
                                odo.gyro_bias_rps)  # fmt: skip
                    counts["health"] += 1
                    second, second_start = [], t
            elif t in est_at:
                k = est_at[t]
                pose_xyyaw = (float(est.xy[k, 0]), float(est.xy[k, 1]), float(est.yaw[k]))
            if pose_xyyaw is not None:
                x, y, yaw = pose_xyyaw
                c.pose.log(_pose_in_frame(t, x, y, yaw), log_time=t)
                c.tf.log(frame_transform(t, ODOM, BASE, (x, y, 0.0), yaw_to_quaternion(yaw)), log_time=t)
                counts["poses"] += 1
            if truth is not None:
                c.truth.log(_pose_in_frame(t, float(truth.xy[i, 0]), float(truth.xy[i, 1]), float(truth.yaw[i])),
                            log_time=t)  # fmt: skip
            if progress is not None and (i % 500 == 0 or i == n - 1):
                progress(i + 1, n)
    finally:
        writer.close()
    counts["encoder"] = j
    return {"mcap": str(out), "recording": str(rec_path), "poses_from": str(est_path) if est_path else "estimator",
            **counts, "truth": truth is not None}  # fmt: skip


def _log_health(c: _Channels, t: int, second: list, uptime_s: float, frames: int, enc: int, slips: int,
                imu: int = 0, gyro_bias_rps: float | None = None) -> None:  # fmt: skip
    ms = np.array([s[0] for s in second]) if second else np.zeros(1)
    h = Health(state="ok", t_ns=t, fps=float(len(second)), frames_dropped=0, worker_restarts=0,
               latency_ms_p50=round(float(np.percentile(ms, 50)), 3),
               latency_ms_p99=round(float(np.percentile(ms, 99)), 3), led_duty=0.0, encoder_invalid=0,
               uptime_s=round(uptime_s, 3), frames=frames, encoder_samples=enc, slip_events=slips,
               imu_samples=imu, gyro_bias_rps=gyro_bias_rps,
               reason="replayed by robotd export-mcap")  # fmt: skip
    c.robotd_health.log(h.model_dump(mode="json"), log_time=t)
