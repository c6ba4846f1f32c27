"""Zenoh publishing: pose, health, IMU readings, the camera preview, a read-only status queryable and a liveliness
token; `session` is the one Zenoh session the daemon opens, which the ROS 2 topics (ros2.py) share.

The config's `zenoh:` section is given to zenoh unchanged as its own configuration, so peer or client mode,
routers, TLS and access control are all zenoh's. Nothing received over the network changes the daemon: the
only inbound path is the status query, answered from a string the event loop prepared.
"""

from __future__ import annotations

import contextlib
from typing import Any

from robotd import __version__
from robotd.errors import Unavailable
from robotd.messages import Status, key
from robotd.zenoh_config import describe, from_section


class Publisher:
    """Args:
    robot_id: the config's robot_id, in every key.
    zenoh_config: the config's `zenoh:` section (ConfigError, exit 78, when zenoh refuses it).
    config: the effective configuration the status query reports until set_status() gives a newer Status.

    Raises Unavailable (exit 69, retried by systemd) when zenoh cannot open a session with a valid section:
    a router that is not there in client mode, a listen port in use, a certificate file missing.
    """

    def __init__(self, robot_id: str, zenoh_config: dict[str, Any], *, config: dict[str, Any] | None = None) -> None:
        import zenoh

        conf = from_section(zenoh_config)
        try:
            self._session = zenoh.open(conf)
        except Exception as e:  # zenoh.ZError
            raise Unavailable(f"zenoh: cannot open a session: {describe(e)}; check the zenoh section's endpoints, "
                              "certificates and that the router is running") from None  # fmt: skip
        json_enc = zenoh.Encoding.APPLICATION_JSON
        # Drop rather than block when the network is congested: a slow subscriber must never stall the loop.
        drop = zenoh.CongestionControl.DROP
        self._pose = self._session.declare_publisher(key(robot_id, "pose"), encoding=json_enc, congestion_control=drop)
        self._health = self._session.declare_publisher(key(robot_id, "health"), encoding=json_enc)
        self._imu = self._session.declare_publisher(key(robot_id, "imu"), encoding=json_enc, congestion_control=drop)
        self._image = self._session.declare_publisher(key(robot_id, "image"), encoding=zenoh.Encoding.IMAGE_JPEG,
                                                      congestion_control=drop)  # fmt: skip
        self._status_key = key(robot_id, "status")
        first = Status(robot_id=robot_id, version=__version__, health=None, config=config or {"robot_id": robot_id})
        self._status_json = first.model_dump_json()
        self._queryable = self._session.declare_queryable(self._status_key, self._answer)
        self._token = self._session.liveliness().declare_token(key(robot_id, "alive"))
        self._encoding = json_enc
        self.closed = False

    def _answer(self, query) -> None:
        # Runs on a zenoh thread: reply with what the loop prepared, never touch daemon state.
        query.reply(self._status_key, self._status_json, encoding=self._encoding)

    def publish_pose(self, payload: str) -> None:
        self._pose.put(payload)

    def has_pose_subscribers(self) -> bool:
        """Whether anyone on the network subscribes to this robot's poses now."""
        return bool(self._pose.matching_status.matching)

    def publish_imu(self, payload: str) -> None:
        self._imu.put(payload)

    def has_imu_subscribers(self) -> bool:
        return bool(self._imu.matching_status.matching)

    def publish_image(self, jpeg: bytes, info: str) -> None:
        """A preview: the JPEG as the payload, its ImageInfo (JSON) as the attachment."""
        self._image.put(jpeg, attachment=info)

    def has_image_subscribers(self) -> bool:
        return bool(self._image.matching_status.matching)

    @property
    def session(self):
        """The zenoh.Session, for the ROS 2 publishers (closed with this Publisher)."""
        return self._session

    def publish_health(self, payload: str) -> None:
        self._health.put(payload)

    def set_status(self, payload: str) -> None:
        self._status_json = payload  # one reference swap: atomic for the zenoh thread that reads it

    def close(self) -> None:
        if self.closed:
            return
        self.closed = True
        for entity in (self._token, self._queryable, self._pose, self._health, self._imu, self._image):
            with contextlib.suppress(Exception):
                entity.undeclare()
        self._session.close()

    def __enter__(self) -> Publisher:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
