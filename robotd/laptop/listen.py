"""`robotd listen`: the engineer's live view of one robot or a fleet, over Zenoh.

Zenoh's threads only put (key, bytes) on a queue; the main thread parses with the shared message models,
writes TUM/CSV (flushed after every batch, so an interrupted session keeps what it received), keeps the
terminal view, with --plot refreshes a picture and with --image keeps the latest camera preview in a file.
Sequence numbers reveal poses that never arrived (dropped on the robot or lost on the way): the view calls
them gaps.
"""

from __future__ import annotations

import contextlib
import csv
import json
import math
import os
import queue
import signal
import sys
import time
from array import array
from collections import deque
from dataclasses import dataclass, field
from pathlib import Path
from typing import TextIO

import numpy as np
from pydantic import ValidationError

from robotd.errors import ConfigError, InputMissing, OutputError, Unavailable, UsageError
from robotd.messages import Health, ImageInfo, Pose, key
from robotd.tum import Trajectory, format_pose
from robotd.zenoh_config import describe

VIEW_EVERY_S = 0.25  # terminal redraw
LOG_EVERY_S = 1.0  # the same lines when the output is not a terminal
PLOT_EVERY_S = 2.0
CSV_FIELDS = ["robot", "t_ns", "seq", "x_m", "y_m", "yaw_rad", "vx_mps", "yaw_rate_rps", "quality", "source", "slip",
              "cov_xx", "cov_xy", "cov_xyaw", "cov_yy", "cov_yyaw", "cov_yawyaw"]  # fmt: skip


def is_one_robot(pattern: str) -> bool:
    """Whether a --robot names one robot rather than a key-expression wildcard (then outputs are per robot)."""
    return not any(ch in pattern for ch in "*$")


def per_robot_path(path: Path, robot_id: str) -> Path:
    """An output's file for one robot of a fleet: FILE's name with .<id> before its suffix (run.tum → run.alpha.tum)."""
    return path.with_name(f"{path.stem}.{robot_id}{path.suffix}")


def zenoh_config(connect: list[str], config_file: Path | None):
    """zenoh's own defaults (peer, multicast discovery) unless told otherwise: --zenoh FILE is zenoh's own
    JSON5 configuration (TLS, access control...); --connect names where to go, in client mode, with multicast
    discovery off. A missing FILE is InputMissing (66), one zenoh refuses ConfigError (78), a malformed
    endpoint UsageError (64)."""
    import zenoh

    if config_file is not None and not config_file.is_file():
        raise InputMissing(f"--zenoh {config_file}: no such file; give zenoh's JSON5 configuration file")
    try:
        conf = zenoh.Config.from_file(str(config_file)) if config_file is not None else zenoh.Config()
    except Exception as e:  # zenoh.ZError
        raise ConfigError(f"--zenoh {config_file}: zenoh rejects it as its configuration: {describe(e)}") from None
    if connect:
        try:
            conf.insert_json5("connect/endpoints", json.dumps(connect))
        except Exception as e:  # zenoh.ZError: the endpoints are what the user typed
            raise UsageError(f"--connect {' '.join(connect)}: {describe(e)} (e.g. tcp/192.168.1.20:7447)") from None
        if config_file is None:
            conf.insert_json5("mode", '"client"')
        conf.insert_json5("scouting/multicast/enabled", "false")
    return conf


def open_session(conf):
    """A zenoh session, or Unavailable (69) when zenoh cannot open one: nobody at the --connect endpoints,
    a listen port in use, a certificate that is not there."""
    import zenoh

    try:
        return zenoh.open(conf)
    except Exception as e:  # zenoh.ZError
        raise Unavailable(f"zenoh cannot open a session: {describe(e)}; check that the robot or router is "
                          "running and reachable") from None  # fmt: skip


@dataclass(eq=False)  # identity: kept in sets
class RobotView:
    robot_id: str
    poses: int = 0
    health_msgs: int = 0
    gaps: int = 0
    restarts: int = 0
    last_seq: int = -1
    pose: Pose | None = None
    health: Health | None = None
    last_arrival: float = 0.0
    arrivals: deque = field(default_factory=deque)
    t: array = field(default_factory=lambda: array("q"))
    x: array = field(default_factory=lambda: array("d"))
    y: array = field(default_factory=lambda: array("d"))
    yaw: array = field(default_factory=lambda: array("d"))
    tum: TextIO | None = None
    tum_path: Path | None = None
    images: int = 0
    image_path: Path | None = None
    image_info: ImageInfo | None = None

    def rate(self, now: float) -> float:
        while self.arrivals and self.arrivals[0] < now - 1.0:
            self.arrivals.popleft()
        return float(len(self.arrivals))

    def line(self, now: float) -> str:
        p, h = self.pose, self.health
        state = h.state if h is not None else "?"
        lat = f"p99 {h.latency_ms_p99:5.1f} ms" if h is not None else "p99    ?   "
        if p is None:
            return f"{self.robot_id:12s} no pose yet          state {state:8s} {lat}"
        age_ms = 1000.0 * (now - self.last_arrival)
        flag = " SLIP" if p.slip else ""
        return (f"{self.robot_id:12s} {self.rate(now):6.1f}/s  x {p.x_m:+8.3f} y {p.y_m:+8.3f} m  "
                f"yaw {math.degrees(p.yaw_rad):+7.1f}°  v {p.vx_mps:+5.2f} m/s  q {p.quality:4.2f}  {p.source:7s}  "
                f"{state:8s} {lat}  age {age_ms:5.0f} ms  gaps {self.gaps}{flag}")  # fmt: skip

    def trajectory(self) -> Trajectory | None:
        if len(self.t) < 2:
            return None
        return Trajectory(np.frombuffer(self.t, np.int64).copy(),
                          np.column_stack([np.frombuffer(self.x), np.frombuffer(self.y)]),
                          np.frombuffer(self.yaw).copy())  # fmt: skip


class Listener:
    def __init__(self, robot: str, *, tum: Path | None = None, csv_path: Path | None = None,
                 keep_track: bool = False, image_path: Path | None = None) -> None:  # fmt: skip
        self.robot = robot
        self.robots: dict[str, RobotView] = {}
        self.inbox: queue.SimpleQueue[tuple[str, bytes, float]] = queue.SimpleQueue()
        # (key, JPEG, ImageInfo JSON or None): the preview's info travels as the sample's attachment
        self.image_inbox: queue.SimpleQueue[tuple[str, bytes, bytes | None]] = queue.SimpleQueue()
        self.malformed = 0
        self._tum = tum
        self._image_path = image_path
        self._one_robot = is_one_robot(robot)
        self._keep_track = keep_track
        self._csv_file = None
        self._csv = None
        if csv_path is not None:
            self._csv_file = _open_for_writing(csv_path)
            self._csv = csv.writer(self._csv_file)
            self._csv.writerow(CSV_FIELDS)

    # zenoh's threads
    def on_sample(self, sample) -> None:
        self.inbox.put((str(sample.key_expr), sample.payload.to_bytes(), time.monotonic()))

    def on_image(self, sample) -> None:
        att = sample.attachment
        info = att.to_bytes() if att is not None else None
        self.image_inbox.put((str(sample.key_expr), sample.payload.to_bytes(), info))

    # main thread
    def _view(self, robot_id: str) -> RobotView:
        v = self.robots.get(robot_id)
        if v is None:
            v = self.robots[robot_id] = RobotView(robot_id)
            if self._tum is not None:
                t = self._tum
                path = t if self._one_robot else per_robot_path(t, robot_id)
                v.tum, v.tum_path = _open_for_writing(path), path
                if not self._one_robot:
                    print(f"robotd listen: writing {robot_id}'s poses to {path}", file=sys.stderr)
            if self._image_path is not None:
                im = self._image_path
                v.image_path = im if self._one_robot else per_robot_path(im, robot_id)
        return v

    def drain(self) -> int:
        n = 0
        touched: set[RobotView] = set()
        while True:
            try:
                key_expr, payload, arrival = self.inbox.get_nowait()
            except queue.Empty:
                break
            n += 1
            parts = key_expr.split("/")
            if len(parts) != 3:
                continue
            try:
                if parts[2] == "pose":
                    self._on_pose(self._view(parts[1]), Pose.model_validate_json(payload), arrival, touched)
                elif parts[2] == "health":
                    v = self._view(parts[1])
                    v.health = Health.model_validate_json(payload)
                    v.health_msgs += 1
            except ValidationError:
                self.malformed += 1
        n += self._drain_images()
        for v in touched:
            if v.tum is not None:
                v.tum.flush()
        if touched and self._csv_file is not None:
            self._csv_file.flush()
        return n

    def _drain_images(self) -> int:
        """Writes the latest preview of each robot in this batch (older ones would only be overwritten)."""
        n = 0
        latest: dict[str, tuple[bytes, ImageInfo]] = {}
        while True:
            try:
                key_expr, jpeg, attachment = self.image_inbox.get_nowait()
            except queue.Empty:
                break
            n += 1
            parts = key_expr.split("/")
            if len(parts) != 3 or parts[2] != "image":
                continue
            info = None
            if attachment is not None and jpeg.startswith(b"\xff\xd8"):  # JPEG's start-of-image marker
                with contextlib.suppress(ValidationError):
                    info = ImageInfo.model_validate_json(attachment)
            if info is None:
                self.malformed += 1
                continue
            latest[parts[1]] = (jpeg, info)
            self._view(parts[1]).images += 1
        for robot_id, (jpeg, info) in latest.items():
            v = self._view(robot_id)
            v.image_info = info
            if v.image_path is not None:
                _replace_file(v.image_path, jpeg)
        return n

    def _on_pose(self, v: RobotView, p: Pose, arrival: float, touched: set) -> None:
        if v.last_seq >= 0:
            if p.seq > v.last_seq + 1:
                v.gaps += p.seq - v.last_seq - 1
            elif p.seq <= v.last_seq:
                v.restarts += 1  # the daemon started again: its sequence starts again
        v.last_seq = p.seq
        v.poses += 1
        v.pose = p
        v.last_arrival = arrival
        v.arrivals.append(arrival)
        if self._keep_track:
            v.t.append(p.t_ns)
            v.x.append(p.x_m)
            v.y.append(p.y_m)
            v.yaw.append(p.yaw_rad)
        if v.tum is not None:
            v.tum.write(format_pose(p.t_ns, p.x_m, p.y_m, p.yaw_rad))
        if self._csv is not None:
            c = p.cov
            self._csv.writerow([v.robot_id, p.t_ns, p.seq, f"{p.x_m:.6f}", f"{p.y_m:.6f}", f"{p.yaw_rad:.6f}",
                                f"{p.vx_mps:.4f}", f"{p.yaw_rate_rps:.4f}", f"{p.quality:.3f}", p.source,
                                int(p.slip), *(f"{c[i]:.3e}" for i in (0, 1, 2, 4, 5, 8))])  # fmt: skip
        touched.add(v)

    def lines(self, now: float) -> list[str]:
        if not self.robots:
            return [f"waiting for robotd/{self.robot}/pose ..."]
        return [self.robots[r].line(now) for r in sorted(self.robots)]

    def tracks(self) -> dict[str, Trajectory]:
        out = {}
        for r in sorted(self.robots):
            tr = self.robots[r].trajectory()
            if tr is not None:
                out[r] = tr
        return out

    def summary(self, elapsed_s: float) -> dict:
        robots = {}
        for r, v in sorted(self.robots.items()):
            robots[r] = {"poses": v.poses, "health": v.health_msgs, "gaps": v.gaps, "restarts": v.restarts,
                         "last_seq": v.last_seq, "state": v.health.state if v.health else None}  # fmt: skip
            if v.tum_path is not None:
                robots[r]["tum"] = str(v.tum_path)
            if v.image_path is not None:
                robots[r]["images"] = v.images
                robots[r]["image"] = str(v.image_path) if v.image_info is not None else None
            if v.image_info is not None:
                robots[r]["grey_level"] = round(v.image_info.grey_level, 1)
                robots[r]["led_duty"] = round(v.image_info.led_duty, 3)
        return {"duration_s": round(elapsed_s, 3), "robots": robots, "malformed": self.malformed}

    def close(self) -> None:
        for v in self.robots.values():
            if v.tum is not None:
                v.tum.close()
        if self._csv_file is not None:
            self._csv_file.close()


def _replace_file(path: Path, data: bytes) -> None:
    """Written aside and renamed: an image viewer watching the file never shows half a picture."""
    tmp = path.with_name(f".{path.name}.tmp")
    try:
        tmp.write_bytes(data)
        os.replace(tmp, path)
    except OSError as e:
        tmp.unlink(missing_ok=True)
        raise OutputError(f"cannot write {path}: {e.strerror}") from None


def _open_for_writing(path: Path) -> TextIO:
    try:
        return open(path, "w", encoding="utf-8", newline="")
    except OSError as e:
        raise OutputError(f"cannot write {path}: {e.strerror}") from None


class _View:
    """The terminal view: redrawn in place on a terminal, printed as plain lines a second otherwise."""

    def __init__(self) -> None:
        self.out = sys.stdout if sys.stdout.isatty() else sys.stderr
        self.tty = self.out.isatty()
        self._drawn = 0
        self._next = 0.0

    def show(self, lines: list[str], now: float, force: bool = False) -> None:
        if now < self._next and not force:
            return
        self._next = now + (VIEW_EVERY_S if self.tty else LOG_EVERY_S)
        if self.tty:
            if self._drawn:
                self.out.write(f"\x1b[{self._drawn}F")  # back to the first line of the last drawing
            self.out.write("".join(f"\x1b[2K{line}\n" for line in lines))
            self._drawn = len(lines)
        else:
            self.out.write("".join(f"{line}\n" for line in lines))
        self.out.flush()


def listen(*, robot: str, connect: list[str], zenoh_file: Path | None, tum: Path | None, csv_path: Path | None,
           duration_s: float | None, plot_path: Path | None, image_path: Path | None = None) -> dict:  # fmt: skip
    conf = zenoh_config(connect, zenoh_file)
    listener = Listener(robot, tum=tum, csv_path=csv_path, keep_track=plot_path is not None, image_path=image_path)
    stopping = False

    def on_term(*_: object) -> None:
        nonlocal stopping
        stopping = True

    previous = signal.signal(signal.SIGTERM, on_term)
    view = _View()
    t0 = time.monotonic()
    next_plot = t0 + PLOT_EVERY_S
    plotted_at = -1
    try:
        session = open_session(conf)
        try:
            subs = [session.declare_subscriber(key(robot, topic), listener.on_sample) for topic in ("pose", "health")]
            if image_path is not None:  # only then: the daemon encodes previews only while someone subscribes
                subs.append(session.declare_subscriber(key(robot, "image"), listener.on_image))
            also = " and /image" if image_path is not None else ""
            print(f"robotd listen: subscribed to robotd/{robot}/pose, /health{also}", file=sys.stderr, flush=True)
            try:
                while not stopping:
                    now = time.monotonic()
                    if duration_s is not None and now - t0 >= duration_s:
                        break
                    listener.drain()
                    view.show(listener.lines(now), now)
                    if plot_path is not None and now >= next_plot:
                        total = sum(v.poses for v in listener.robots.values())
                        if total != plotted_at and listener.tracks():
                            _plot(plot_path, listener)
                            plotted_at = total
                        next_plot = time.monotonic() + PLOT_EVERY_S
                    time.sleep(0.02)
            except KeyboardInterrupt:
                pass
            for s in subs:
                s.undeclare()
        finally:
            session.close()
        listener.drain()  # what arrived before the subscribers went
        view.show(listener.lines(time.monotonic()), time.monotonic(), force=True)
        if plot_path is not None and listener.tracks():
            _plot(plot_path, listener)
        return listener.summary(time.monotonic() - t0)
    finally:
        listener.close()
        signal.signal(signal.SIGTERM, previous)


def _plot(path: Path, listener: Listener) -> None:
    from robotd.laptop.plot import plot

    plot(path, listener.tracks(), title="robotd listen: " + ", ".join(sorted(listener.robots)))
