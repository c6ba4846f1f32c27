"""The drive catalogue of issue 12: named simulated drives that the fusion is tuned on and judged on.

Three disjoint sets. **TUNING** is what the filter may be tuned on: look at it as often as you like. **HELD_OUT**
uses other seeds AND other floors and is never used for tuning: render it, run it for the figures that are
reported (`robotd bench --fusion`), and change nothing because of what it shows. **FRESH** (below) likewise
(`robotd bench --fusion --set fresh`).

- TUNING floors: gravel, grass, chelsea, coins, astronaut (the floors the flow estimator was tuned on, and the
  ones docs/research/fusion-findings.md looked at); seeds 1200-1299.
- HELD_OUT floors: brick, moon, coffee, rocket, camera, hubble_deep_field; seeds 2200-2299.
- FRESH, a second held-out set made on 2026-12-17 once HELD_OUT had been run after too many changes to be blind:
  seeds 3200-3299, two floors no run had seen (immunohistochemistry, page), each drive on at least one of them
  with one of HELD_OUT's; each drive's camera pitch drawn from its seed (0, 10, 15 or 20°, the robot's own mount
  being 0) in place of the 15° below, and on the kinds with chassis motion its levels too (every amplitude,
  frequency, gain and the suspension's frequency, ±30 % of the issue's), so that it is not the simulator the filter
  was tuned on. The Monte-Carlo repeats draw their own, so its pooled figures mix conditions. Its height3 drives
  claim 0.194 m. Run blind once before any change of the session that made it, and once at its end.

Every drive has every effect on (`SimSpec.with_all_effects()`: noise σ 2, 2 ms exposure, vignetting, 2 % gain
jitter, ~10 % barrel distortion, 15° pitch, 5 ms rolling shutter, 2 % dropped frames, 50 µs timestamp jitter),
the IMU (`ImuSpec()`: 200 Hz, gyro bias 0.1-0.5 °/s, 0.005 °/s/√Hz, ±0.5 % scale, accelerometer bias and noise;
its mount turned on some drives, as recorded), a wheel 0.1-0.2 % larger or smaller than the 58 mm the
recording states (`SimSpec.wheel_scale`, drawn from the seed), and the encoder on a rear wheel, half the track
(7 cm) left or right of the centre line, so that it rolls less or more than the base in a turn (`SimSpec.wheel_y_m`,
drawn from the seed; the recording does not say which). 320×240. The kinds:

- `clean`: the 3 m S-curve at 0.25 m/s.
- `bounce`: the 1 m square at 0.25 m/s with chassis motion (`ChassisSpec()`: camera height ±2 mm at 1.3 Hz,
  pitch 1° per m/s² plus 0.2° at 2.1 Hz, roll 0.3° at 1.7 Hz plus 0.5° per m/s² sideways, an uneven floor of
  0.5 mm rms; the issue's levels).
- `fast`: the S-curve at 1 m/s cruise (speed scale 4, 2 m/s² ramps), 3 ms exposure.
- `long`: `patrol-17m`, three laps of a 1.5 m square, 17.05 m, 2 % of frames dropped (as on every drive).
- `height3`: the 1 m square at 0.5 m/s; the recording claims a camera height 3 % off the true 0.20 m
  (0.194 m in TUNING, 0.206 m in HELD_OUT).
- `blank-slip`: there-and-back (2.5 m and back): a 0.6 m featureless stretch crossed twice, and a wheel slip
  (10-12 cm) on seen floor.
- `blank-sbend`: the S-curve whose steering reverses (at s = 1.5 m) while the camera sees a 0.6 m blank stretch.
- `circle`: the ARES paper's 0.4 m circle (one lap and a little, 2.56 m at 0.2 m/s) with chassis motion: a turn
  of one sign and constant curvature, where the wheel's scale and its offset from the centre line cannot be told
  apart (added after the first held-out runs, for the scale estimator's weakness on the demo's circle).
- `fast-bounce`: `fast` with the chassis motion of `bounce`: at 1 m/s the S-curve's 1.7 m/s² sideways and 2 m/s²
  forward accelerations roll the body 0.8° and pitch it 2°, which tilts the camera's view of the floor (added
  with `circle`: a probe drive of this kind showed the flow's heading 2.8 % off in fast turns).

Each at 58.9 fps (the stock camera stack's rate) and 120 fps: `<kind>_59` and `<kind>_120`. Each set also holds
Monte-Carlo repeats of two kinds, `fast_<fps>_mc<k>` and `bounce_<fps>_mc<k>` (k = 1..4: other seeds, the
same floors), for consistency figures pooled over runs. The flow sees the floor throughout on every kind but the
two `blank-*` ones (`CatalogueDrive.floor_seen`).

Rendering (`python -m robotd.bench.drives render tuning|heldout|fresh [--root /work/drives]`) skips drives already
rendered with the same spec, renders into `<name>.partial` and renames, and writes `READY_<SET>` under the root,
a line per drive, once the set's main drives are there (the Monte-Carlo ones are appended as they finish).
Each drive's catalogue.json holds its spec, frame count and render time. Measured on 2026-12-16 on the shared
2-core development machine (load 2-8 from other work), two drives at once: the TUNING set (30 drives, 39 317
frames, 2.9 GB) in 16 min, HELD_OUT (30 drives, 39 273 frames) in 10 min; a single drive 7-320 s, the longest
the 120 fps 17 m patrol (8 350 frames). So every kind is rendered at both rates, the long patrol included.
"""

from __future__ import annotations

import argparse
import dataclasses
import hashlib
import json
import os
import shutil
import sys
import time
from collections.abc import Iterator
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np

from robotd.sim.chassis import ChassisSpec
from robotd.sim.floor import TEXTURES, Band
from robotd.sim.imu import ImuSpec
from robotd.sim.simulate import SimSpec, Slip, simulate

DEFAULT_ROOT = Path("/work/drives")
SETS = ("tuning", "heldout", "fresh")
KINDS = ("clean", "bounce", "fast", "long", "height3", "blank-slip", "blank-sbend", "circle", "fast-bounce")
FPS = {"59": 58.9, "120": 120.0}
MONTE_CARLO_KINDS = ("fast", "bounce")
MONTE_CARLO_RUNS = 4

TUNING_TEXTURES = ("gravel", "grass", "chelsea", "coins", "astronaut")
HELD_OUT_TEXTURES = ("brick", "moon", "coffee", "rocket", "camera", "hubble_deep_field")
FRESH_ONLY_TEXTURES = ("immunohistochemistry", "page")  # floors no run of the estimator saw before FRESH's

# Per set: the seed base, the floors of each kind, the IMU mounts used (alternating by kind), the camera height
# the height3 recording claims, where blank-slip's blank stretch and slip are, and blank-sbend's blank stretch.
_SETS = {
    "tuning": {
        "seed": 1200,
        "textures": {
            "clean": ("gravel", "chelsea"),
            "bounce": ("coins", "grass"),
            "fast": ("chelsea", "astronaut"),
            "long": ("astronaut", "gravel"),
            "height3": ("grass", "coins"),
            "blank-slip": ("gravel", "coins"),
            "blank-sbend": ("grass", "astronaut"),
            "circle": ("chelsea", "gravel"),
            "fast-bounce": ("grass", "coins"),
        },
        "imu_mounts": ((0.0, 0.0, 0.0), (0.0, 0.0, 90.0)),
        "recorded_height_m": 0.194,
        "blank_slip": (Band(1.0, 1.6), Slip(1.8, 2.2, 0.12)),
        # The camera's view centre is at x = 1.50 m when the steering reverses: the band is centred on it.
        "sbend_band": Band(1.2, 1.8),
    },
    "heldout": {
        "seed": 2200,
        "textures": {
            "clean": ("brick", "coffee"),
            "bounce": ("hubble_deep_field", "moon"),
            "fast": ("camera", "rocket"),
            "long": ("coffee", "moon"),
            "height3": ("rocket", "brick"),
            "blank-slip": ("moon", "camera"),
            "blank-sbend": ("camera", "coffee"),
            "circle": ("coffee", "hubble_deep_field"),
            "fast-bounce": ("rocket", "moon"),
        },
        "imu_mounts": ((0.0, 0.0, 0.0), (180.0, 0.0, -90.0)),
        "recorded_height_m": 0.206,
        "blank_slip": (Band(1.1, 1.7), Slip(2.0, 2.35, 0.10)),
        # The steering reverses 5 cm past the band's centre.
        "sbend_band": Band(1.15, 1.75),
    },
    "fresh": {
        "seed": 3200,
        "textures": {
            "clean": ("immunohistochemistry", "page"),
            "bounce": ("page", "brick"),
            "fast": ("immunohistochemistry", "moon"),
            "long": ("page", "camera"),
            "height3": ("coffee", "immunohistochemistry"),
            "blank-slip": ("rocket", "page"),
            "blank-sbend": ("hubble_deep_field", "immunohistochemistry"),
            "circle": ("brick", "page"),
            "fast-bounce": ("immunohistochemistry", "coffee"),
        },
        "imu_mounts": ((0.0, 0.0, 180.0), (180.0, 0.0, 90.0)),
        "recorded_height_m": 0.194,
        "blank_slip": (Band(0.9, 1.5), Slip(1.9, 2.3, 0.11)),
        # The steering reverses 5 cm before the band's centre.
        "sbend_band": Band(1.25, 1.85),
        # Each drive's chassis levels and camera pitch drawn from its seed (_varied), not the levels.
        "varied": True,
    },
}
TRUE_HEIGHT_M = 0.20


@dataclass(frozen=True)
class CatalogueDrive:
    name: str  # e.g. "clean_59", "fast_120_mc2"
    kind: str
    set: str  # "tuning" | "heldout" | "fresh"
    spec: SimSpec
    mc: int = 0  # 0: the kind's main drive; 1..: a Monte-Carlo repeat (another seed, the same floors)

    @property
    def floor_seen(self) -> bool:
        """The flow sees the floor throughout (no featureless stretch): fused must not lose to flow here."""
        return not self.spec.featureless

    @property
    def worst_target_pct(self) -> float:
        """Issue 12's target for the fused worst error along the drive, % of path (the S-bend with the gyro)."""
        return 0.5 if self.kind == "blank-sbend" else 0.3

    def fingerprint(self) -> str:
        """Changes whenever the drive's spec does: a render with another fingerprint is stale. Fields at their
        default are left out, so a new simulator option that is off by default (and so renders the same frames)
        does not make every render stale."""
        return hashlib.sha256(repr(_canonical(self.spec)).encode()).hexdigest()[:16]


def _canonical(value):
    """A dataclass as a sorted tuple of its (name, value) pairs that differ from the field's default, recursively."""
    if dataclasses.is_dataclass(value) and not isinstance(value, type):
        out = []
        for f in dataclasses.fields(value):
            v = getattr(value, f.name)
            if f.default is not dataclasses.MISSING:
                default = f.default
            elif f.default_factory is not dataclasses.MISSING:
                default = f.default_factory()
            else:
                default = dataclasses.MISSING
            if default is dataclasses.MISSING or v != default:
                out.append((f.name, _canonical(v)))
        return (type(value).__name__, tuple(out))
    if isinstance(value, (tuple, list)):
        return tuple(_canonical(v) for v in value)
    return value


def _wheel_scale(seed: int) -> float:
    """The true wheel's diameter over the recorded 58 mm: 0.1-0.2 % off, either way, drawn from the seed."""
    rng = np.random.default_rng([seed, 12])
    return round(1.0 + float(rng.choice([-1.0, 1.0])) * float(rng.uniform(0.001, 0.002)), 5)


def _wheel_y(seed: int) -> float:
    """The encoder's wheel: a rear wheel, left or right (half the track off the centre line), drawn from the seed."""
    rng = np.random.default_rng([seed, 13])
    return round(float(rng.choice([-1.0, 1.0])) * ChassisSpec().track_m / 2, 4)


# FRESH's draws: each chassis level (amplitude, frequency, per-acceleration gain, suspension) a factor within
# ±VARY of the issue's, and the camera's pitch one of these (the robot's own mount looks straight down).
VARY = 0.3
FRESH_PITCHES_DEG = (0.0, 10.0, 15.0, 20.0)
_VARIED_CHASSIS = ("height_amp_m", "height_hz", "pitch_per_accel_deg", "pitch_amp_deg", "pitch_hz", "roll_amp_deg",
                   "roll_hz", "roll_per_accel_deg", "suspension_hz", "floor_bump_rms_m")  # fmt: skip


def _varied(spec: SimSpec, seed: int) -> SimSpec:
    """spec with its chassis levels and camera pitch drawn from the seed (FRESH): a simulator whose habits are not
    exactly the ones the filter was tuned on."""
    rng = np.random.default_rng([seed, 14])
    pitch = float(rng.choice(FRESH_PITCHES_DEG))
    factors = rng.uniform(1.0 - VARY, 1.0 + VARY, len(_VARIED_CHASSIS))
    chassis = spec.chassis
    if chassis is not None:
        chassis = replace(chassis, **{n: round(getattr(chassis, n) * float(f), 6)
                                      for n, f in zip(_VARIED_CHASSIS, factors, strict=True)})  # fmt: skip
    return replace(spec, pitch_deg=pitch, chassis=chassis)


def _spec(set_name: str, kind: str, fps: float, seed: int) -> SimSpec:
    cfg = _SETS[set_name]
    textures = cfg["textures"][kind]
    k = KINDS.index(kind)
    base = {
        "clean": SimSpec("s-curve"),
        "bounce": SimSpec("square", chassis=ChassisSpec()),
        "fast": SimSpec("s-curve", speed_scale=4.0),
        "long": SimSpec("patrol-17m"),
        "height3": SimSpec("square", speed_scale=2.0, recorded_camera_height_m=cfg["recorded_height_m"]),
        "blank-slip": SimSpec("there-and-back", featureless=(cfg["blank_slip"][0],), slips=(cfg["blank_slip"][1],)),
        "blank-sbend": SimSpec("s-curve", featureless=(cfg["sbend_band"],)),
        "circle": SimSpec("circle", chassis=ChassisSpec()),
        "fast-bounce": SimSpec("s-curve", speed_scale=4.0, chassis=ChassisSpec()),
    }[kind]
    spec = replace(base, fps=fps, textures=textures, seed=seed, camera_height_m=TRUE_HEIGHT_M).with_all_effects()
    if kind in ("fast", "fast-bounce"):
        spec = replace(spec, effects=replace(spec.effects, exposure_s=0.003))
    imu = ImuSpec(mount_deg=cfg["imu_mounts"][k % 2])
    spec = replace(spec, imu=imu, wheel_scale=_wheel_scale(seed), wheel_y_m=_wheel_y(seed))
    return _varied(spec, seed) if cfg.get("varied") else spec


def catalogue(set_name: str) -> list[CatalogueDrive]:
    """The set's drives: the main ones (kind order, 58.9 then 120 fps), then the Monte-Carlo repeats."""
    if set_name not in _SETS:
        raise ValueError(f"unknown set {set_name!r}; choose from {', '.join(SETS)}")
    seed0 = _SETS[set_name]["seed"]
    drives = []
    for k, kind in enumerate(KINDS):
        for j, (label, fps) in enumerate(FPS.items()):
            seed = seed0 + 2 * k + j
            drives.append(CatalogueDrive(f"{kind}_{label}", kind, set_name, _spec(set_name, kind, fps, seed)))
    for k, kind in enumerate(MONTE_CARLO_KINDS):
        for j, (label, fps) in enumerate(FPS.items()):
            for r in range(1, MONTE_CARLO_RUNS + 1):
                seed = seed0 + 50 + 10 * k + 2 * r + j
                spec = _spec(set_name, kind, fps, seed)
                drives.append(CatalogueDrive(f"{kind}_{label}_mc{r}", kind, set_name, spec, mc=r))
    return drives


TUNING = catalogue("tuning")
HELD_OUT = catalogue("heldout")
FRESH = catalogue("fresh")


def _check_disjoint() -> None:
    tun, held, fresh = set(TUNING_TEXTURES), set(HELD_OUT_TEXTURES), set(FRESH_ONLY_TEXTURES)
    assert not tun & held and not (tun | held) & fresh and tun | held | fresh == set(TEXTURES)
    assert all(set(d.spec.textures) <= tun for d in TUNING) and all(set(d.spec.textures) <= held for d in HELD_OUT)
    assert all(set(d.spec.textures) <= held | fresh and set(d.spec.textures) & fresh for d in FRESH)
    seeds = [{d.spec.seed for d in s} for s in (TUNING, HELD_OUT, FRESH)]
    assert not seeds[0] & seeds[1] and not (seeds[0] | seeds[1]) & seeds[2]


_check_disjoint()


def by_name(set_name: str, name: str) -> CatalogueDrive:
    for d in catalogue(set_name):
        if d.name == name:
            return d
    raise KeyError(f"no drive {name!r} in {set_name}")


def rendered(drive: CatalogueDrive, root: Path) -> bool:
    """The drive is rendered under root with its current spec."""
    out = root / drive.name
    try:
        info = json.loads((out / "catalogue.json").read_text())
    except (OSError, ValueError):
        return False
    return info.get("fingerprint") == drive.fingerprint() and (out / "truth.tum").exists()


def render_one(drive: CatalogueDrive, root: Path) -> dict:
    """Renders one drive into root/<name> (via <name>.partial); skips it when it is there already."""
    out = root / drive.name
    if rendered(drive, root):
        info = json.loads((out / "catalogue.json").read_text())
        info["skipped"] = True
        return info
    partial = root / f"{drive.name}.partial"
    shutil.rmtree(partial, ignore_errors=True)
    t0 = time.perf_counter()
    summary = simulate(partial, drive.spec)
    took = time.perf_counter() - t0
    info = {
        "name": drive.name,
        "set": drive.set,
        "kind": drive.kind,
        "mc": drive.mc,
        "fingerprint": drive.fingerprint(),
        "scenario": drive.spec.scenario,
        "fps": drive.spec.fps,
        "textures": list(drive.spec.textures),
        "seed": drive.spec.seed,
        "wheel_scale": drive.spec.wheel_scale,
        "floor_seen": drive.floor_seen,
        "worst_target_pct": drive.worst_target_pct,
        **summary,
        "render_s": round(took, 1),
        "rendered_on": time.strftime("%Y-%m-%d %H:%M"),
        "spec": repr(drive.spec),
    }
    (partial / "catalogue.json").write_text(json.dumps(info, indent=1) + "\n")
    if out.exists():
        shutil.rmtree(out)
    os.replace(partial, out)
    return info


def _ready_line(root: Path, info: dict) -> str:
    return (
        f"{root / info['name']}  kind={info['kind']} fps={info['fps']} frames={info['frames']} "
        f"path_m={info['path_m']} seed={info['seed']} textures={','.join(info['textures'])}\n"
    )


def render_into(drives: list[CatalogueDrive], where: Path, jobs: int = 2) -> Iterator[dict]:
    """Renders drives into where/<name>, at most `jobs` (≤ 2) at once, skipping those already there; yields each
    drive's catalogue.json content, in order, as it is done."""
    where.mkdir(parents=True, exist_ok=True)
    todo = [d for d in drives if not rendered(d, where)]
    with ProcessPoolExecutor(max(1, min(2, jobs, len(todo) or 1))) as pool:
        futures = {d.name: pool.submit(render_one, d, where) for d in todo}
        for d in drives:
            info = futures[d.name].result() if d.name in futures else render_one(d, where)
            what = "kept" if info.get("skipped") else f"rendered in {info['render_s']} s"
            print(f"{where.name}/{info['name']}: {info['frames']} frames, {what}", file=sys.stderr, flush=True)
            yield info


def render(set_name: str, root: Path | None = None, jobs: int = 2) -> list[dict]:
    """Renders a set into root/<set> (DEFAULT_ROOT by default), the main drives first; writes root/READY_<SET>,
    a line per drive, once they are all there, and appends the Monte-Carlo ones after them."""
    root = DEFAULT_ROOT if root is None else root
    where = root / set_name
    drives = catalogue(set_name)
    ready_file = root / f"READY_{set_name.upper()}"
    results = []
    for mc in (False, True):
        group = [d for d in drives if bool(d.mc) == mc]
        done = list(render_into(group, where, jobs))
        results += done
        with open(ready_file, "a" if mc else "w", encoding="utf-8") as f:
            f.writelines(_ready_line(where, r) for r in done)
    return results


def resolve(arg: str, root: Path | None = None) -> list[Path]:
    """A set name (tuning, heldout, fresh) as its rendered drives' directories under root, or a recording directory."""
    root = DEFAULT_ROOT if root is None else root
    if arg in SETS:
        return [root / arg / d.name for d in catalogue(arg) if (root / arg / d.name / "truth.tum").exists()]
    return [Path(arg)]


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m robotd.bench.drives", description=__doc__.split("\n\n")[0])
    sub = ap.add_subparsers(dest="cmd", required=True)
    r = sub.add_parser("render", help="render a set (skipping drives already rendered)")
    r.add_argument("set", choices=SETS)
    r.add_argument("--root", type=Path, default=DEFAULT_ROOT)
    r.add_argument("--jobs", type=int, default=2, help="drives rendered at once (at most 2)")
    ls = sub.add_parser("list", help="the set's drives and their specs")
    ls.add_argument("set", choices=SETS)
    args = ap.parse_args(argv)
    if args.cmd == "render":
        render(args.set, args.root, args.jobs)
        return 0
    for d in catalogue(args.set):
        s = d.spec
        print(f"{d.name:18} {s.scenario:15} fps={s.fps:5} seed={s.seed} textures={','.join(s.textures)} "
              f"wheel={s.wheel_scale} floor_seen={d.floor_seen}")  # fmt: skip
    return 0


if __name__ == "__main__":
    sys.exit(main())
