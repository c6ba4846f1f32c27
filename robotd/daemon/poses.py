"""The result path: the worker's PoseResults become published Poses, one unbroken line across worker restarts.

Each pose also feeds the latency window, the counters health reports, every ILLUMINATOR_EVERY-th frame's
grey level the LED's loop, and the first one tells systemd the daemon is ready. after_publish(pose, arrival_ns),
when set, runs once the pose is out on robotd/<id>/pose and its latency taken (the service defers the ROS 2
topics from there until the worker's batch of results is out).
"""

from __future__ import annotations

import logging
import time
from collections.abc import Callable

from robotd.daemon.health import Counters, LatencyWindow
from robotd.daemon.notify import Notifier
from robotd.daemon.worker import SE2, PoseResult
from robotd.hardware.illuminator import Illuminator
from robotd.messages import Pose

log = logging.getLogger(__name__)

ILLUMINATOR_EVERY = 8  # frames between steps of the LED loop: slower than the camera's exposure settles


class PoseStream:
    """publish(json) sends a pose (the publisher's publish_pose); set it before the first result comes."""

    def __init__(self, counters: Counters, window: LatencyWindow, illuminator: Illuminator, notifier: Notifier,
                 publish: Callable[[str], None] = lambda payload: None) -> None:  # fmt: skip
        self.counters = counters
        self.window = window
        self.illuminator = illuminator
        self.notifier = notifier
        self.publish = publish
        self.after_publish: Callable[[Pose, int], None] | None = None
        self.origin: SE2 = (0.0, 0.0, 0.0)  # where the current worker started
        self.last_pose: SE2 = (0.0, 0.0, 0.0)
        self.last_velocity: tuple[float, float] = (0.0, 0.0)  # (vx, yaw rate): a new worker starts from it
        self._slip_events_before = 0  # counted by workers that have died
        self.ready = False

    def on_result(self, r: PoseResult) -> None:
        c = self.counters
        pose = r.to_pose(self.origin)
        self.publish(pose.model_dump_json())
        now = time.monotonic_ns()
        self.window.add(now, (now - r.arrival_ns) / 1e6)
        if self.after_publish is not None:
            self.after_publish(pose, r.arrival_ns)
        self.last_pose = (pose.x_m, pose.y_m, pose.yaw_rad)
        self.last_velocity = (r.vx_mps, r.yaw_rate_rps)
        c.frames_processed += 1
        c.flow_scale = r.flow_scale
        c.gyro_bias_rps = r.gyro_bias_rps
        c.slip_events = self._slip_events_before + r.slip_events
        c.grey_level = r.grey_level
        if c.frames_processed % ILLUMINATOR_EVERY == 0:
            self.illuminator.update(r.grey_level)
        if not self.ready:
            self.ready = True
            self.notifier.send("READY=1")
            log.info("first pose published: ready")

    def worker_lost(self) -> None:
        """The worker died: the next one continues from the last published pose."""
        self._slip_events_before = self.counters.slip_events
        self.origin = self.last_pose
