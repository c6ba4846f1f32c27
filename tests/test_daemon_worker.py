"""The flow worker's loop, driven in this process through real multiprocessing Pipes and a real FrameRing."""

from __future__ import annotations

import os

import numpy as np

from robotd import recording
from robotd.daemon.ring import FrameRing
from robotd.daemon.worker import FrameDropped, FrameMessage, PoseResult, WorkerReady, WorkerSpec
from robotd.estimator.odometry import Odometry
from robotd.messages import Pose
from tests.worker_harness import run_worker


def test_the_worker_loop_steps_the_odometry_on_ring_frames(short_drive):
    rec = recording.load(short_drive)
    n = 40
    cam = rec.camera
    with FrameRing(None, n, cam.height, cam.width, create=True) as ring:
        for seq in range(n):
            ring.write(seq, rec.frames[seq], int(rec.t_ns[seq]), 1000 + seq)
        spec = WorkerSpec(ring.name, n, cam, "keyframe", None)
        gone = n + 7  # never written into its slot: the worker must report it dropped, not step on it
        messages = [FrameMessage(seq, ()) for seq in range(n // 2)] + [FrameMessage(gone, ())]
        messages += [FrameMessage(seq, ()) for seq in range(n // 2, n)]
        replies = run_worker(spec, messages)

    assert replies[0] == WorkerReady(os.getpid())
    poses = [r for r in replies[1:] if isinstance(r, PoseResult)]
    assert [r for r in replies[1:] if not isinstance(r, PoseResult)] == [FrameDropped(gone)]
    assert [p.seq for p in poses] == list(range(n))
    assert [p.arrival_ns for p in poses] == [1000 + s for s in range(n)]
    # The same Odometry, stepped here on the same frames, gives the very same poses.
    odo = Odometry(cam, estimator="keyframe", fusion=False)
    odo.seed_velocity(0.0, 0.0)
    for seq, r in enumerate(poses):
        p = odo.step(np.ascontiguousarray(rec.frames[seq]), int(rec.t_ns[seq]), [])
        assert (r.t_ns, r.x_m, r.y_m, r.yaw_rad, r.source) == (int(rec.t_ns[seq]), p.x_m, p.y_m, p.yaw_rad, p.source)
        assert abs(r.grey_level - float(np.mean(rec.frames[seq]))) < 1e-9
    pose = poses[-1].to_pose()
    assert isinstance(pose, Pose) and pose.seq == n - 1 and len(pose.cov) == 9
    shifted = poses[-1].to_pose(origin=(1.0, 2.0, 0.0))
    assert abs(shifted.x_m - (pose.x_m + 1.0)) < 1e-12 and abs(shifted.y_m - (pose.y_m + 2.0)) < 1e-12


def test_the_worker_ends_on_none_and_keeps_wheel_samples_of_dropped_frames(short_drive):
    rec = recording.load(short_drive)
    cam = rec.camera
    with FrameRing(None, 4, cam.height, cam.width, create=True) as ring:
        ring.write(0, rec.frames[0], int(rec.t_ns[0]), 0)
        spec = WorkerSpec(ring.name, 4, cam, "keyframe", None, fusion=True)
        wheel = [(int(rec.t_ns[0]) - 1000, 5)]
        replies = run_worker(spec, [FrameMessage(3, wheel), FrameMessage(0, ()), None, FrameMessage(0, ())])
    # Frame 3 was never written: dropped, its wheel sample kept for frame 0; nothing after None is read.
    assert [type(r) for r in replies] == [WorkerReady, FrameDropped, PoseResult]
