"""export-mcap's IMU: the /imu channel and the base_link → imu transform, read back with the mcap library (not
the SDK that wrote them)."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from robotd import recording
from robotd.laptop.export_mcap import export
from robotd.tum import write_tum

pytest.importorskip("foxglove")
from mcap.reader import make_reader
from mcap_protobuf.decoder import DecoderFactory


@pytest.fixture(scope="session")
def imu_drive(tmp_path_factory):
    from tests.e2e.imu_drive import imu_drive_path

    return imu_drive_path(tmp_path_factory)


def read_back(path: Path):
    with open(path, "rb") as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        summary = reader.get_summary()
        channels = {c.topic: c for c in summary.channels.values()}
        schemas = {c.topic: summary.schemas[c.schema_id] for c in summary.channels.values()}
        imu = [(m.log_time, json.loads(m.data)) for _, _, m in reader.iter_messages(topics=["/imu"])]
        health = [json.loads(m.data) for _, _, m in reader.iter_messages(topics=["/robotd/health"])]
        tf = [t for _, _, _, t in reader.iter_decoded_messages(topics=["/tf"])]
    return channels, schemas, imu, health, tf


def test_imu_samples_are_exported_on_imu_with_their_schema_and_the_mount(imu_drive, tmp_path):
    rec = recording.load(imu_drive)
    out = tmp_path / "drive.mcap"
    summary = export(imu_drive, out)
    channels, schemas, imu, health, tf = read_back(out)
    by_frame = [s for samples in rec.imu_by_frame() for s in samples]  # up to the last frame, as the odometry got
    assert summary["imu"] == len(imu) == len(by_frame) > 300
    assert channels["/imu"].message_encoding == "json" and schemas["/imu"].encoding == "jsonschema"
    schema = json.loads(schemas["/imu"].data)
    assert schema["title"] == "robotd.Imu"
    assert {"timestamp", "angular_velocity", "linear_acceleration"} <= set(schema["properties"])
    for (log_time, msg), s in zip(imu, by_frame, strict=True):
        assert log_time == s.t_ns == msg["t_ns"]
        assert msg["timestamp"] == {"sec": s.t_ns // 1_000_000_000, "nsec": s.t_ns % 1_000_000_000}
        assert msg["frame_id"] == "imu"
        assert [msg["angular_velocity"][a] for a in "xyz"] == list(s.gyro)
        assert [msg["linear_acceleration"][a] for a in "xyz"] == list(s.accel)
    # The IMU's axes in the base frame (the recording's mount: level here), beside the camera's.
    to_imu = [t for t in tf if t.child_frame_id == "imu"]
    assert to_imu and all(t.parent_frame_id == "base_link" for t in to_imu)
    q = to_imu[0].rotation
    assert np.allclose([q.x, q.y, q.z, q.w], [0.0, 0.0, 0.0, 1.0])
    # Health as the replay measured it: the IMU samples it took and the bias its filter learnt.
    assert health and health[-1]["imu_samples"] == len(by_frame)
    assert isinstance(health[-1]["gyro_bias_rps"], float)  # the key is always there (null without a gyro)


def test_a_turned_imu_mount_is_the_transforms_rotation_and_no_imu_means_no_channel(tiny_recording, tmp_path):
    import math

    from robotd.recording import ImuInfo, RecordingWriter

    src = recording.load(tiny_recording)
    rec = tmp_path / "turned"
    with RecordingWriter(rec, src.camera, src.fps, imu=ImuInfo(200.0, 0.0, 0.0, math.pi / 2)) as w:
        for k, t in enumerate(src.t_ns.tolist()):
            w.add_frame(np.ascontiguousarray(src.frames[k]), t)
            w.add_imu(t - 1000, (0.1, 0.2, 0.3), (0.0, 0.0, 9.8))
    est = tmp_path / "est.tum"
    write_tum(est, src.t_ns, np.zeros((len(src), 2)), np.zeros(len(src)))
    summary = export(rec, tmp_path / "turned.mcap", est)
    _, _, imu, _, tf = read_back(tmp_path / "turned.mcap")
    assert summary["imu"] == len(imu) == len(src)
    q = next(t for t in tf if t.child_frame_id == "imu").rotation
    assert np.allclose([q.x, q.y, q.z, q.w], [0.0, 0.0, math.sin(math.pi / 4), math.cos(math.pi / 4)])
    # A recording without an IMU has no /imu channel and no imu frame.
    export(tiny_recording, tmp_path / "plain.mcap", est)
    channels, _, imu, _, tf = read_back(tmp_path / "plain.mcap")
    assert "/imu" not in channels and not imu and all(t.child_frame_id != "imu" for t in tf)
