"""The IMU through the daemon, in this process: the frame pipe's atomic writes, the worker's samples, the replay
and sim IMU drivers, the drivers built from the config, health, and the recorder's imu.csv."""

from __future__ import annotations

import asyncio
import errno
import json
import math
import multiprocessing as mp
import os
import pickle
import struct
import sys
import threading
import time
import types
from pathlib import Path

import numpy as np
import pytest

from robotd import recording
from robotd.config import parse
from robotd.daemon import drivers as drivers_module
from robotd.daemon.drivers import build_drivers
from robotd.daemon.health import Counters, HealthReporter, LatencyWindow
from robotd.daemon.recorder import Recorder
from robotd.daemon.ring import FrameRing
from robotd.daemon.service import Service
from robotd.daemon.worker import (
    PIPE_ATOMIC_BYTES,
    FrameDropped,
    FrameMessage,
    FrameSender,
    PoseResult,
    SamplesMessage,
    WorkerReady,
    WorkerSpec,
    encode_frame,
)
from robotd.errors import ConfigError, DeviceUnavailable
from robotd.estimator.imu import ImuSample
from robotd.hardware.illuminator import PwmIlluminator
from robotd.hardware.imu import ScriptedImu
from robotd.hardware.imu_playback import ReplayImu
from robotd.loopback import loopback_config
from robotd.recording import ImuInfo
from tests.e2e.imu_drive import IMU_DRIVE, imu_drive_path
from tests.worker_harness import run_worker


@pytest.fixture(scope="session")
def imu_drive(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return imu_drive_path(tmp_path_factory)


def imu_samples(n: int, t0: int = 1_000_000_000, step: int = 5_000_000) -> list[ImuSample]:
    return [ImuSample(t0 + k * step, (0.001 * k, -0.002 * k, 0.5 + k), (9.8, 0.01 * k, -k / 7)) for k in range(n)]


def wheel_samples(n: int, t0: int = 1_000_000_000, step: int = 2_000_000) -> list[tuple[int, int]]:
    return [(t0 + k * step, k % 128) for k in range(n)]


# -- the frame pipe -------------------------------------------------------------------------------------------
def read_available(fd: int) -> bytes:
    """Everything in the pipe now, without waiting."""
    os.set_blocking(fd, False)
    chunks = []
    while True:
        try:
            chunk = os.read(fd, 65536)
        except BlockingIOError:
            break
        if not chunk:
            break
        chunks.append(chunk)
    return b"".join(chunks)


def split_messages(data: bytes) -> tuple[list, int]:
    """Connection-framed messages in data, and how many bytes are left over (a message cut short)."""
    out, i = [], 0
    while i + 4 <= len(data):
        (n,) = struct.unpack("!i", data[i : i + 4])
        if i + 4 + n > len(data):
            break
        out.append(pickle.loads(data[i + 4 : i + 4 + n]))
        i += 4 + n
    return out, len(data) - i


def test_a_frame_with_many_samples_goes_as_whole_atomic_writes_in_order():
    wheel, imu = wheel_samples(3000), imu_samples(1500)
    pieces = encode_frame(42, wheel, imu)
    assert len(pieces) > 10
    assert all(len(data) <= PIPE_ATOMIC_BYTES for _, data in pieces)
    msgs = [m for m, _ in pieces]
    assert all(isinstance(m, SamplesMessage) for m in msgs[:-1]) and isinstance(msgs[-1], FrameMessage)
    assert msgs[-1].seq == 42
    assert [s for m in msgs for s in m.wheel] == wheel and [s for m in msgs for s in m.imu] == imu
    for m, data in pieces:  # each piece is what Connection.recv reads back
        assert split_messages(data) == ([m], 0)
    # The usual frame, a few samples of each, is one write.
    assert [type(m) for m, _ in encode_frame(7, wheel[:4], imu[:2])] == [FrameMessage]


def test_a_full_pipe_drops_frames_but_never_tears_a_message_or_loses_a_sample():
    # The premise: multiprocessing's own send of a message larger than PIPE_BUF into a non-blocking pipe with a
    # little room writes part of it before it fails; the reader would then take the next message's bytes for
    # the rest of this one. That is how the daemon sent frames before FrameSender.
    rx, tx = mp.Pipe(duplex=False)
    os.set_blocking(tx.fileno(), False)
    with pytest.raises(BlockingIOError):
        while True:
            tx.send(FrameMessage(0, ()))
    head = os.read(rx.fileno(), 8192)  # room for two pages
    with pytest.raises(BlockingIOError):
        tx.send(FrameMessage(1, wheel_samples(1500)))  # about 20 KiB
    _, torn = split_messages(head + read_available(rx.fileno()))
    assert torn > 0  # part of the message sits in the pipe: every later read would be out of step
    rx.close()
    tx.close()

    # FrameSender under the same pressure: frames are refused when the pipe is full, but what is in the pipe
    # is whole messages only, and samples that did not get through go with the next frame that does.
    rx, tx = mp.Pipe(duplex=False)
    sender = FrameSender(tx)
    sent_wheel: list[tuple[int, int]] = []
    sent_imu: list[ImuSample] = []
    accepted: list[int] = []
    refused = 0
    seq = 0
    while refused < 3:
        w = wheel_samples(250, t0=10_000_000 * seq)
        i = imu_samples(100, t0=10_000_000 * seq)
        sent_wheel += w
        sent_imu += i
        if sender.send(seq, w, i):
            accepted.append(seq)
        else:
            refused += 1
        seq += 1
    assert accepted and sender.pending > 0
    got, torn = split_messages(read_available(rx.fileno()))
    assert torn == 0
    # Drained: the next frame gets through, with every sample held back.
    last = seq
    assert sender.send(last, [], []) and sender.pending == 0
    more, torn = split_messages(read_available(rx.fileno()))
    assert torn == 0
    got += more
    assert [m.seq for m in got if isinstance(m, FrameMessage)] == accepted + [last]
    assert [s for m in got for s in m.wheel] == sent_wheel
    assert [s for m in got for s in m.imu] == sent_imu
    rx.close()
    tx.close()


def test_a_worker_that_is_gone_is_an_oserror_for_the_sender():
    rx, tx = mp.Pipe(duplex=False)
    sender = FrameSender(tx)
    rx.close()
    with pytest.raises(OSError) as e:
        sender.send(0, wheel_samples(3), imu_samples(3))
    assert e.value.errno == errno.EPIPE
    tx.close()


# -- the worker -----------------------------------------------------------------------------------------------
def test_the_worker_steps_the_odometry_with_each_frames_imu_samples(imu_drive, monkeypatch):
    from robotd.estimator import odometry

    rec = recording.load(imu_drive)
    calls: list[tuple[int, list, list]] = []
    made: list = []

    class Spy(odometry.Odometry):
        def __init__(self, *a, **k) -> None:
            super().__init__(*a, **k)
            made.append(self)

        def step(self, frame, t_ns, encoder_samples=(), imu_samples=()):
            calls.append((t_ns, list(encoder_samples), list(imu_samples)))
            return super().step(frame, t_ns, encoder_samples, imu_samples)

    monkeypatch.setattr(odometry, "Odometry", Spy)
    n = 30
    cam = rec.camera
    rotation = ImuInfo(200.0, 0.1, -0.2, 0.3).rotation()
    by_frame = list(rec.imu_by_frame())[:n]
    wheel_by_frame = list(rec.wheel_by_frame())[:n]
    with FrameRing(None, n, cam.height, cam.width, create=True) as ring:
        for seq in range(n):
            if seq != 5:  # frame 5 is never in the ring: dropped, its samples kept for frame 6
                ring.write(seq, rec.frames[seq], int(rec.t_ns[seq]), seq)
        spec = WorkerSpec(ring.name, n, cam, "keyframe", None, fusion=True, wheel=rec.encoder.info,
                          imu_rotation=tuple(rotation.ravel().tolist()))  # fmt: skip
        messages = []
        for seq in range(n):
            # What FrameSender writes: frame 10's samples split into SamplesMessages ahead of it.
            limit = 200 if seq == 10 else PIPE_ATOMIC_BYTES
            messages += [m for m, _ in encode_frame(seq, wheel_by_frame[seq], by_frame[seq], limit=limit)]
        assert sum(isinstance(m, SamplesMessage) for m in messages) >= 2
        replies = run_worker(spec, messages)

    assert replies[0] == WorkerReady(os.getpid())
    assert [r for r in replies if isinstance(r, FrameDropped)] == [FrameDropped(5)]
    poses = [r for r in replies if isinstance(r, PoseResult)]
    assert [p.seq for p in poses] == [s for s in range(n) if s != 5]
    assert len(made) == 1 and np.allclose(made[0].imu_rotation, rotation)
    want = [by_frame[s] for s in range(n) if s != 5]
    want[5] = by_frame[5] + by_frame[6]  # frame 6 (the sixth stepped) carries dropped frame 5's samples
    assert [c[2] for c in calls] == want
    assert sum(len(c[2]) for c in calls) == sum(len(b) for b in by_frame) > n
    assert calls[5][1] == wheel_by_frame[5] + wheel_by_frame[6]
    assert poses[-1].gyro_bias_rps == made[0].gyro_bias_rps


# -- the replay and sim IMU drivers ---------------------------------------------------------------------------
def collect(imu, until) -> list[tuple[ImuSample, int]]:
    """(sample, CLOCK_MONOTONIC when it arrived) until until(samples) holds or 30 s passed."""
    got: list[tuple[ImuSample, int]] = []
    enough = threading.Event()

    def on(sample: ImuSample) -> None:
        got.append((sample, time.monotonic_ns()))
        if until(got):
            enough.set()

    imu.start(on)
    finished = enough.wait(30)
    imu.close()
    assert finished, f"{len(got)} samples"
    return got


def test_the_replay_imu_plays_in_step_with_the_camera_loops_included():
    rec_t0 = 5_000_000_000
    t = np.array([rec_t0 - 2_000_000, rec_t0 + 1_000_000, rec_t0 + 9_000_000, rec_t0 + 21_000_000])
    gyro = np.arange(12, dtype=float).reshape(4, 3)
    accel = -gyro
    period = 20_000_000  # the camera's pass: the last sample belongs after its last frame
    origin = time.monotonic_ns() + 50_000_000
    imu = ReplayImu(t, gyro, accel, rec_t0_ns=rec_t0, origin=lambda: origin, loops=3, period_ns=period)
    got = collect(imu, lambda g: len(g) == 3 + 3 + 4)
    want_t = [int(v) + k * period for k in range(3) for v in (t[:3] if k < 2 else t)]
    assert [s.t_ns for s, _ in got] == want_t  # the recording's own clock, each pass one period on
    assert [s.gyro for s, _ in got][:3] == [tuple(g) for g in gyro[:3].tolist()]
    assert got[2][0].accel == (-6.0, -7.0, -8.0)
    # Each handed on no earlier than its time on the replay's clock.
    assert all(arrived >= origin + (s.t_ns - rec_t0) for s, arrived in got)
    assert imu.stats.samples == len(got) and imu.closed

    # Beside a live encoder the replay camera stamps on CLOCK_MONOTONIC, and so does the IMU.
    imu = ReplayImu(t, gyro, accel, rec_t0_ns=rec_t0, origin=lambda: origin, monotonic=True)
    got = collect(imu, lambda g: len(g) == 4)
    assert [s.t_ns for s, _ in got] == [int(v) - rec_t0 + origin for v in t]


def test_looped_replay_samples_keep_increasing_when_the_recording_has_some_before_its_first_frame():
    # `robotd record` writes with its first frame the samples since the frame before it, stamped before the first
    # frame's time, and with its last frame those up to that frame's hand-over, after it: a pass that ran on to
    # rec_t0 + one period overlapped the next pass's first samples (shifted one period on), and every loop
    # handed the filter samples going back in time (and a recorder dropped them, or ended on the wheel's).
    from robotd.hardware.encoder import ReplayEncoder

    rec_t0, period = 5_000_000_000, 20_000_000
    t = np.array([rec_t0 - 2_000_000, rec_t0 + 1_000_000, rec_t0 + 9_000_000, rec_t0 + 19_000_000])
    origin = time.monotonic_ns()
    imu = ReplayImu(t, np.zeros((4, 3)), np.zeros((4, 3)), rec_t0_ns=rec_t0, origin=lambda: origin, loops=3,
                    period_ns=period)  # fmt: skip
    got = [s.t_ns - rec_t0 for s, _ in collect(imu, lambda g: g[-1][0].t_ns >= rec_t0 + 2 * period + 19_000_000)]
    # Each pass covers one period from its first sample on: the next pass's first sample takes over from there.
    ms = 1_000_000
    assert got == [-2 * ms, 1 * ms, 9 * ms, 18 * ms, 21 * ms, 29 * ms, 38 * ms, 41 * ms, 49 * ms, 59 * ms]
    wheel: list = []
    done = threading.Event()

    def on_wheel(sample) -> None:
        wheel.append(sample.t_ns - rec_t0)
        if len(wheel) == len(got):
            done.set()

    enc = ReplayEncoder(t, [0, 1, 2, 3], rec_t0_ns=rec_t0, origin=lambda: origin, loops=3, period_ns=period)
    enc.start(on_wheel)
    assert done.wait(30)
    enc.close()
    assert wheel == got  # the wheel's passes as the IMU's


def test_the_replay_imu_stops_at_once_when_closed():
    t = np.array([0, 60_000_000_000])  # the second sample is a minute away
    imu = ReplayImu(t, np.zeros((2, 3)), np.zeros((2, 3)), rec_t0_ns=0, origin=time.monotonic_ns)
    got = []
    imu.start(got.append)
    imu.close()  # joins the thread, which must not sit out its minute (close() gives it 2 s)
    assert not imu._thread.is_alive()
    assert len(got) <= 1


def test_the_sim_imu_hands_on_the_simulators_own_samples(imu_drive):
    from robotd.hardware.sim import SimRig

    rig = SimRig(IMU_DRIVE)
    imu = rig.imu()
    rig.mono_t0_ns = time.monotonic_ns()  # as the sim camera's open() does
    got = collect(imu, lambda g: len(g) >= 40)
    rec = recording.load(imu_drive)  # the same spec, written by `robotd simulate`
    k = len(got)
    rec_offsets = (rec.imu.t_ns[:k] - 1_000_000_000).tolist()  # simulate() starts its clock at 1 s
    assert [s.t_ns - rig.mono_t0_ns for s, _ in got] == rec_offsets
    assert [s.gyro for s, _ in got] == [tuple(g) for g in rec.imu.gyro[:k].tolist()]
    assert [s.accel for s, _ in got] == [tuple(a) for a in rec.imu.accel[:k].tolist()]


def test_a_rig_without_an_imu_says_so():
    from robotd.hardware.sim import SimRig
    from robotd.sim.simulate import SimSpec

    rig = SimRig(SimSpec("straight-1m", width=64, height=48))
    assert rig.imu_samples is None
    with pytest.raises(ValueError, match="no IMU"):
        rig.imu()


# -- drivers from the config ----------------------------------------------------------------------------------
def replay_cfg(rec: Path, **imu) -> dict:
    return {"camera": {"driver": "replay", "recording": str(rec)}, "encoder": {"driver": "replay"},
            "illuminator": {"mock": True}, "imu": {"driver": "replay", **imu}}  # fmt: skip


def test_the_replay_driver_plays_the_recordings_imu_with_its_own_mount(imu_drive, short_drive):
    rec = recording.load(imu_drive)
    # The config's mount is not the recording's: the recording's wins, as its camera model does.
    cfg = parse(replay_cfg(imu_drive, mount={"roll_rad": 1.0}))
    with build_drivers(cfg) as d:
        assert isinstance(d.imu, ReplayImu) and d.imu_info == rec.imu.info
    assert d.imu.closed
    # --replay plays the recording's IMU whatever imu.driver says; a recording without one, none.
    cfg = parse({"encoder": {"driver": "none"}, "illuminator": {"mock": True}})
    with build_drivers(cfg, replay=imu_drive) as d:
        assert isinstance(d.imu, ReplayImu) and d.imu_info == rec.imu.info
    with build_drivers(cfg, replay=short_drive) as d:
        assert d.imu is None and d.imu_info is None
    # imu.driver: replay of a recording that has no imu.csv is the config's mistake, said in one line.
    with pytest.raises(ConfigError) as e:
        build_drivers(parse(replay_cfg(short_drive)))
    assert str(e.value).startswith("imu.driver:") and "has none" in str(e.value)


def test_the_replay_imu_beside_a_live_encoder_is_on_the_cameras_monotonic_clock(imu_drive):
    cfg = parse({**replay_cfg(imu_drive), "encoder": {"driver": "none"}})
    with build_drivers(cfg) as d:
        assert d.imu._monotonic and d.camera.monotonic
    with build_drivers(parse(replay_cfg(imu_drive))) as d:
        assert not d.imu._monotonic and not d.camera.monotonic


def test_the_sim_driver_is_the_simulated_drives_imu_at_the_configs_rate_and_mount():
    from robotd.hardware.sim import SimImu

    cfg = parse({"illuminator": {"mock": True}, "encoder": {"driver": "sim"},
                 "camera": {"driver": "sim", "fps": 30, "sim": {"scenario": "straight-1m", "all_effects": False}},
                 "imu": {"driver": "sim", "rate_hz": 100, "mount": {"yaw_rad": math.pi / 2}}})  # fmt: skip
    with build_drivers(cfg) as d:
        assert isinstance(d.imu, SimImu)
        assert d.imu_info.rate_hz == 100.0 and d.imu_info.yaw_rad == pytest.approx(math.pi / 2)
        assert d.imu.rig.spec.imu.rate_hz == 100.0
        s = d.imu.rig.imu_samples
        # The IMU is turned 90° about z: the forward acceleration shows on its -y axis.
        assert np.corrcoef(s.accel[:, 1], -d.imu.rig.drive.acceleration(s.t_s))[0, 1] > 0.9


def fake_i2c(monkeypatch, behaviour):
    made = []

    class I2cImu(ScriptedImu):
        def __init__(self, *args) -> None:
            made.append(args)
            behaviour()
            super().__init__()

    module = types.ModuleType("robotd.hardware.imu_i2c")
    module.I2cImu = I2cImu
    monkeypatch.setitem(sys.modules, "robotd.hardware.imu_i2c", module)
    return made


def test_the_i2c_driver_gets_the_configs_bus_address_rate_and_ranges(monkeypatch, short_drive):
    made = fake_i2c(monkeypatch, lambda: None)
    cfg = parse({"camera": {"driver": "replay", "recording": str(short_drive)}, "encoder": {"driver": "none"},
                 "illuminator": {"mock": True},
                 "imu": {"driver": "i2c", "bus": 3, "address": 0x6A, "rate_hz": 400, "gyro_range_dps": 1000,
                         "accel_range_g": 8, "mount": {"pitch_rad": 0.25}}})  # fmt: skip
    with build_drivers(cfg) as d:
        assert made == [(3, 0x6A, 400.0, 1000, 8)]
        assert d.imu_info == ImuInfo(400.0, 0.0, 0.25, 0.0)


@pytest.mark.parametrize("error, starts", [
    (OSError(121, "Remote I/O error"), "imu.driver: i2c cannot open an IMU on /dev/i2c-1 at 0x68-0x6B"),
    (DeviceUnavailable("imu.bus: /dev/i2c-1 does not exist; enable I²C"), "imu.bus: /dev/i2c-1 does not exist"),
])  # fmt: skip
def test_an_i2c_imu_that_cannot_open_is_one_line_naming_the_key_and_the_led_is_released(
    monkeypatch, short_drive, error, starts
):
    from gpiozero.pins.mock import MockFactory, MockPWMPin

    def fail() -> None:
        raise error

    fake_i2c(monkeypatch, fail)
    factory = MockFactory(pin_class=MockPWMPin)
    cfg = parse({"camera": {"driver": "replay", "recording": str(short_drive)}, "encoder": {"driver": "none"},
                 "imu": {"driver": "i2c"}})  # fmt: skip
    with pytest.raises(DeviceUnavailable) as e:
        build_drivers(cfg, pin_factory=factory)
    text = str(e.value)
    assert text.startswith(starts) and "\n" not in text and e.value.exit_code == 69
    pin = factory.pin(cfg.illuminator.pin)
    assert pin.state == 0.0 and pin.function == "input"  # the LED built before it was closed again (released)


def test_the_serial_imu_is_fed_by_the_serial_encoder(monkeypatch, short_drive):
    from robotd.hardware import imu as imu_module

    class FakeSerialImu(ScriptedImu):
        pass

    encoders = []

    class FakeSerialAce128:
        def __init__(self, port, *, baudrate, imu=None) -> None:
            encoders.append((port, baudrate, imu))
            self.closed = False

        def close(self) -> None:
            self.closed = True

    monkeypatch.setattr(imu_module, "SerialImu", FakeSerialImu, raising=False)
    monkeypatch.setattr(drivers_module, "SerialAce128", FakeSerialAce128)
    cfg = parse({"camera": {"driver": "replay", "recording": str(short_drive)}, "illuminator": {"mock": True},
                 "encoder": {"driver": "serial", "port": "loop://", "baudrate": 57600},
                 "imu": {"driver": "serial", "rate_hz": 100}})  # fmt: skip
    with build_drivers(cfg) as d:
        assert isinstance(d.imu, FakeSerialImu) and encoders == [("loop://", 57600, d.imu)]
        assert d.imu_info == ImuInfo(100.0)
    # Without the IMU the serial encoder is built as before, with no imu argument.
    cfg = parse({"camera": {"driver": "replay", "recording": str(short_drive)}, "illuminator": {"mock": True},
                 "encoder": {"driver": "serial", "port": "loop://"}})  # fmt: skip
    with build_drivers(cfg) as d:
        assert d.imu is None and encoders[-1] == ("loop://", 115200, None)


# -- health ---------------------------------------------------------------------------------------------------
class FakeEncoder:
    """Enough of an Encoder for the reporter: stats and a problem."""

    def __init__(self) -> None:
        from robotd.hardware.encoder import EncoderStats

        self.stats = EncoderStats()
        self.problem: str | None = None


def test_health_counts_imu_samples_and_errors_reports_the_bias_and_degrades_on_an_imu_problem():
    from gpiozero.pins.mock import MockFactory, MockPWMPin

    led = PwmIlluminator(18, band=(100, 140), max_duty=0.8, start_duty=0.5, frequency_hz=1000,
                         pin_factory=MockFactory(pin_class=MockPWMPin))  # fmt: skip
    counters = Counters()
    imu, enc = ScriptedImu(), FakeEncoder()
    report = HealthReporter(robot_id="r", config={}, counters=counters, window=LatencyWindow(), nominal_fps=0.0,
                            illuminator=led, encoder=enc, imu=imu)  # fmt: skip
    h = report.health()
    assert h.state == "ok" and h.imu_samples == 0 and h.imu_errors == 0 and h.gyro_bias_rps is None
    counters.imu_samples, counters.gyro_bias_rps = 1234, 0.0052361234567
    imu.stats.invalid = 7
    imu.problem = "bus /dev/i2c-1: no answer for 0.5 s; reopening it"
    h = report.health()
    assert (h.imu_samples, h.imu_errors, h.gyro_bias_rps) == (1234, 7, 0.0052361)
    assert h.state == "degraded" and h.reason == "imu: bus /dev/i2c-1: no answer for 0.5 s; reopening it"
    enc.problem = "serial port /dev/ttyACM0 is not open"  # the encoder's problem is told first
    assert report.health().reason.startswith("encoder:")
    enc.problem = imu.problem = None
    assert report.health().state == "ok"
    # Without an IMU the fields are there, zero and null.
    bare = HealthReporter(robot_id="r", config={}, counters=Counters(), window=LatencyWindow(), nominal_fps=0.0,
                          illuminator=led, encoder=None)  # fmt: skip
    sent = json.loads(bare.health().model_dump_json())
    assert (sent["imu_samples"], sent["imu_errors"], sent["gyro_bias_rps"]) == (0, 0, None)
    led.close()


def test_pose_source_takes_encoder_plus_gyro_and_keeps_the_old_three():
    from pydantic import ValidationError

    from robotd.messages import Pose

    base = dict(t_ns=1, seq=0, x_m=0, y_m=0, yaw_rad=0, vx_mps=0, yaw_rate_rps=0, cov=[0.0] * 9, quality=0.5)
    for source in ("flow", "fused", "encoder", "encoder+gyro"):
        assert Pose(**base, source=source).source == source
    with pytest.raises(ValidationError):
        Pose(**base, source="gyro")


# -- the recorder ---------------------------------------------------------------------------------------------
def test_the_recorder_writes_imu_csv_and_the_imu_section(tmp_path, tiny_recording):
    src = recording.load(tiny_recording)
    cam = src.camera
    info = ImuInfo(250.0, 0.01, -0.02, 1.5)
    samples = imu_samples(20, t0=900_000)
    with FrameRing(None, 4, cam.height, cam.width, create=True) as ring:
        rec = Recorder(tmp_path / "out", ring, cam, 120.0, encoder=src.encoder.info, duration_s=None,
                       metadata={"robot_id": "t"}, imu=info)  # fmt: skip
        for seq in range(4):
            ring.write(seq, src.frames[seq], int(src.t_ns[seq]), 0)
        rec.offer(0, [(1_000_000, 3)], samples[:5])
        rec.offer(9, [], samples[5:8])  # never in the ring: lost, its samples kept
        rec.offer(1, [], samples[8:12] + [samples[3]])  # a sample out of order is left out, and counted
        rec.offer(2, [(1_000_100, 4)], samples[12:])
        rec.stop()
        assert rec.wait(30)
    assert rec.error is None
    summary = rec.summary()
    assert summary["imu_samples"] == 20 and summary["imu_out_of_order"] == 1 and summary["frames_lost"] == 1
    out = recording.load(tmp_path / "out")
    assert out.imu is not None and out.imu.info == info and len(out) == 3
    assert out.imu.t_ns.tolist() == [s.t_ns for s in samples]
    assert out.imu.gyro.tolist() == [list(s.gyro) for s in samples]
    assert out.imu.accel.tolist() == [list(s.accel) for s in samples]
    # Without an IMU: no imu.csv, no section, no imu keys in the summary.
    with FrameRing(None, 4, cam.height, cam.width, create=True) as ring:
        ring.write(0, src.frames[0], int(src.t_ns[0]), 0)
        rec = Recorder(tmp_path / "plain", ring, cam, 120.0, encoder=None, duration_s=None, metadata={})
        rec.offer(0, [], samples[:3])
        rec.stop()
        assert rec.wait(30)
    assert recording.load(tmp_path / "plain").imu is None and "imu_samples" not in rec.summary()
    assert not (tmp_path / "plain" / "imu.csv").exists()


# -- the daemon, in this process ------------------------------------------------------------------------------
def test_the_sim_drivers_with_an_imu_drive_the_daemon_and_the_filter_gets_the_gyro():
    cfg = parse({"robot_id": "simimu", "illuminator": {"mock": True}, "control": {"socket": None},
                 "camera": {"driver": "sim", "fps": 60,
                            "sim": {"scenario": "straight-1m", "speed_scale": 3.0, "all_effects": False}},
                 "encoder": {"driver": "sim", "poll_hz": 200}, "imu": {"driver": "sim"},
                 "zenoh": loopback_config()})  # fmt: skip
    with build_drivers(cfg) as drivers:
        svc = Service(cfg, drivers=drivers)
        assert asyncio.run(svc.run()) == 0
    assert svc.exit_reason == "end of recording"
    assert svc.counters.frames_processed > 30
    n = len(drivers.imu.rig.imu_samples.t_s)
    assert 0 < svc.counters.imu_samples <= n and svc.counters.imu_samples == drivers.imu.stats.samples
    assert drivers.imu.closed
    last = svc.health.last
    assert last is not None and last.state == "stopped" and last.imu_samples == svc.counters.imu_samples
    # The worker was told the IMU's mount (the config's: level).
    assert svc._worker_spec().imu_rotation == tuple(np.eye(3).ravel().tolist())
    x, y, _ = svc.poses.last_pose
    assert abs(x - 1.0) < 0.05 and abs(y) < 0.05


def test_the_real_serial_imu_is_attached_to_the_real_serial_encoder(short_drive):
    from robotd.hardware.encoder import SerialAce128
    from robotd.hardware.imu import SerialImu

    cfg = parse({"camera": {"driver": "replay", "recording": str(short_drive)}, "illuminator": {"mock": True},
                 "encoder": {"driver": "serial", "port": "loop://"}, "imu": {"driver": "serial"}})  # fmt: skip
    with build_drivers(cfg) as d:
        assert isinstance(d.encoder, SerialAce128) and isinstance(d.imu, SerialImu)
        assert d.encoder.imu is d.imu
        assert d.imu.problem is not None  # the port is not open yet: no readings, said so


def test_imu_samples_waiting_for_a_frame_are_bounded_while_the_camera_is_down(short_drive):
    # A camera that stays down (unplugged ribbon: retried with back-off for as long as the daemon runs) hands no
    # frame over, while the IMU goes on at 200 Hz: the samples waiting for the next frame must not grow for as long
    # (about 290 bytes each, 200 MB an hour), nor that frame carry them all through the pipe.
    from robotd.daemon.worker import MAX_PENDING

    cfg = parse({**replay_cfg(short_drive), "imu": {"driver": "none"}, "control": {"socket": None}})
    with build_drivers(cfg) as drivers:
        svc = Service(cfg, drivers=drivers)
        n = MAX_PENDING + 1000
        for sample in imu_samples(n):
            svc._on_imu(sample)
        sent = []
        svc.worker.send_frame = lambda seq, wheel, imu: sent.append(list(imu)) or True
        svc._hand_over(0)
    assert svc.counters.imu_samples == n  # every reading is counted as received
    assert sent == [imu_samples(n)[-MAX_PENDING:]]  # the newest go with the frame, in order
