"""`robotd replay`: the Odometry object over a recording, as fast as it goes, poses written as TUM.

The recording's wheel and IMU go in with each frame as the daemon hands them over: a recording with imu.csv is
replayed with its gyro (the filter turns the readings into the base frame by the recording's own imu mount), and
use_imu=False (`robotd replay --no-imu`) replays it as if it had none, for comparison.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Iterator
from pathlib import Path

import cv2
import numpy as np

from robotd import recording
from robotd.estimator.flow import KeyframeParams
from robotd.estimator.fusion import FusionParams
from robotd.estimator.odometry import Odometry, OdometryPose
from robotd.offline.evaluate import compare
from robotd.tum import Trajectory, TumWriter


def run_odometry(rec: recording.Recording, *, estimator: str = "keyframe", params: KeyframeParams | None = None,
                 fusion: bool = True, online_scale: bool = True, fusion_params: FusionParams | None = None,
                 use_imu: bool = True,
                 ) -> tuple[bool, Odometry, Iterator[tuple[int, OdometryPose, float]]]:  # fmt: skip
    """The Odometry object over a recording's frames in order, as replay and export-mcap drive it.

    With use_imu and a recording that has an IMU, its samples go in with each frame (imu_by_frame) and the
    odometry gets the recording's imu mount; without, none. Returns whether it fuses (the recording has an
    encoder and fusion is on), the odometry, and an iterator of (frame index, pose, seconds the step took)."""
    cv2.setNumThreads(1)  # one core, as on the robot's worker; OpenCV's pool only adds jitter at this size
    fused = fusion and rec.encoder is not None and estimator == "keyframe"
    with_imu = use_imu and rec.imu is not None
    odo = Odometry(rec.camera, estimator=estimator, params=params, fusion=fused, online_scale=online_scale,
                   fusion_params=fusion_params, imu_rotation=rec.imu.info.rotation() if with_imu else None,
                   **({"wheel": rec.encoder.info} if rec.encoder is not None else {}))  # fmt: skip

    def steps() -> Iterator[tuple[int, OdometryPose, float]]:
        wheel = rec.wheel_by_frame()
        imu = rec.imu_by_frame()
        frames, stamps = rec.frames, rec.t_ns.tolist()
        for i in range(len(rec)):
            # Read the frame off the disk before the clock starts: on the robot frames arrive in memory.
            frame = np.array(frames[i])
            samples = next(wheel) if fused else ()
            imu_samples = next(imu) if with_imu else ()
            t0 = time.perf_counter()
            pose = odo.step(frame, stamps[i], samples, imu_samples)
            yield i, pose, time.perf_counter() - t0

    return fused, odo, steps()


def replay(
    rec_path: Path,
    out: Path,
    *,
    estimator: str = "keyframe",
    params: KeyframeParams | None = None,
    fusion: bool = True,
    online_scale: bool = True,
    fusion_params: FusionParams | None = None,
    use_imu: bool = True,
    progress: Callable[[int, int], None] | None = None,
) -> dict:
    """Runs the odometry over a recording, writes one pose per frame to `out`, returns the summary.

    Fused with the wheel when the recording has an encoder and fusion is on; flow alone otherwise. The IMU goes
    in when the recording has one and use_imu; the summary's "imu" says whether it did, "gyro_bias_rps" and
    "gyro_latency_s" what the filter learnt of the gyro's bias and of how late its readings are stamped (null
    without)."""
    rec = recording.load(rec_path)
    fused, odo, steps = run_odometry(rec, estimator=estimator, params=params, fusion=fusion,
                                     online_scale=online_scale, fusion_params=fusion_params,
                                     use_imu=use_imu)  # fmt: skip
    n = len(rec)
    xy = np.empty((n, 2))
    yaw = np.empty(n)
    quality = np.empty(n)
    invalid = keyframes = 0
    spent = 0.0
    with open(out, "w", encoding="utf-8") as f:
        tum = TumWriter(f)
        for i, pose, took in steps:
            spent += took
            tum.write(pose.t_ns, pose.x_m, pose.y_m, pose.yaw_rad)
            xy[i] = pose.x_m, pose.y_m
            yaw[i] = pose.yaw_rad
            quality[i] = pose.quality
            invalid += not pose.flow.valid
            keyframes += pose.flow.keyframe
            if progress is not None and (i % 500 == 0 or i == n - 1):
                progress(i + 1, n)
    summary: dict = {
        "recording": str(rec_path),
        "estimator": estimator,
        "fusion": fused,
        "frames": n,
        "ms_per_frame": round(1e3 * spent / n, 4),
        "quality_mean": round(float(quality.mean()), 4),
        "frames_without_flow": invalid,
        "keyframes": keyframes,
        "slip_events": odo.slip_events,
        "flow_scale": round(odo.flow_scale, 5),
        "online_scale": online_scale,
        "imu": fused and use_imu and rec.imu is not None,  # the gyro joins the fusion only
        "gyro_bias_rps": None if odo.gyro_bias_rps is None else round(odo.gyro_bias_rps, 7),
        "gyro_latency_s": None if odo.gyro_latency_s is None else round(odo.gyro_latency_s, 5),
    }
    if rec.truth is not None:
        summary.update(compare(Trajectory(rec.t_ns, xy, yaw), rec.truth))
    return summary
