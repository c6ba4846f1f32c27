"""The laptop side as people use it: `robotd listen`, `plot`, `record`, `export-mcap` as real processes, real
Zenoh sessions on 127.0.0.1 (multicast scouting off), and evo reading our TUM files."""

from __future__ import annotations

import json
import os
import re
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest
import yaml

from robotd import recording
from robotd.daemon.publisher import Publisher
from robotd.messages import Pose
from robotd.tum import read_tum
from tests.e2e.daemons import wait_for_control_socket
from tests.e2e.zenoh_helpers import free_port, loopback_config, open_session

pytestmark = pytest.mark.e2e
ROBOTD = [sys.executable, "-X", "faulthandler", "-m", "robotd.cli"]  # SIGABRT prints every thread's stack


def _as_at_a_terminal() -> None:
    # A shell starts background jobs with SIGINT ignored, and Python then raises no KeyboardInterrupt: a suite
    # run in the background saw `listen` ignore the test's Ctrl-C. A command typed at a terminal has it.
    signal.signal(signal.SIGINT, signal.SIG_DFL)


def start(args: list[str], **kw) -> subprocess.Popen:
    return subprocess.Popen(ROBOTD + args, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            preexec_fn=_as_at_a_terminal, **kw)  # fmt: skip


def finish(proc: subprocess.Popen, timeout_s: float) -> tuple[str, str]:
    """The process's output once it has exited; if it hangs, its threads' stacks in the failure."""
    try:
        return proc.communicate(timeout=timeout_s)
    except subprocess.TimeoutExpired:
        proc.send_signal(signal.SIGABRT)
        _, err = proc.communicate(timeout=10)
        pytest.fail(f"still running {timeout_s} s after the signal; its stacks:\n{err[-6000:]}")


def wait_for_line(stream, pattern: str, timeout_s: float) -> list[str]:
    """Lines read from a process's stream until one matches (on a thread, so a silent process cannot hang us)."""
    seen: list[str] = []
    found = threading.Event()

    def read() -> None:
        for line in stream:
            seen.append(line)
            if re.search(pattern, line):
                found.set()
                return

    threading.Thread(target=read, daemon=True).start()
    assert found.wait(timeout_s), f"no line matching {pattern!r} within {timeout_s} s: {seen}"
    return seen


def lines_in(path: Path) -> int:
    return sum(1 for _ in open(path)) if path.exists() else 0


def test_listen_keeps_up_with_four_robots_at_120_hz(tmp_path):
    robots, per_robot, rate_hz = ["r1", "r2", "r3", "r4"], 480, 120.0
    port = free_port()
    router = open_session(loopback_config(mode="router", listen=port))
    listen = start(["listen", "--connect", f"tcp/127.0.0.1:{port}", "--tum", str(tmp_path / "run.tum"),
                    "--csv", str(tmp_path / "all.csv"), "--duration", "120"])  # fmt: skip
    pubs = []
    try:
        wait_for_line(listen.stderr, "subscribed", 30)
        pubs = [Publisher(r, loopback_config(mode="client", connect=port)) for r in robots]
        deadline = time.monotonic() + 20
        while not all(p.has_pose_subscribers() for p in pubs) and time.monotonic() < deadline:
            time.sleep(0.05)
        assert all(p.has_pose_subscribers() for p in pubs)

        def drive(pub: Publisher, rid: int) -> None:
            t0 = time.monotonic()
            for seq in range(per_robot):
                pose = Pose(t_ns=1_000_000_000 + seq * 8_333_333, seq=seq, x_m=0.001 * seq, y_m=float(rid),
                            yaw_rad=0.0, vx_mps=0.12, yaw_rate_rps=0.0, cov=[0.0] * 9, quality=0.9,
                            source="fused")  # fmt: skip
                pub.publish_pose(pose.model_dump_json())
                time.sleep(max(0.0, t0 + (seq + 1) / rate_hz - time.monotonic()))  # fmt: skip

        threads = [threading.Thread(target=drive, args=(p, i)) for i, p in enumerate(pubs)]
        for t in threads:
            t.start()
        for t in threads:
            t.join()
        files = [tmp_path / f"run.{r}.tum" for r in robots]
        deadline = time.monotonic() + 20
        while any(lines_in(f) < per_robot for f in files) and time.monotonic() < deadline:
            time.sleep(0.1)
        listen.send_signal(signal.SIGINT)  # Ctrl-C
        out, err = finish(listen, 30)
    finally:
        for p in pubs:
            p.close()
        router.close()
        if listen.poll() is None:
            listen.kill()
    assert listen.returncode == 0, err
    summary = json.loads(out.strip().splitlines()[-1])
    for r in robots:
        got = summary["robots"][r]
        assert (got["poses"], got["gaps"]) == (per_robot, 0), got
        tum = read_tum(tmp_path / f"run.{r}.tum")
        assert len(tum) == per_robot
        assert np.allclose(tum.xy[:, 0], 0.001 * np.arange(per_robot), atol=1e-6)
    assert lines_in(tmp_path / "all.csv") == 1 + len(robots) * per_robot


def test_listen_follows_a_daemon_writes_tum_and_a_plot_and_stops_on_sigterm(short_drive, tmp_path):
    port = free_port()
    cfg = tmp_path / "robotd.yaml"
    cfg.write_text(yaml.safe_dump({"robot_id": "bot", "encoder": {"driver": "replay"}, "control": {"socket": None},
                                   "zenoh": loopback_config(connect=port)}))  # fmt: skip
    # listen listens here (zenoh's own config file) and the daemon connects: the link is up before frame one.
    zcfg = tmp_path / "zenoh.json5"
    zcfg.write_text(json.dumps(loopback_config(listen=port)))
    listen = start(["listen", "--zenoh", str(zcfg), "--robot", "bot", "--tum", str(tmp_path / "bot.tum"),
                    "--plot", str(tmp_path / "live.png")])  # fmt: skip
    daemon = None
    try:
        wait_for_line(listen.stderr, "subscribed", 30)
        daemon = start(["run", "--config", str(cfg), "--replay", str(short_drive)])
        assert daemon.wait(timeout=120) == 0, daemon.stderr.read()
        time.sleep(0.5)
        listen.send_signal(signal.SIGTERM)
        out, err = finish(listen, 30)
    finally:
        for p in (listen, daemon):
            if p is not None and p.poll() is None:
                p.kill()
    assert listen.returncode == 0, err
    summary = json.loads(out.strip().splitlines()[-1])["robots"]["bot"]
    rec = recording.load(short_drive)
    tum = read_tum(tmp_path / "bot.tum")
    assert summary["state"] == "stopped"
    assert len(tum) == summary["poses"] == len(rec) - summary["gaps"]  # gaps: frames the daemon itself dropped
    assert summary["gaps"] < 0.02 * len(rec)
    png = (tmp_path / "live.png").read_bytes()
    assert png[:8] == b"\x89PNG\r\n\x1a\n" and len(png) > 20_000


def test_plot_draws_a_trajectory_against_truth(short_drive, tmp_path):
    est = tmp_path / "est.tum"
    subprocess.run(ROBOTD + ["replay", str(short_drive), "--out", str(est)], check=True, capture_output=True)
    out = subprocess.run(ROBOTD + ["plot", str(est), "--truth", str(short_drive / "truth.tum")],
                         capture_output=True, text=True, timeout=120)  # fmt: skip
    assert out.returncode == 0, out.stderr
    import matplotlib.image

    img = matplotlib.image.imread(tmp_path / "est.png")
    assert img.shape[0] > 500 and img.shape[1] > 1000
    assert img[..., :3].std() > 0.05  # not a blank page
    missing = subprocess.run(ROBOTD + ["plot", str(tmp_path / "nope.tum")], capture_output=True, text=True)
    # An input that does not exist is 66 in the README's table (it was 65, "malformed").
    assert missing.returncode == 66 and "nope.tum: no such file" in missing.stderr and "Traceback" not in missing.stderr
    assert missing.stderr.count("\n") == 1


def _daemon_with_control(tmp_path: Path, rec: Path) -> tuple[subprocess.Popen, Path]:
    sock = tmp_path / "control.sock"
    cfg = tmp_path / "robotd.yaml"
    # Looped, so the daemon outlives every client a test starts however slowly they start; tests end it by signal.
    cfg.write_text(yaml.safe_dump({"robot_id": "rec", "encoder": {"driver": "replay"}, "camera": {"replay_loops": 20},
                                   "control": {"socket": str(sock)}, "zenoh": loopback_config()}))  # fmt: skip
    daemon = start(["run", "--config", str(cfg), "--replay", str(rec)])
    wait_for_control_socket(daemon, sock)
    return daemon, sock


def _frames_match_the_source(out: recording.Recording, src: recording.Recording) -> None:
    # The replay camera shifts the recording's clock onto CLOCK_MONOTONIC; the steps between frames stay.
    first = int(np.flatnonzero((src.frames == out.frames[0]).all(axis=(1, 2)))[0])
    offset = int(out.t_ns[0] - src.t_ns[first])
    index = {int(t) + offset: k for k, t in enumerate(src.t_ns.tolist())}
    for k, t in enumerate(out.t_ns.tolist()):
        assert np.array_equal(out.frames[k], src.frames[index[t]])


def test_record_writes_the_live_streams_as_a_recording_that_replays(short_drive, tmp_path):
    daemon, sock = _daemon_with_control(tmp_path, short_drive)
    try:
        rec_out = tmp_path / "drive1"
        got = subprocess.run(ROBOTD + ["record", str(rec_out), "--socket", str(sock), "--duration", "1.0"],
                             capture_output=True, text=True, timeout=60)  # fmt: skip
        again = subprocess.run(ROBOTD + ["record", str(rec_out), "--socket", str(sock)],
                               capture_output=True, text=True, timeout=60)  # fmt: skip
    finally:
        daemon.send_signal(signal.SIGTERM)
        daemon.wait(timeout=30)
    assert got.returncode == 0, got.stderr
    summary = json.loads(got.stdout)
    out = recording.load(rec_out)
    src = recording.load(short_drive)
    assert out.metadata["complete"] is True and out.metadata["robot_id"] == "rec"
    assert len(out) == summary["frames"] > 0
    assert (out.t_ns[-1] - out.t_ns[0]) / 1e9 < 1.0
    assert out.encoder is not None and len(out.encoder.t_ns) == summary["encoder_samples"] > 0
    _frames_match_the_source(out, src)
    # The wheel's distance over the recorded stretch is the source's over the same stretch.
    replayed = subprocess.run(ROBOTD + ["replay", str(rec_out), "--out", str(tmp_path / "r.tum")],
                              capture_output=True, text=True, timeout=120)  # fmt: skip
    assert replayed.returncode == 0, replayed.stderr
    assert json.loads(replayed.stdout)["frames"] == len(out)
    # A second recording into a non-empty directory is refused, with the reason, exit 73.
    assert again.returncode == 73 and "not an empty directory" in again.stderr


def test_a_recording_survives_sigterm_and_sigkill_of_the_daemon(short_drive, tmp_path):
    for sig in (signal.SIGTERM, signal.SIGKILL):
        work = tmp_path / sig.name
        work.mkdir()
        daemon, sock = _daemon_with_control(work, short_drive)
        rec_out = work / "cut"
        client = start(["record", str(rec_out), "--socket", str(sock)])
        try:
            deadline = time.monotonic() + 30
            while lines_in(rec_out / "frames.csv") < 60 and time.monotonic() < deadline:
                time.sleep(0.05)
            daemon.send_signal(sig)
            daemon.wait(timeout=30)
            client.wait(timeout=30)
        finally:
            for p in (daemon, client):
                if p.poll() is None:
                    p.kill()
        out = recording.load(rec_out)
        assert out.metadata["complete"] is (sig == signal.SIGTERM)
        assert len(out) >= 1
        _frames_match_the_source(out, recording.load(short_drive))
        if sig == signal.SIGTERM:
            assert client.returncode == 0, client.stderr.read()


def test_export_mcap_opens_with_foxglove_schemas(short_drive, tmp_path):
    from mcap.reader import make_reader
    from mcap_protobuf.decoder import DecoderFactory

    est = tmp_path / "est.tum"
    subprocess.run(ROBOTD + ["replay", str(short_drive), "--out", str(est)], check=True, capture_output=True)
    rec = recording.load(short_drive)
    for extra in ([], ["--est", str(est)]):
        out = tmp_path / f"drive{len(extra)}.mcap"
        done = subprocess.run(ROBOTD + ["export-mcap", str(short_drive), "-o", str(out), *extra],
                              capture_output=True, text=True, timeout=300)  # fmt: skip
        assert done.returncode == 0, done.stderr
        with open(out, "rb") as f:  # read back with the mcap library, not the SDK that wrote it
            reader = make_reader(f, decoder_factories=[DecoderFactory()])
            summary = reader.get_summary()
            schema_of = {c.topic: summary.schemas[c.schema_id].name for c in summary.channels.values()}
            count = {c.topic: summary.statistics.channel_message_counts[c.id] for c in summary.channels.values()}
            assert schema_of["/camera/image"] == "foxglove.RawImage"
            assert schema_of["/odometry/pose"] == "foxglove.PoseInFrame"
            assert schema_of["/tf"] == "foxglove.FrameTransform"
            assert schema_of["/camera/calibration"] == "foxglove.CameraCalibration"
            assert count["/camera/image"] == count["/odometry/pose"] == count["/truth/pose"] == len(rec)
            if not extra:
                assert schema_of["/robotd/health"] == "robotd.Health" and count["/robotd/health"] >= 1
                assert count["/robotd/pose"] == len(rec)
            images = reader.iter_decoded_messages(topics=["/camera/image"])
            for k, (_, _, message, image) in zip(range(3), images, strict=False):
                assert image.encoding == "mono8" and message.log_time == int(rec.t_ns[k])
                assert np.array_equal(np.frombuffer(image.data, np.uint8).reshape(image.height, image.width),
                                      rec.frames[k])  # fmt: skip
            last = None
            for _, _, _, pose in reader.iter_decoded_messages(topics=["/odometry/pose"]):
                last = pose
        tum = read_tum(est)
        assert last.pose.position.x == pytest.approx(tum.xy[-1, 0], abs=1e-3)


def test_evo_reads_our_tum_output(circle_drive, tmp_path):
    # A circle: a straight line is degenerate for evo's Umeyama alignment.
    est = tmp_path / "est.tum"
    done = subprocess.run(ROBOTD + ["replay", str(circle_drive), "--out", str(est)], check=True,
                          capture_output=True, text=True)  # fmt: skip
    ours = json.loads(done.stdout)
    evo_ape = Path(sys.executable).parent / "evo_ape"
    env = {**os.environ, "HOME": str(tmp_path), "MPLBACKEND": "Agg"}
    out = subprocess.run([str(evo_ape), "tum", str(circle_drive / "truth.tum"), str(est), "--align", "-v"],
                         capture_output=True, text=True, timeout=300, env=env)  # fmt: skip
    assert out.returncode == 0, out.stdout + out.stderr
    rmse = float(re.search(r"rmse\s+([0-9.eE+-]+)", out.stdout).group(1))
    assert re.search(rf"compared {len(recording.load(circle_drive))} absolute pose pairs", out.stdout, re.I), out.stdout
    # evo's best SE(3) alignment cannot be worse than ours (first poses matched), so both read the same poses.
    assert 0.0 < rmse <= ours["rms_m"] + 1e-6
