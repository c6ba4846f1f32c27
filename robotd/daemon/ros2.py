"""The daemon's ROS 2 topics in rmw_zenoh's wire format, on its one Zenoh session (publisher.py's): one node
(ros2.node_name in ros2.namespace) with publishers of nav_msgs/Odometry (odom_topic, one per pose),
tf2_msgs/TFMessage (tf_topic: odom → base_link per pose; base_link → camera and base_link → imu re-sent once a
second, so late joiners get them without a transient cache) and, with an IMU, sensor_msgs/Imu (imu_topic).

Everything here runs on the event loop. Samples are put with congestion control DROP, like the JSON keys, and
only serialised while someone subscribes to the topic (zenoh's matching status; rmw_zenoh's subscribers are
seen through a router as well as directly).

Stamps: header.stamp is the frame's t_ns (CLOCK_MONOTONIC) moved onto CLOCK_REALTIME by the offset between the
two clocks taken at start (RosClock): ROS tools compare stamps with their own wall clocks (rviz, `ros2 topic
delay`, tf's cache), and a monotonic stamp would be decades off. Steps of the wall clock afterwards (NTP) do not
reach the stamps, which stay as evenly spaced as the frames.
"""

from __future__ import annotations

import contextlib
import logging
import time
from collections.abc import Sequence

from robotd.config import Ros2Section
from robotd.estimator.camera_model import Mount as CameraMount
from robotd.estimator.camera_model import mount_rotation
from robotd.estimator.imu import ImuSample
from robotd.messages import Pose
from robotd.recording import ImuInfo
from robotd.ros2.keys import BEST_EFFORT, Node, PublisherNames, Qos, attachment
from robotd.ros2.messages import IMU, ODOMETRY, TF_MESSAGE, Mount, RosMessages

log = logging.getLogger(__name__)

MOUNTS_PERIOD_S = 1.0  # how often the fixed transforms are re-sent
# A frame clock this far from CLOCK_MONOTONIC is a replayed recording's own (robotd run --replay with its encoder).
FOREIGN_CLOCK_NS = 10_000_000_000

# rclcpp's defaults for such publishers: odometry at depth 10, tf2's broadcaster at 100, sensor data best effort 5.
ODOM_QOS = Qos(depth=10)
TF_QOS = Qos(depth=100)
IMU_QOS = Qos(reliability=BEST_EFFORT, depth=5)


class RosClock:
    """header.stamp for a t_ns on the frames' clock: t_ns + (CLOCK_REALTIME − CLOCK_MONOTONIC at start).

    A replay that plays its recording's own clock is recognised at its first pose (the frame's t_ns far from the
    monotonic time it arrived at) and its stamps are anchored there instead: the first pose is stamped with the
    wall-clock time it arrived. Until the first pose is seen, `settled` is False (an IMU reading before it has no
    stamp that the poses would agree with).
    """

    def __init__(self) -> None:
        self._wall_ns = time.time_ns() - time.monotonic_ns()  # CLOCK_REALTIME − CLOCK_MONOTONIC
        self.offset_ns = self._wall_ns  # frame clock → stamps
        self.settled = False

    def first_pose(self, t_ns: int, arrival_ns: int) -> None:
        if self.settled:
            return
        self.settled = True
        if abs(arrival_ns - t_ns) > FOREIGN_CLOCK_NS:
            self.offset_ns += arrival_ns - t_ns
            log.info("ros2: the frames carry a recording's clock; stamps start at the first pose's arrival")

    def stamp_ns(self, t_ns: int) -> int:
        return t_ns + self.offset_ns

    def now_ns(self) -> int:
        """Now on the stamps' time line (with either clock, a frame is stamped with about when it arrived)."""
        return time.monotonic_ns() + self._wall_ns


class _Topic:
    """One rmw_zenoh publisher: its Zenoh publisher, liveliness token and sequence numbers."""

    def __init__(self, session, names: PublisherNames, qos: Qos) -> None:
        import zenoh

        self.names = names
        reliability = zenoh.Reliability.RELIABLE if qos.reliability == 1 else zenoh.Reliability.BEST_EFFORT
        self._pub = session.declare_publisher(names.key, congestion_control=zenoh.CongestionControl.DROP,
                                              reliability=reliability)  # fmt: skip
        self._token = session.liveliness().declare_token(names.token)
        self.seq = 0  # of the last sample put, so also how many were; rmw_zenoh's first is 1

    def wanted(self) -> bool:
        return bool(self._pub.matching_status.matching)

    def put(self, payload: bytes) -> None:
        self.seq += 1
        self._pub.put(payload, attachment=attachment(self.seq, time.time_ns(), self.names.gid))

    def close(self) -> None:
        for entity in (self._token, self._pub):
            with contextlib.suppress(Exception):
                entity.undeclare()


class Ros2Publisher:
    """The ROS node on session (the daemon's zenoh.Session).

    camera: the camera's mount on the base (the calibration the frames are processed with); imu: the IMU's rate
    and mount, None without an IMU (then no imu topic and no imu frame).
    """

    def __init__(self, session, cfg: Ros2Section, *, camera: CameraMount, imu: ImuInfo | None = None) -> None:
        self.cfg = cfg
        f = cfg.frames
        self.messages = RosMessages(cfg.distro, odom=f.odom, base_link=f.base_link)
        self.clock = RosClock()
        self.node = Node(cfg.domain_id, str(session.info.zid()), 0, cfg.node_name, cfg.namespace or "/")
        self._node_token = session.liveliness().declare_token(self.node.token())
        self.topics: list[_Topic] = []

        def topic(entity_id: int, name: str, ros_type: str, qos: Qos) -> _Topic:
            names = self.node.publisher(entity_id, name, ros_type, self.messages.type_hash(ros_type), qos)
            t = _Topic(session, names, qos)
            self.topics.append(t)
            return t

        self.odom = topic(1, cfg.odom_topic, ODOMETRY, ODOM_QOS)
        self.tf = topic(2, cfg.tf_topic, TF_MESSAGE, TF_QOS)
        self.imu = topic(3, cfg.imu_topic, IMU, IMU_QOS) if imu is not None else None
        self.mounts: list[Mount] = [
            Mount(f.base_link, f.camera, (camera.x_m, camera.y_m, camera.height_m), mount_rotation(camera))
        ]
        if imu is not None:  # where the IMU sits is not configured, only how it is turned: at the base's origin
            self.mounts.append(Mount(f.base_link, f.imu, (0.0, 0.0, 0.0), imu.rotation()))
        self.closed = False
        log.info("ros2: node %s%s on domain %d (%s), publishing %s", self.node.namespace.rstrip("/") + "/",
                 cfg.node_name, cfg.domain_id, cfg.distro, ", ".join(t.names.topic for t in self.topics))  # fmt: skip

    def publish_pose(self, pose: Pose, arrival_ns: int) -> None:
        """The pose as Odometry and as odom → base_link, each only if someone subscribes."""
        self.clock.first_pose(pose.t_ns, arrival_ns)
        stamp = self.clock.stamp_ns(pose.t_ns)
        if self.odom.wanted():
            self.odom.put(self.messages.odometry(pose, stamp))
        if self.tf.wanted():
            self.tf.put(self.messages.tf_pose(pose, stamp))

    def publish_imu(self, samples: Sequence[ImuSample]) -> None:
        """IMU readings, from their first after the first pose (before it their stamps are not settled)."""
        if self.imu is None or not self.clock.settled or not samples or not self.imu.wanted():
            return
        frame, clock = self.cfg.frames.imu, self.clock
        for s in samples:
            self.imu.put(self.messages.imu(s.gyro, s.accel, clock.stamp_ns(s.t_ns), frame))

    def publish_mounts(self) -> None:
        """The fixed transforms, stamped one period ahead of now, as nav2's transform_tolerance does: a lookup at
        any time up to the next re-send then interpolates between two of them rather than extrapolating past the
        last."""
        if self.tf.wanted():
            stamp = self.clock.now_ns() + round(MOUNTS_PERIOD_S * 1e9)
            self.tf.put(self.messages.tf_mounts(self.mounts, stamp))

    def close(self) -> None:
        if self.closed:
            return
        self.closed = True
        for t in self.topics:
            t.close()
        with contextlib.suppress(Exception):
            self._node_token.undeclare()
        log.info("ros2: %s", ", ".join(f"{t.names.topic} {t.seq} sent" for t in self.topics))
