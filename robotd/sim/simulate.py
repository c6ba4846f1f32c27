"""`robotd simulate`: a drive over a photographic floor, written as a robotd-recording/1 plus truth.tum.

Optional, off by default (so that every existing drive renders the same frames): an IMU written as imu.csv
(`imu=ImuSpec()`, see sim/imu.py) and chassis motion, a bouncing, pitching and rolling body over an uneven floor
that moves the rendered camera and that the IMU feels (`chassis=ChassisSpec()`, see sim/chassis.py).
`with_rough_effects()` turns on both on top of `with_all_effects()`. The IMU and the chassis draw from their own
seeded streams, so turning them on changes none of the other random draws (drops, jitter, image noise).

Also opt-in, and left out of `with_rough_effects()` so that `--rough` drives stay as they were: a wheel whose true
diameter is a fraction of a per cent off the 58 mm the recording states (`wheel_scale`, as a real robot's tyre is),
an encoder wheel off the centre line (`wheel_y_m`: a rear wheel, which rolls less on the inside of a turn), and a
recording whose calibration claims a camera height other than the true one (`recorded_camera_height_m`). None
draws a random number, so each changes only the encoder positions or the calibration written.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np

from robotd.estimator.camera_model import CameraModel, Intrinsics, Mount
from robotd.estimator.wheel import ROBOT_WHEEL
from robotd.recording import RecordingWriter
from robotd.sim.chassis import ChassisMotion, ChassisSpec
from robotd.sim.floor import Band, Floor
from robotd.sim.imu import ImuSpec, sample_imu
from robotd.sim.render import Effects, Lens, Placement, Renderer
from robotd.sim.trajectory import Drive, make_drive
from robotd.tum import write_tum

HFOV_DEG = 53.5  # OV5647 with the 3.6 mm lens
TYPICAL_DISTORTION = (-0.28, 0.10, 0.0005, -0.0003, 0.0)  # a cheap wide lens: ~10 % barrel in the corners
SIM_ENCODER = ROBOT_WHEEL


@dataclass(frozen=True)
class Slip:
    """The wheel turns `extra_m` more than the floor moves while the robot covers s0_m … s1_m."""

    s0_m: float
    s1_m: float
    extra_m: float


@dataclass(frozen=True)
class SimSpec:
    scenario: str = "straight-1m"
    width: int = 320
    height: int = 240
    fps: float = 120.0
    textures: tuple[str, ...] = ("gravel",)
    seed: int = 0
    speed_scale: float = 1.0
    camera_height_m: float = 0.20
    mount_x_m: float = 0.12
    mount_y_m: float = 0.0
    pitch_deg: float = 0.0
    mount_yaw_deg: float = 0.0
    distortion: tuple[float, float, float, float, float] = (0.0, 0.0, 0.0, 0.0, 0.0)
    effects: Effects = field(default_factory=Effects)
    drop_rate: float = 0.0
    jitter_s: float = 0.0
    repetitive: bool = False
    featureless: tuple[Band, ...] = ()
    slips: tuple[Slip, ...] = ()
    encoder: bool = True
    encoder_rate_hz: float = 500.0
    # How long after the wheel was read its sample is stamped (a serial microcontroller's line, stamped on
    # arrival); no random number drawn, so 0 renders as before.
    encoder_latency_s: float = 0.0
    imu: ImuSpec | None = None
    chassis: ChassisSpec | None = None
    # The true wheel's diameter over the recorded one (encoder.wheel_diameter_m, 58 mm): 1.002 rolls 0.2 % more
    # floor a turn than the recording says, so the encoder reads 0.2 % short.
    wheel_scale: float = 1.0
    # The encoder wheel's offset from the centre line, m, left positive (a rear wheel: ± half the track, 0.07 m):
    # on a turn it rolls (1 - κ y) times the rear-axle centre's distance. 0: on the centre line, as before.
    wheel_y_m: float = 0.0
    # The camera height the recording's calibration claims; None: the true one, camera_height_m.
    recorded_camera_height_m: float | None = None

    def with_all_effects(self) -> SimSpec:
        """Every effect on, at realistic levels."""
        return replace(
            self,
            distortion=TYPICAL_DISTORTION,
            pitch_deg=self.pitch_deg or 15.0,
            effects=Effects(noise_sigma=2.0, exposure_s=0.002, vignetting=0.5, gain_jitter=0.02, readout_s=0.005),
            drop_rate=self.drop_rate or 0.02,
            jitter_s=self.jitter_s or 50e-6,
        )

    def with_rough_effects(self) -> SimSpec:
        """with_all_effects() plus what a real chassis adds: the IMU and the chassis' bounce over an uneven floor."""
        return replace(self.with_all_effects(), imu=self.imu or ImuSpec(), chassis=self.chassis or ChassisSpec())

    def chassis_motion(self, drive: Drive) -> ChassisMotion | None:
        if self.chassis is None:
            return None
        return ChassisMotion(self.chassis, drive, mount_x_m=self.mount_x_m, mount_y_m=self.mount_y_m,
                             seed=_substream(self.seed, 3))  # fmt: skip

    def lens(self) -> Lens:
        f = (self.width / 2.0) / math.tan(math.radians(HFOV_DEG) / 2.0)
        return Lens(self.width, self.height, f, f, (self.width - 1) / 2.0, (self.height - 1) / 2.0, self.distortion)

    def placement(self) -> Placement:
        return Placement(
            self.mount_x_m,
            self.mount_y_m,
            self.camera_height_m,
            math.radians(self.pitch_deg),
            math.radians(self.mount_yaw_deg),
        )

    def camera_model(self) -> CameraModel:
        """The calibration written into the recording: what a perfect calibration would give, except for the
        camera height when `recorded_camera_height_m` says otherwise."""
        lens, p = self.lens(), self.placement()
        height = p.height_m if self.recorded_camera_height_m is None else self.recorded_camera_height_m
        return CameraModel(
            width=self.width,
            height=self.height,
            intrinsics=Intrinsics(lens.fx, lens.fy, lens.cx, lens.cy),
            mount=Mount(p.x_m, p.y_m, height, p.pitch_rad, p.yaw_rad),
            distortion=lens.distortion,
            readout_s=self.effects.readout_s,
        )


def _substream(seed: int, which: int) -> int:
    """A seed for one effect's own random stream, independent of the main one."""
    return int(np.random.SeedSequence([seed, which]).generate_state(1)[0])


def wheel_distance(drive: Drive, t: np.ndarray, slips: tuple[Slip, ...], wheel_y_m: float = 0.0) -> np.ndarray:
    """What the encoder wheel has rolled: the rear-axle distance plus any slip; a wheel `wheel_y_m` left of the
    centre line rolls ds - y dψ (= (1 - κ y) ds) a step, forwards and backwards alike."""
    s = drive.distance(t)
    if wheel_y_m != 0.0:
        s = s - wheel_y_m * (np.interp(t, drive.t_s, drive.yaw) - drive.yaw[0])
    travelled = np.interp(t, drive.t_s, np.concatenate([[0.0], np.cumsum(np.abs(np.diff(drive.s)))]))
    for slip in slips:
        span = max(slip.s1_m - slip.s0_m, 1e-9)
        s = s + slip.extra_m * np.clip((travelled - slip.s0_m) / span, 0.0, 1.0)
    return s


def encoder_positions(drive: Drive, t: np.ndarray, spec: SimSpec, phase: float = 0.0) -> np.ndarray:
    """The absolute positions the rear-wheel encoder reads at times t (phase: its angle at the start, turns)."""
    info = SIM_ENCODER
    diameter = info.wheel_diameter_m if spec.wheel_scale == 1.0 else info.wheel_diameter_m * spec.wheel_scale
    turns = wheel_distance(drive, t, spec.slips, spec.wheel_y_m) / (math.pi * diameter)
    cpr = info.counts_per_rev
    return np.floor(turns * cpr + phase * cpr).astype(np.int64) % cpr


def build(spec: SimSpec, motion: ChassisMotion | None = None) -> tuple[Drive, Renderer]:
    """The drive and the renderer of a simulation, as the recorder and the live sim drivers both use them."""
    drive = make_drive(spec.scenario, speed_scale=spec.speed_scale)
    lens = spec.lens()
    floor = Floor(
        spec.textures,
        repetitive=spec.repetitive,
        featureless=spec.featureless,
        pixel_m=spec.camera_height_m / lens.fx,
        seed=spec.seed,
    )
    if motion is None:
        motion = spec.chassis_motion(drive)
    chassis = motion.camera_attitude if motion is not None else None
    pivot = spec.chassis.pivot_height_m if spec.chassis is not None else 0.0
    renderer = Renderer(
        lens, spec.placement(), floor, drive, spec.effects, seed=spec.seed + 1, chassis=chassis, pivot_z_m=pivot
    )
    return drive, renderer


def simulate(out: Path, spec: SimSpec, progress: Callable[[int, int], None] | None = None) -> dict:
    """Renders the drive into a recording at `out`; returns a summary."""
    rng = np.random.default_rng(spec.seed)
    drive = make_drive(spec.scenario, speed_scale=spec.speed_scale)
    motion = spec.chassis_motion(drive)
    drive, renderer = build(spec, motion)

    period = 1.0 / spec.fps
    n = int(drive.duration_s / period)
    true_t = np.arange(n) * period
    keep = rng.random(n) >= spec.drop_rate
    keep[0] = True
    true_t = true_t[keep]
    t0_ns = 1_000_000_000  # recordings start at 1 s on the monotonic clock, like a freshly booted Pi
    stamp_ns = t0_ns + np.round((true_t + rng.normal(0.0, spec.jitter_s, len(true_t))) * 1e9).astype(np.int64)
    stamp_ns = np.maximum.accumulate(stamp_ns + np.arange(len(stamp_ns)))  # strictly increasing, as the format needs

    info = SIM_ENCODER if spec.encoder else None
    meta = {
        "simulation": {
            "scenario": spec.scenario,
            "textures": list(spec.textures),
            "seed": spec.seed,
            "dropped_frames": int((~keep).sum()),
            "effects": {k: float(v) for k, v in vars(spec.effects).items()},
            "jitter_s": spec.jitter_s,
            "slips": [vars(s) for s in spec.slips],
            "featureless": [vars(b) for b in spec.featureless],
            "repetitive": spec.repetitive,
        }
    }
    imu = None
    if spec.imu is not None:
        imu = sample_imu(drive, spec.imu, motion, seed=_substream(spec.seed, 2))
        meta["simulation"]["imu"] = {
            **{k: list(v) if isinstance(v, tuple) else v for k, v in vars(spec.imu).items()},
            "gyro_bias_rps": imu.gyro_bias.tolist(),
            "gyro_scale": imu.gyro_scale.tolist(),
            "accel_bias_mps2": imu.accel_bias.tolist(),
        }
    if spec.chassis is not None:
        meta["simulation"]["chassis"] = dict(vars(spec.chassis))
    if spec.wheel_scale != 1.0:
        meta["simulation"]["wheel_scale"] = spec.wheel_scale
    if spec.wheel_y_m != 0.0:
        meta["simulation"]["wheel_y_m"] = spec.wheel_y_m
    if spec.recorded_camera_height_m is not None:
        meta["simulation"]["true_camera_height_m"] = spec.camera_height_m
    if spec.encoder_latency_s != 0.0:
        meta["simulation"]["encoder_latency_s"] = spec.encoder_latency_s
    camera = spec.camera_model()
    imu_info = spec.imu.info() if spec.imu is not None else None
    with RecordingWriter(out, camera, spec.fps, encoder=info, imu=imu_info, metadata=meta) as rec:
        for i, (t, ts) in enumerate(zip(true_t, stamp_ns, strict=True)):
            rec.add_frame(renderer.render(float(t)), int(ts))
            if progress is not None and (i % 200 == 0 or i == len(true_t) - 1):
                progress(i + 1, len(true_t))
        if info is not None:
            te = np.arange(0.0, drive.duration_s, 1.0 / spec.encoder_rate_hz)
            te = te + rng.uniform(0.0, 20e-6, len(te))
            pos = encoder_positions(drive, te, spec, phase=rng.uniform(0.0, 1.0))
            te_ns = t0_ns + np.round((te + spec.encoder_latency_s) * 1e9).astype(np.int64)
            for t, p in zip(te_ns, pos, strict=True):
                rec.add_encoder(int(t), int(p))
        if imu is not None:
            ti_ns = t0_ns + np.round(imu.stamp_s * 1e9).astype(np.int64)
            k = np.arange(len(ti_ns))
            ti_ns = np.maximum.accumulate(ti_ns - k) + k  # strictly increasing; unchanged where it already is
            for t, g, a in zip(ti_ns.tolist(), imu.gyro.tolist(), imu.accel.tolist(), strict=True):
                rec.add_imu(t, g, a)
    x, y, yaw = drive.pose(true_t)
    write_tum(out / "truth.tum", stamp_ns, np.column_stack([x, y]), yaw)
    return {
        "frames": len(true_t),
        "dropped": int((~keep).sum()),
        "duration_s": round(drive.duration_s, 3),
        "path_m": round(drive.path_length(), 4),
    }
