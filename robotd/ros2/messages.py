"""robotd's poses, mounts and IMU readings as ROS 2 messages in CDR (little-endian, with the 4-byte encapsulation
header), serialised by rosbags' type store, which also gives the RIHS01 type hashes, offline and without ROS.

Frames (REP-103, REP-105): `odom` is the fixed frame the pose is in, `base_link` the robot (x forward, y left,
z up, at the rear-axle centre on the floor). The camera frame is OpenCV's, which is also ROS's optical-frame
convention (x to the right of the image, y down it, z along the optical axis), so images and intrinsics are in it.
The IMU frame is the IMU's own axes, in which its readings are published.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from robotd.estimator.se2 import rotation_to_quaternion, yaw_to_quaternion
from robotd.messages import Pose
from robotd.ros2.keys import TYPE_HASH_UNSUPPORTED, Distro

ODOMETRY = "nav_msgs/msg/Odometry"
TF_MESSAGE = "tf2_msgs/msg/TFMessage"
IMU = "sensor_msgs/msg/Imu"

# What a planar filter does not observe (z, roll, pitch): a variance so large that no consumer trusts it.
UNOBSERVED_VARIANCE = 1e6
# The filter reports no velocity covariance: the twist's diagonal says "not estimated" the same way.
TWIST_COVARIANCE = np.diag([UNOBSERVED_VARIANCE] * 6).ravel()
# Where the Pose's row-major 3×3 of (x, y, yaw) goes in ROS's row-major 6×6 of (x, y, z, rot x, rot y, rot z).
_POSE_AXES = (0, 1, 5)
_POSE_INDEX = np.array([6 * r + c for r in _POSE_AXES for c in _POSE_AXES])
# sensor_msgs/Imu's covariances: no orientation (the first element -1, as the message asks), the rest unknown.
_NO_ORIENTATION_COVARIANCE = np.array([-1.0] + [0.0] * 8)
_UNKNOWN_COVARIANCE = np.zeros(9)
_POSE_TEMPLATE = np.diag([0.0, 0.0, UNOBSERVED_VARIANCE, UNOBSERVED_VARIANCE, UNOBSERVED_VARIANCE, 0.0]).ravel()


def pose_covariance(cov3: Sequence[float]) -> np.ndarray:
    """The 6×6 row-major pose covariance from the Pose's 3×3 of (x, y, yaw), unobserved axes at a huge variance."""
    out = _POSE_TEMPLATE.copy()
    out[_POSE_INDEX] = cov3
    return out


def matrix_quaternion(r: np.ndarray) -> tuple[float, float, float, float]:
    """(x, y, z, w) of a 3×3 rotation matrix, with w ≥ 0 (one of the two quaternions of every rotation)."""
    q = rotation_to_quaternion(np.asarray(r, dtype=np.float64))
    sign = -1.0 if q[3] < 0 else 1.0
    return tuple(float(sign * c) for c in q)  # type: ignore[return-value]


@dataclass(frozen=True)
class Mount:
    """A fixed transform from the parent frame to child: translation (m) and rotation R (child → parent)."""

    parent: str
    child: str
    translation: tuple[float, float, float]
    rotation: np.ndarray


class RosMessages:
    """CDR serialisers for one distro's message definitions. odom and base_link name the pose's frames."""

    def __init__(self, distro: Distro, *, odom: str = "odom", base_link: str = "base_link") -> None:
        from rosbags.typesys import Stores, get_typestore

        self.distro = distro
        self.store = get_typestore(Stores.ROS2_JAZZY if distro == "jazzy" else Stores.ROS2_HUMBLE)
        self.odom, self.base_link = odom, base_link
        t = self.store.types
        self._time = t["builtin_interfaces/msg/Time"]
        self._header = t["std_msgs/msg/Header"]
        self._point, self._quat, self._vec = (t["geometry_msgs/msg/Point"], t["geometry_msgs/msg/Quaternion"],
                                              t["geometry_msgs/msg/Vector3"])  # fmt: skip
        self._pose = t["geometry_msgs/msg/Pose"]
        self._pose_cov = t["geometry_msgs/msg/PoseWithCovariance"]
        self._twist, self._twist_cov = t["geometry_msgs/msg/Twist"], t["geometry_msgs/msg/TwistWithCovariance"]
        self._odometry = t[ODOMETRY]
        self._transform, self._stamped = t["geometry_msgs/msg/Transform"], t["geometry_msgs/msg/TransformStamped"]
        self._tf = t[TF_MESSAGE]
        self._imu = t[IMU]
        self._identity = self._quat(x=0.0, y=0.0, z=0.0, w=1.0)  # the Imu's orientation: none (its covariance says)

    def type_hash(self, ros_type: str) -> str:
        """The type's hash as it goes into keys: RIHS01_… on Jazzy, TypeHashNotSupported on Humble."""
        return self.store.hash_rihs01(ros_type) if self.distro == "jazzy" else TYPE_HASH_UNSUPPORTED

    def _stamp(self, stamp_ns: int, frame: str):
        return self._header(stamp=self._time(sec=stamp_ns // 1_000_000_000, nanosec=stamp_ns % 1_000_000_000),
                            frame_id=frame)  # fmt: skip

    def _quaternion(self, q: tuple[float, float, float, float]):
        return self._quat(x=q[0], y=q[1], z=q[2], w=q[3])

    def _serialize(self, msg: object, ros_type: str) -> bytes:
        return bytes(self.store.serialize_cdr(msg, ros_type, little_endian=True))

    def odometry(self, pose: Pose, stamp_ns: int) -> bytes:
        """nav_msgs/Odometry: the pose in odom with its covariance, the twist in base_link."""
        p = self._pose_cov(pose=self._pose(position=self._point(x=pose.x_m, y=pose.y_m, z=0.0),
                                           orientation=self._quaternion(yaw_to_quaternion(pose.yaw_rad))),
                           covariance=pose_covariance(pose.cov))  # fmt: skip
        tw = self._twist_cov(twist=self._twist(linear=self._vec(x=pose.vx_mps, y=0.0, z=0.0),
                                               angular=self._vec(x=0.0, y=0.0, z=pose.yaw_rate_rps)),
                             covariance=TWIST_COVARIANCE)  # fmt: skip
        msg = self._odometry(header=self._stamp(stamp_ns, self.odom), child_frame_id=self.base_link, pose=p, twist=tw)
        return self._serialize(msg, ODOMETRY)

    def _transform_stamped(self, stamp_ns: int, parent: str, child: str, xyz, q):
        t = self._transform(translation=self._vec(x=xyz[0], y=xyz[1], z=xyz[2]), rotation=self._quaternion(q))
        return self._stamped(header=self._stamp(stamp_ns, parent), child_frame_id=child, transform=t)

    def tf_pose(self, pose: Pose, stamp_ns: int) -> bytes:
        """tf2_msgs/TFMessage with odom → base_link."""
        t = self._transform_stamped(stamp_ns, self.odom, self.base_link, (pose.x_m, pose.y_m, 0.0),
                                    yaw_to_quaternion(pose.yaw_rad))  # fmt: skip
        return self._serialize(self._tf(transforms=[t]), TF_MESSAGE)

    def tf_mounts(self, mounts: Sequence[Mount], stamp_ns: int) -> bytes:
        """tf2_msgs/TFMessage with the fixed transforms (base_link → camera, base_link → imu)."""
        ts = [self._transform_stamped(stamp_ns, m.parent, m.child, m.translation, matrix_quaternion(m.rotation))
              for m in mounts]  # fmt: skip
        return self._serialize(self._tf(transforms=ts), TF_MESSAGE)

    def imu(self, gyro: Sequence[float], accel: Sequence[float], stamp_ns: int, frame: str) -> bytes:
        """sensor_msgs/Imu in the IMU's axes: no orientation (its covariance's first element -1, as the message
        asks; the quaternion itself the identity, which no consumer chokes on), rates and specific force with
        covariances unknown (all zero)."""
        msg = self._imu(header=self._stamp(stamp_ns, frame), orientation=self._identity,
                        orientation_covariance=_NO_ORIENTATION_COVARIANCE,
                        angular_velocity=self._vec(x=gyro[0], y=gyro[1], z=gyro[2]),
                        angular_velocity_covariance=_UNKNOWN_COVARIANCE,
                        linear_acceleration=self._vec(x=accel[0], y=accel[1], z=accel[2]),
                        linear_acceleration_covariance=_UNKNOWN_COVARIANCE)  # fmt: skip
        return self._serialize(msg, IMU)
