"""The listener (robotd/laptop/listen.py) in-process: parsing, gaps and restarts, TUM and CSV files, the view's
lines and summary, --image's preview files; fed by hand and through real zenoh sessions on 127.0.0.1 with
scouting off."""

from __future__ import annotations

import csv
import threading
from pathlib import Path

import cv2
import numpy as np
import pytest

from robotd.errors import ConfigError, InputMissing, OutputError, Unavailable, UsageError
from robotd.laptop.listen import Listener, listen, open_session, zenoh_config
from robotd.loopback import free_port, loopback_config
from robotd.loopback import open_session as open_loopback
from robotd.messages import Health, ImageInfo, Pose, key
from robotd.tum import read_tum


def pose(seq: int, x: float = 0.0, **kw) -> Pose:
    fields = dict(t_ns=1_000_000_000 + seq * 8_333_333, seq=seq, x_m=x, y_m=0.0, yaw_rad=0.0, vx_mps=0.1,
                  yaw_rate_rps=0.0, cov=[1e-6, 0, 0, 0, 1e-6, 0, 0, 0, 1e-4], quality=0.9, source="fused")  # fmt: skip
    return Pose(**{**fields, **kw})


def health(state: str = "ok") -> Health:
    return Health(state=state, t_ns=1, fps=120.0, frames_dropped=0, worker_restarts=0, latency_ms_p50=1.0,
                  latency_ms_p99=2.5, led_duty=0.5, encoder_invalid=0, uptime_s=1.0)  # fmt: skip


def feed(listener: Listener, robot: str, topic: str, payload: str | bytes, arrival: float = 100.0) -> None:
    data = payload.encode() if isinstance(payload, str) else payload
    listener.inbox.put((key(robot, topic), data, arrival))


def test_poses_and_health_are_parsed_per_robot():
    li = Listener("*")
    for s in range(3):
        feed(li, "alpha", "pose", pose(s, x=0.1 * s).model_dump_json())
    feed(li, "beta", "pose", pose(0).model_dump_json())
    feed(li, "alpha", "health", health("degraded").model_dump_json())
    assert li.drain() == 5
    a, b = li.robots["alpha"], li.robots["beta"]
    assert (a.poses, a.health_msgs, a.pose.x_m, a.health.state) == (3, 1, pytest.approx(0.2), "degraded")
    assert (b.poses, b.health) == (1, None)
    summary = li.summary(2.0)
    assert summary["robots"]["alpha"] == {"poses": 3, "health": 1, "gaps": 0, "restarts": 0, "last_seq": 2,
                                          "state": "degraded"}  # fmt: skip
    assert summary["robots"]["beta"]["state"] is None and summary["malformed"] == 0
    li.close()


def test_gaps_count_missing_sequence_numbers_and_a_restart_is_not_a_gap():
    li = Listener("r")
    for s in (0, 1, 4, 5, 9, 0, 1):  # 2, 3 and 6, 7, 8 never arrived; then the daemon started again
        feed(li, "r", "pose", pose(s).model_dump_json())
    li.drain()
    v = li.robots["r"]
    assert (v.gaps, v.restarts, v.last_seq, v.poses) == (5, 1, 1, 7)


def test_malformed_payloads_are_counted_and_other_keys_ignored():
    li = Listener("*")
    feed(li, "r", "pose", b"{not json")
    feed(li, "r", "pose", '{"seq": -1}')
    feed(li, "r", "health", '{"state": "sleepy"}')
    li.inbox.put(("robotd/r/pose/extra", pose(0).model_dump_json().encode(), 1.0))
    feed(li, "r", "status", "{}")
    assert li.drain() == 5
    assert li.malformed == 3
    assert li.robots["r"].poses == 0  # the view exists (a key named it) but holds no pose


def test_rate_counts_the_last_second_and_the_line_shows_the_pose():
    li = Listener("r")
    for i, s in enumerate(range(10)):
        feed(li, "r", "pose", pose(s, x=1.234).model_dump_json(), arrival=100.0 + 0.2 * i)
    feed(li, "r", "health", health().model_dump_json())
    li.drain()
    v = li.robots["r"]
    assert v.rate(now=101.85) == 5.0  # arrivals at 100.8 … 101.8
    (line,) = li.lines(now=101.85)
    assert line.startswith("r ") and "x   +1.234" in line and "ok" in line and "p99   2.5 ms" in line
    assert "gaps 0" in line and "SLIP" not in line


def test_lines_before_any_robot_and_before_any_pose():
    li = Listener("r")
    assert li.lines(0.0) == ["waiting for robotd/r/pose ..."]
    feed(li, "r", "health", health("failed").model_dump_json())
    li.drain()
    (line,) = li.lines(0.0)
    assert "no pose yet" in line and "failed" in line


def test_tum_and_csv_are_written_as_poses_arrive(tmp_path: Path, capsys):
    li = Listener("*", tum=tmp_path / "run.tum", csv_path=tmp_path / "run.csv", keep_track=True)
    for s in range(3):
        feed(li, "alpha", "pose", pose(s, x=0.5 * s).model_dump_json())
        feed(li, "beta", "pose", pose(s, x=-0.5 * s, slip=True).model_dump_json())
    li.drain()
    # Flushed after the batch: readable before the listener closes.
    alpha = read_tum(tmp_path / "run.alpha.tum")
    assert len(alpha) == 3 and alpha.xy[-1, 0] == pytest.approx(1.0)
    assert len(read_tum(tmp_path / "run.beta.tum")) == 3
    assert "writing alpha's poses to" in capsys.readouterr().err
    rows = list(csv.DictReader((tmp_path / "run.csv").read_text().splitlines()))
    assert len(rows) == 6 and {r["robot"] for r in rows} == {"alpha", "beta"}
    assert rows[1]["slip"] == "1" and rows[0]["cov_yawyaw"] == "1.000e-04"
    tracks = li.tracks()
    assert set(tracks) == {"alpha", "beta"} and len(tracks["beta"]) == 3
    assert li.summary(1.0)["robots"]["alpha"]["tum"] == str(tmp_path / "run.alpha.tum")
    li.close()


def test_one_robot_writes_the_tum_file_it_was_given(tmp_path: Path):
    li = Listener("solo", tum=tmp_path / "solo.tum")
    feed(li, "solo", "pose", pose(0).model_dump_json())
    li.drain()
    li.close()
    assert len(read_tum(tmp_path / "solo.tum")) == 1


def test_zenoh_config_errors_carry_their_exit_codes(tmp_path: Path):
    with pytest.raises(UsageError, match="--connect bogus"):
        zenoh_config(["bogus"], None)
    with pytest.raises(InputMissing):
        zenoh_config([], tmp_path / "none.json5")
    (tmp_path / "z.json5").write_text("{mode: 'bogus'}")
    with pytest.raises(ConfigError) as e:
        zenoh_config([], tmp_path / "z.json5")
    assert "unknown variant" in str(e.value) and ".rs:" not in str(e.value)
    with pytest.raises(Unavailable, match="Unable to connect"):
        open_session(zenoh_config([f"tcp/127.0.0.1:{free_port()}"], None))


def test_the_listener_receives_from_a_real_session():
    """A peer publishing poses and health on 127.0.0.1; the listener's callback on zenoh's thread, the parsing
    on this one."""
    port = free_port()
    li = Listener("*")
    poses_arrived, health_arrived = threading.Event(), threading.Event()
    first_seq: list[int] = []

    def on_sample(sample) -> None:
        li.on_sample(sample)
        if str(sample.key_expr).endswith("/health"):
            health_arrived.set()
        else:
            first_seq.append(Pose.model_validate_json(sample.payload.to_bytes()).seq)
            if len(first_seq) >= 4:
                poses_arrived.set()

    with open_loopback(loopback_config(listen=port)) as robot:
        conf = zenoh_config([f"tcp/127.0.0.1:{port}"], None)  # as `listen --connect` builds it: client mode
        with open_session(conf) as laptop:
            subs = [laptop.declare_subscriber(key("*", t), on_sample) for t in ("pose", "health")]
            pub = robot.declare_publisher(key("bot", "pose"))
            seq = 0
            # Publish until the subscription has reached the robot and four poses came through.
            while not poses_arrived.wait(0.02) and seq < 2000:
                pub.put(pose(seq).model_dump_json())
                seq += 1
            assert poses_arrived.is_set(), f"{len(first_seq)} poses after {seq} puts"
            robot.put(key("bot", "health"), health("degraded").model_dump_json())
            assert health_arrived.wait(10)
            for s in subs:
                s.undeclare()
    li.drain()
    v = li.robots["bot"]
    assert li.malformed == 0 and v.restarts == 0 and v.health.state == "degraded"
    assert v.poses == len(first_seq) and v.last_seq == first_seq[-1] < seq
    assert v.poses + v.gaps == v.last_seq - first_seq[0] + 1  # every sequence number either arrived or is a gap


def jpeg(level: int) -> bytes:
    ok, data = cv2.imencode(".jpg", np.full((24, 32), level, np.uint8))
    assert ok
    return data.tobytes()


def info(seq: int, grey: float = 120.0) -> str:
    return ImageInfo(t_ns=seq, seq=seq, width=32, height=24, grey_level=grey, led_duty=0.25).model_dump_json()


def test_image_keeps_the_latest_preview_per_robot_and_refuses_malformed_ones(tmp_path: Path):
    li = Listener("*", image_path=tmp_path / "cam.jpg")
    for level in (10, 20, 30):
        li.image_inbox.put((key("alpha", "image"), jpeg(level), info(level, grey=float(level)).encode()))
    li.image_inbox.put((key("beta", "image"), jpeg(200), info(1).encode()))
    li.image_inbox.put((key("beta", "image"), jpeg(90), None))  # no ImageInfo attached
    li.image_inbox.put((key("beta", "image"), b"PNG?", info(2).encode()))  # not a JPEG
    li.image_inbox.put((key("beta", "image"), jpeg(90), b'{"seq": 3}'))  # an ImageInfo it is not
    assert li.drain() == 7
    assert li.malformed == 3
    assert (tmp_path / "cam.alpha.jpg").read_bytes() == jpeg(30)
    assert (tmp_path / "cam.beta.jpg").read_bytes() == jpeg(200)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["cam.alpha.jpg", "cam.beta.jpg"]  # no temporary left
    s = li.summary(1.0)["robots"]
    assert s["alpha"]["images"] == 3 and s["alpha"]["image"] == str(tmp_path / "cam.alpha.jpg")
    assert (s["alpha"]["grey_level"], s["alpha"]["led_duty"]) == (30.0, 0.25)
    assert s["beta"]["images"] == 1
    li.close()


def test_image_for_one_robot_is_the_file_given_and_an_unwritable_one_is_an_output_error(tmp_path: Path):
    li = Listener("solo", image_path=tmp_path / "solo.jpg")
    li.image_inbox.put((key("solo", "image"), jpeg(50), info(0).encode()))
    li.drain()
    assert (tmp_path / "solo.jpg").read_bytes() == jpeg(50)
    bad = Listener("solo", image_path=tmp_path / "missing" / "solo.jpg")
    bad.image_inbox.put((key("solo", "image"), jpeg(50), info(0).encode()))
    with pytest.raises(OutputError, match=r"missing/solo\.jpg"):
        bad.drain()


def test_listen_image_receives_the_preview_from_a_real_session(tmp_path: Path):
    """listen() itself, as `robotd listen --image` calls it, with a peer that publishes previews (the JPEG as
    payload, its ImageInfo as attachment) while someone subscribes, as the daemon does."""
    port = free_port()
    out = tmp_path / "bot.jpg"
    stop = threading.Event()
    put: list[int] = []

    def robot_side(session) -> None:
        pub = session.declare_publisher(key("bot", "image"))
        while not stop.is_set() and len(put) < 2000:
            if pub.matching_status.matching:  # only while someone subscribes
                level = 5 * (len(put) % 50)
                pub.put(jpeg(level), attachment=info(len(put)))
                put.append(level)
            stop.wait(0.02)
        pub.undeclare()

    with open_loopback(loopback_config(listen=port)) as robot:
        t = threading.Thread(target=robot_side, args=(robot,))
        t.start()
        try:
            summary = listen(robot="bot", connect=[f"tcp/127.0.0.1:{port}"], zenoh_file=None, tum=None, csv_path=None,
                             duration_s=3.0, plot_path=None, image_path=out)  # fmt: skip
        finally:
            stop.set()
            t.join(10)
    got = summary["robots"]["bot"]
    assert put and 1 <= got["images"] <= len(put) and summary["malformed"] == 0
    assert got["image"] == str(out)
    assert out.read_bytes() in {jpeg(level) for level in put}
    assert cv2.imdecode(np.frombuffer(out.read_bytes(), np.uint8), cv2.IMREAD_GRAYSCALE).shape == (24, 32)
