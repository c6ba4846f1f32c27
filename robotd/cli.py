"""The `robotd` command. Each sub-command imports only what it needs: `replay` never loads zenoh, gpiozero or
pyserial, and nothing heavy is imported before the command line has been checked."""

from __future__ import annotations

import argparse
import json
import sys
from collections.abc import Sequence
from pathlib import Path

from robotd.errors import EXIT_CANTCREAT, EXIT_OK, EXIT_USAGE, InputMissing, OutputError, RobotdError


def _progress(label: str):
    """A progress printer for long work: on stderr, only when a person is watching."""
    if not sys.stderr.isatty():
        return None

    def show(done: int, total: int) -> None:
        end = "\n" if done >= total else ""
        print(f"\r{label} {done}/{total}", end=end, file=sys.stderr, flush=True)

    return show


def _output(path: str | None) -> Path | None:
    """An output file that can be written, checked before any long work starts; OutputError (73) otherwise."""
    if path is None:
        return None
    out = Path(path)
    try:
        if out.is_dir():
            raise OutputError(f"cannot write {out}: it is a directory; name a file (in it, or elsewhere)")
        if not out.absolute().parent.is_dir():
            raise OutputError(f"cannot write {out}: directory {out.parent} does not exist")
        existed = out.exists()
        with open(out, "a", encoding="utf-8"):  # permissions alone do not tell (root, read-only mounts): try it
            pass
        if not existed:
            out.unlink()
    except OSError as e:  # e.g. a name too long, a read-only file system, no permission
        raise OutputError(f"cannot write {out}: {e.strerror or e}; choose a path you may write") from None
    return out


def _input(path: str) -> Path:
    """An input file that exists; InputMissing (66) otherwise."""
    p = Path(path)
    try:
        found = p.exists()
    except OSError:  # a name too long to exist
        found = False
    if not found:
        raise InputMissing(f"{p}: no such file")
    return p


# ---------------------------------------------------------------------------------------------------------------
def cmd_replay(args: argparse.Namespace) -> int:
    from robotd.offline.replay import replay

    params = fusion_params = None
    estimator = args.estimator
    online_scale = args.online_scale
    if args.config is not None:
        from robotd.config import load

        cfg = load(args.config)
        params = cfg.estimator.keyframe
        fusion_params = cfg.fusion_params()
        estimator = estimator or cfg.estimator.name
        online_scale = cfg.estimator.online_scale if online_scale is None else online_scale
    out = _output(args.out)
    summary = replay(Path(args.recording), out, estimator=estimator or "keyframe", params=params,
                     fusion=not args.no_fusion, online_scale=online_scale is not False, fusion_params=fusion_params,
                     use_imu=not args.no_imu, progress=_progress("frame"))  # fmt: skip
    print(json.dumps(summary))
    return EXIT_OK


def _floats(text: str, n: int, what: str) -> tuple[float, ...]:
    try:
        values = tuple(float(v) for v in text.split(":"))
    except ValueError:
        raise argparse.ArgumentTypeError(f"{what} must be {n} numbers separated by ':', not {text!r}") from None
    if len(values) != n:
        raise argparse.ArgumentTypeError(f"{what} must be {n} numbers separated by ':', not {text!r}")
    return values


def cmd_simulate(args: argparse.Namespace) -> int:
    from dataclasses import replace

    from robotd.sim.chassis import ChassisSpec
    from robotd.sim.floor import TEXTURES, Band
    from robotd.sim.imu import ImuSpec
    from robotd.sim.render import Effects
    from robotd.sim.simulate import TYPICAL_DISTORTION, SimSpec, Slip, simulate

    unknown = [t for t in args.texture.split(",") if t not in TEXTURES]
    if unknown:
        print(f"robotd simulate: unknown texture {unknown[0]!r}; choose from {', '.join(TEXTURES)}", file=sys.stderr)
        return EXIT_USAGE
    spec = SimSpec(
        scenario=args.scenario,
        width=args.width,
        height=args.height,
        fps=args.fps,
        textures=tuple(args.texture.split(",")),
        seed=args.seed,
        speed_scale=args.speed_scale,
        camera_height_m=args.camera_height,
        pitch_deg=args.pitch_deg,
        mount_yaw_deg=args.mount_yaw_deg,
        repetitive=args.repetitive,
        featureless=tuple(Band(*_floats(b, 2, "--featureless")) for b in args.featureless),
        slips=tuple(Slip(*_floats(s, 3, "--slip")) for s in args.slip),
        encoder=not args.no_encoder,
    )
    if args.rough:
        spec = spec.with_rough_effects()
    elif args.all_effects:
        spec = spec.with_all_effects()
    if (args.imu or args.imu_latency_ms is not None) and spec.imu is None:
        spec = replace(spec, imu=ImuSpec())
    if args.imu_latency_ms is not None:
        spec = replace(spec, imu=replace(spec.imu, latency_s=args.imu_latency_ms * 1e-3))
    if args.encoder_latency_ms is not None:
        spec = replace(spec, encoder_latency_s=args.encoder_latency_ms * 1e-3)
    if args.bounce and spec.chassis is None:
        spec = replace(spec, chassis=ChassisSpec())
    fx = spec.effects
    spec = replace(
        spec,
        distortion=TYPICAL_DISTORTION if args.distortion else spec.distortion,
        effects=Effects(
            noise_sigma=args.noise if args.noise is not None else fx.noise_sigma,
            exposure_s=args.exposure_s if args.exposure_s is not None else fx.exposure_s,
            vignetting=args.vignetting if args.vignetting is not None else fx.vignetting,
            gain_jitter=args.gain_jitter if args.gain_jitter is not None else fx.gain_jitter,
            readout_s=args.readout_s if args.readout_s is not None else fx.readout_s,
        ),
        drop_rate=args.drop_rate if args.drop_rate is not None else spec.drop_rate,
        jitter_s=args.jitter_us * 1e-6 if args.jitter_us is not None else spec.jitter_s,
    )
    out = Path(args.out)
    if out.exists() and any(out.iterdir()) and not args.force:
        print(f"robotd simulate: {out} exists and is not empty; choose another directory or pass --force",
              file=sys.stderr)  # fmt: skip
        return EXIT_CANTCREAT
    summary = simulate(out, spec, progress=_progress("rendering frame"))
    print(json.dumps({"recording": str(out), "scenario": spec.scenario, **summary}))
    return EXIT_OK


def cmd_run(args: argparse.Namespace) -> int:
    from robotd.config import load

    cfg = load(args.config)
    rec = None
    if args.replay is not None:
        from robotd import recording

        rec = recording.load(args.replay)  # a bad recording is reported before anything starts
    from robotd.daemon.service import run

    return run(cfg, rec)


def cmd_check_config(args: argparse.Namespace) -> int:
    import yaml

    from robotd.config import load
    from robotd.zenoh_config import from_section

    cfg = load(args.config)
    from_section(cfg.zenoh, args.config)  # zenoh's own checks, as run makes them, without opening a session
    print(yaml.safe_dump(cfg.model_dump(mode="json"), sort_keys=False), end="")
    return EXIT_OK


def cmd_calibrate(args: argparse.Namespace) -> int:
    from robotd.offline.calibrate import CalibrationRejected, calibrate, check_config_to_write, write_results

    if args.distance is not None and args.encoder:
        print("robotd calibrate: give at most one of --distance M and --encoder", file=sys.stderr)
        return EXIT_USAGE
    if args.distance is not None and not args.distance > 0:
        print(f"robotd calibrate: --distance must be the drive's length in metres, not {args.distance}",
              file=sys.stderr)  # fmt: skip
        return EXIT_USAGE
    if args.distance is None and not args.encoder and not args.imu:
        print("robotd calibrate: give --distance M or --encoder (the mount, the wheel), --imu (the gyro), or both",
              file=sys.stderr)  # fmt: skip
        return EXIT_USAGE
    write = Path(args.write) if args.write else None
    if write is not None:
        check_config_to_write(write)  # before the calibration, not after it
    result = calibrate(Path(args.recording), distance_m=args.distance, distance_std_m=args.distance_std,
                       use_encoder=args.encoder, imu=args.imu, against=write)  # fmt: skip
    check = result["check"]
    refused = None
    if write is not None:
        try:
            result["written"] = write_results(write, result, force=args.force)
            result["written_to"] = str(write)
        except CalibrationRejected as e:
            result["written"], refused = [], e
    print(json.dumps(result))
    if refused is not None:
        raise refused
    if not check["passed"]:
        print(f"robotd calibrate: the result fails its check: {'; '.join(check['reasons'])}"
              + (" (written anyway: --force)" if result.get("written") else ""), file=sys.stderr)  # fmt: skip
    return EXIT_OK


def cmd_record(args: argparse.Namespace) -> int:
    from robotd.laptop.record_client import record, show_progress

    socket_path = args.socket
    if socket_path is None:
        from robotd.config import ControlSection, load

        socket_path = (load(args.config).control if args.config else ControlSection()).socket
        if socket_path is None:
            print(f"robotd record: {args.config} turns the control socket off (control.socket: null)", file=sys.stderr)
            return EXIT_USAGE
    summary = record(Path(args.out), args.duration, Path(socket_path), progress=show_progress)
    if sys.stderr.isatty():
        print(file=sys.stderr)
    print(json.dumps(summary))
    return EXIT_OK


def cmd_plot(args: argparse.Namespace) -> int:
    from robotd.laptop.plot import plot
    from robotd.tum import read_tum

    paths = [_input(e) for e in args.est]
    truth_path = _input(args.truth) if args.truth else None
    out = _output(args.out or str(paths[0].with_suffix(".png")))
    tracks = {p.stem: read_tum(p) for p in paths}
    truth = read_tum(truth_path) if truth_path else None
    title = ", ".join(p.name for p in paths) + (" against truth" if truth else "")
    plot(out, tracks, truth, title=title)
    print(out)
    return EXIT_OK


def cmd_listen(args: argparse.Namespace) -> int:
    from robotd.laptop.listen import listen

    summary = listen(robot=args.robot, connect=args.connect, zenoh_file=Path(args.zenoh) if args.zenoh else None,
                     tum=_output(args.tum), csv_path=_output(args.csv), duration_s=args.duration,
                     plot_path=_output(args.plot), image_path=_output(args.image))  # fmt: skip
    print(json.dumps(summary))
    return EXIT_OK


def cmd_export_mcap(args: argparse.Namespace) -> int:
    from robotd.laptop.export_mcap import export

    out = _output(args.out)
    summary = export(Path(args.recording), out, _input(args.est) if args.est else None, fusion=not args.no_fusion,
                     progress=_progress("frame"))  # fmt: skip
    print(json.dumps(summary))
    return EXIT_OK


def cmd_foxglove(args: argparse.Namespace) -> int:
    from robotd.laptop.foxglove import serve

    summary = serve(robot=args.robot, connect=args.connect, zenoh_file=Path(args.zenoh) if args.zenoh else None,
                    host=args.host, port=args.port, duration_s=args.duration)  # fmt: skip
    print(json.dumps(summary))
    return EXIT_OK


def cmd_calibrate_camera(args: argparse.Namespace) -> int:
    from robotd.offline.calibrate_camera import main as calibrate_camera

    return calibrate_camera(args)


def cmd_doctor(args: argparse.Namespace) -> int:
    from robotd.offline.doctor import main as doctor

    return doctor(args)


def cmd_bench(args: argparse.Namespace) -> int:
    from robotd.bench.estimators import main as bench_main

    return bench_main(args)


# ---------------------------------------------------------------------------------------------------------------
def build_parser() -> argparse.ArgumentParser:
    from robotd.sim.trajectory import SCENARIOS  # pure Python, no image libraries

    p = argparse.ArgumentParser(prog="robotd", description="Optical-flow odometry for a ground robot.")
    from robotd.estimator.params import ESTIMATORS
    from robotd.logs import LEVELS

    p.add_argument("--log-level", choices=LEVELS, default="info", help="what reaches stderr (the journal)")
    sub = p.add_subparsers(dest="command", required=True, metavar="COMMAND")

    r = sub.add_parser("replay", help="run the estimator over a recording and write its trajectory (TUM)")
    r.add_argument("recording", metavar="REC", help="a robotd-recording/1 directory")
    r.add_argument("--out", required=True, metavar="EST.tum", help="where to write the estimated trajectory")
    r.add_argument("--config", metavar="CFG", help="config.yaml whose estimator section to use")
    r.add_argument("--no-fusion", action="store_true", help="flow alone, without the wheel encoder")
    r.add_argument("--no-imu", action="store_true", help="without the recording's IMU (imu.csv), as before it had one")
    r.add_argument("--online-scale", action=argparse.BooleanOptionalAction, default=None,
                   help="correct the flow's scale by the wheel once significant (default: the config's "
                   "estimator.online_scale, true)")  # fmt: skip
    r.add_argument("--estimator", choices=ESTIMATORS, default=None,
                   help="keyframe (default), ksigma (the ARES paper's method) or baseline (plain OpenCV)")  # fmt: skip
    r.set_defaults(func=cmd_replay)

    s = sub.add_parser("simulate", help="render a simulated drive as a recording with truth.tum")
    s.add_argument("out", metavar="OUT", help="directory to write the recording into")
    s.add_argument("--scenario", required=True, choices=sorted(SCENARIOS))
    s.add_argument("--width", type=int, default=320)
    s.add_argument("--height", type=int, default=240)
    s.add_argument("--fps", type=float, default=120.0)
    s.add_argument("--texture", default="gravel", help="floor photograph(s), comma-separated (skimage.data)")
    s.add_argument("--seed", type=int, default=0)
    s.add_argument("--speed-scale", type=float, default=1.0, help="scale every speed of the scenario")
    s.add_argument("--camera-height", type=float, default=0.20, metavar="M")
    s.add_argument("--pitch-deg", type=float, default=0.0, help="camera tilted forward (≤ 25° is realistic)")
    s.add_argument("--mount-yaw-deg", type=float, default=0.0)
    s.add_argument("--all-effects", action="store_true", help="every effect on at realistic levels")
    s.add_argument("--distortion", action="store_true", help="a typical wide-lens barrel distortion")
    s.add_argument("--noise", type=float, metavar="SIGMA", help="sensor read noise in grey levels")
    s.add_argument("--exposure-s", type=float, help="exposure time, for motion blur")
    s.add_argument("--vignetting", type=float, metavar="0..1", help="vignetting and LED hot spot strength")
    s.add_argument("--gain-jitter", type=float, metavar="REL", help="std of frame-to-frame gain changes")
    s.add_argument("--readout-s", type=float, help="rolling-shutter readout time, top to bottom row")
    s.add_argument("--drop-rate", type=float, metavar="P", help="probability that a frame is dropped")
    s.add_argument("--jitter-us", type=float, help="std of timestamp jitter in microseconds")
    s.add_argument("--repetitive", action="store_true", help="one tile repeated: a tiled floor")
    s.add_argument("--featureless", action="append", default=[], metavar="X0:X1",
                   help="plain floor between world x0 and x1 metres (repeatable)")  # fmt: skip
    s.add_argument("--slip", action="append", default=[], metavar="S0:S1:EXTRA",
                   help="the wheel turns EXTRA m more than the floor between distances S0 and S1")  # fmt: skip
    s.add_argument("--no-encoder", action="store_true", help="write no encoder.csv")
    s.add_argument("--imu", action="store_true", help="write imu.csv: a 200 Hz MEMS gyro and accelerometer")
    s.add_argument("--imu-latency-ms", type=float, metavar="MS",
                   help="IMU samples stamped this long after the motion (implies --imu; MPU-6050: ~5)")  # fmt: skip
    s.add_argument("--encoder-latency-ms", type=float, metavar="MS",
                   help="encoder samples stamped this long after the wheel was read (a serial line)")  # fmt: skip
    s.add_argument("--bounce", action="store_true",
                   help="chassis motion: height, pitch and roll from acceleration and an uneven floor")  # fmt: skip
    s.add_argument("--rough", action="store_true", help="--all-effects plus --imu and --bounce")
    s.add_argument("--force", action="store_true", help="write into a non-empty OUT")
    s.set_defaults(func=cmd_simulate)

    # --log-level after the sub-command too (`robotd run --log-level debug`); SUPPRESS keeps the top-level one.
    logging_opts = argparse.ArgumentParser(add_help=False)
    logging_opts.add_argument("--log-level", choices=LEVELS, default=argparse.SUPPRESS,
                              help="what reaches stderr (the journal)")  # fmt: skip
    d = sub.add_parser("run", parents=[logging_opts],
                       help="the daemon: camera, encoder, LED, flow worker, Zenoh publishing")  # fmt: skip
    d.add_argument("--config", required=True, metavar="FILE", help="config.yaml")
    d.add_argument("--replay", metavar="REC", help="play a recording in real time instead of the camera and encoder")
    d.set_defaults(func=cmd_run)

    c = sub.add_parser("check-config", help="validate a config file and print the effective configuration")
    c.add_argument("config", metavar="FILE")
    c.set_defaults(func=cmd_check_config)

    k = sub.add_parser("calibrate", help="camera height and mount yaw, the wheel's diameter (a straight drive), "
                       "the gyro's bias and scale (standstills and turns)")  # fmt: skip
    k.add_argument("recording", metavar="REC", help="a recording of a straight drive (or, for --imu, of turns)")
    k.add_argument("--distance", type=float, metavar="M", help="the drive's true length in metres: the mount, "
                   "and the wheel's diameter when the recording has encoder.csv")  # fmt: skip
    k.add_argument("--distance-std", type=float, default=0.002, metavar="M",
                   help="how accurately --distance is known (default 0.002 m)")  # fmt: skip
    k.add_argument("--encoder", action="store_true", help="take the length from the wheel encoder (the mount, and "
                   "with any encoder.csv the encoder's stamp latency from the drive's start and stop)")  # fmt: skip
    k.add_argument("--imu", action="store_true", help="the gyro's bias from standstills, its scale and stamp "
                   "latency from turns against the flow (the recording's imu.csv)")  # fmt: skip
    k.add_argument("--write", metavar="CONFIG", help="write the results into this config, keeping comments; "
                   "refused (exit 65) if they fail their check")  # fmt: skip
    k.add_argument("--force", action="store_true", help="with --write: write results that fail their check")
    k.set_defaults(func=cmd_calibrate)

    cc = sub.add_parser("calibrate-camera", help="camera intrinsics and distortion from views of a ChArUco board")
    cc.add_argument("source", metavar="SOURCE", nargs="?",
                    help="a robotd recording of the board moved under the camera, or a folder of images")  # fmt: skip
    cc.add_argument("--board", metavar="SPEC", help="the board as charuco:COLSxROWS:SQUARE:MARKER:DICT[:legacy] "
                    "(default: charuco:16x12:12mm:8mm:DICT_4X4_100, the one --make-board draws)")  # fmt: skip
    cc.add_argument("--write", metavar="CONFIG", help="put the result into this config's camera.calibration, "
                    "keeping its comments; at its camera.width × height")  # fmt: skip
    cc.add_argument("--config", metavar="CONFIG", help="without --write: report at this config's output size "
                    "and against its calibration")  # fmt: skip
    cc.add_argument("--size", metavar="WxH", help="the daemon's output size to report at (default: the config's, "
                    "else the views' own); intrinsics are scaled, same aspect ratio only")  # fmt: skip
    cc.add_argument("--k3", action="store_true", help="fit the sixth-order radial term k3 too (default: k1 k2 p1 "
                    "p2, which extrapolate more safely into image corners the board did not reach)")  # fmt: skip
    cc.add_argument("--force", action="store_true", help="--write even a doubtful calibration")
    cc.add_argument("--make-board", metavar="OUT.png|OUT.pdf", help="write a printable board (A4, 600 dpi) and exit")
    cc.set_defaults(func=cmd_calibrate_camera)

    rc = sub.add_parser("record", help="on the robot: have the running daemon record camera, encoder and IMU into OUT")
    rc.add_argument("out", metavar="OUT", help="a new directory (robotd-recording/1) the daemon may write")
    rc.add_argument("--duration", type=float, metavar="S", help="seconds of frames; default: until Ctrl-C")
    rc.add_argument("--socket", metavar="PATH", help="the daemon's control socket (default: from --config, "
                    "else /run/robotd/control.sock)")  # fmt: skip
    rc.add_argument("--config", metavar="FILE", help="the daemon's config.yaml, for control.socket")
    rc.set_defaults(func=cmd_record)

    li = sub.add_parser("listen", help="live view of one robot or a fleet over Zenoh; TUM/CSV/plot as it goes")
    li.add_argument("--connect", action="append", default=[], metavar="ENDPOINT",
                    help="a zenoh endpoint such as tcp/192.168.1.20:7447 (repeatable); default: discovery")  # fmt: skip
    li.add_argument("--robot", default="*", metavar="ID", help="robot_id to follow (default: all, '*')")
    li.add_argument("--tum", metavar="FILE", help="write poses as TUM, flushed as they come (one file per robot "
                    "when --robot is a wildcard: FILE's name with .<id> before the suffix)")  # fmt: skip
    li.add_argument("--csv", metavar="FILE", help="write every pose, all robots, as CSV")
    li.add_argument("--duration", type=float, metavar="S", help="stop after S seconds (default: Ctrl-C)")
    li.add_argument("--plot", metavar="PNG", help="refresh this trajectory picture every 2 s while listening")
    li.add_argument("--zenoh", metavar="FILE", help="zenoh's own JSON5 config (TLS, access control); "
                    "--connect endpoints are added to it")  # fmt: skip
    li.add_argument("--image", metavar="FILE.jpg", help="keep the latest camera preview (robotd/<id>/image) in "
                    "FILE.jpg, replaced as each comes; one file per robot as for --tum")  # fmt: skip
    li.set_defaults(func=cmd_listen)

    fg = sub.add_parser("foxglove", help="on the laptop: a Foxglove WebSocket server showing robots live")
    fg.add_argument("--connect", action="append", default=[], metavar="ENDPOINT",
                    help="a zenoh endpoint such as tcp/192.168.1.20:7447 (repeatable); default: discovery")  # fmt: skip
    fg.add_argument("--robot", default="*", metavar="ID", help="robot_id to show (default: all, '*')")
    fg.add_argument("--host", default="127.0.0.1", help="address to serve on (0.0.0.0: every interface)")
    fg.add_argument("--port", type=int, default=8765, help="port to serve on; Foxglove connects to ws://HOST:PORT")
    fg.add_argument("--zenoh", metavar="FILE", help="zenoh's own JSON5 config; --connect endpoints are added to it")
    fg.add_argument("--duration", type=float, metavar="S", help="stop after S seconds (default: Ctrl-C)")
    fg.set_defaults(func=cmd_foxglove)

    pl = sub.add_parser("plot", help="picture of a trajectory (against truth): floor path, error, yaw")
    pl.add_argument("est", metavar="EST.tum", nargs="+", help="the estimated trajectory (more: drawn together)")
    pl.add_argument("--truth", metavar="TRUTH.tum", help="ground truth to compare with (e.g. a recording's truth.tum)")
    pl.add_argument("-o", "--out", metavar="OUT.png", help="default: EST with .png")
    pl.set_defaults(func=cmd_plot)

    x = sub.add_parser("export-mcap", help="a recording (and its trajectory) as an MCAP file Foxglove opens")
    x.add_argument("recording", metavar="REC", help="a robotd-recording/1 directory")
    x.add_argument("--est", metavar="EST.tum", help="poses to show (default: run the estimator here)")
    x.add_argument("-o", "--out", required=True, metavar="OUT.mcap")
    x.add_argument("--no-fusion", action="store_true", help="without --est: flow alone, without the wheel")
    x.set_defaults(func=cmd_export_mcap)

    b = sub.add_parser("bench", help="speed and accuracy of the estimators on simulated drives")
    b.add_argument("--quick", action="store_true", help="fewer, shorter drives (a smoke run)")
    b.add_argument("--workdir", default=None, help="keep the simulated recordings here (default: a temp dir)")
    b.add_argument("--markdown", action="store_true", help="print the table as Markdown")
    b.add_argument("--table4", action="store_true", help="repeat the ARES paper's Table 4 (1, 3, 5 m drives)")
    b.add_argument("--fusion", action="store_true", help="fused against flow alone, slips, dropouts, consistency")
    b.add_argument("--set", dest="drive_set", choices=("heldout", "fresh"), default="heldout",
                   help="with --fusion: the held-out drives (default), or FRESH, the second held-out set")  # fmt: skip
    b.add_argument("--imu-latency-ms", metavar="LO:HI", help="with --fusion: the IMU's stamps moved later by a "
                   "latency drawn per drive in LO..HI ms (a negative LO: --imu-latency-ms=-2:10)")  # fmt: skip
    b.add_argument("--encoder-latency-ms", metavar="LO:HI", help="with --fusion: the encoder's stamps moved later "
                   "by a latency drawn per drive in LO..HI ms (a serial microcontroller's line; a negative LO: "
                   "--encoder-latency-ms=-2:10)")  # fmt: skip
    b.add_argument("--daemon", action="store_true", help="the daemon on real-time replays: drops, latency, CPU, memory")
    b.add_argument("--slow-subscriber", type=float, metavar="MS", help="with --daemon: add a subscriber that "
                   "takes MS per pose (the 320x240 drive only)")  # fmt: skip
    b.add_argument("--soak", type=float, metavar="MIN", help="the daemon for MIN minutes of looped replay at 120 fps: "
                   "memory growth, drops, latency minute by minute")  # fmt: skip
    b.add_argument("--ros2", action="store_true", help="with --daemon: also with ROS 2 publishing on, and compare")
    b.add_argument("--reps", type=int, default=30, help="drives per length for --table4 (the paper made 30)")
    b.set_defaults(func=cmd_bench)

    dr = sub.add_parser("doctor", help="on the robot: check every configured device, one line each, before enabling")
    dr.add_argument("--config", default="/etc/robotd/config.yaml", metavar="FILE",
                    help="the daemon's config (default: /etc/robotd/config.yaml)")  # fmt: skip
    dr.add_argument("--seconds", type=float, default=3.0, metavar="S", help="how long to watch each device")
    dr.set_defaults(func=cmd_doctor)
    return p


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
    try:
        args = parser.parse_args(argv)
    except SystemExit as e:  # argparse has printed its message
        return EXIT_USAGE if e.code not in (0, None) else EXIT_OK
    from robotd import logs

    logs.setup(args.log_level)
    try:
        return args.func(args)
    except RobotdError as e:
        print(f"robotd {args.command}: {e}", file=sys.stderr)
        return e.exit_code
    except argparse.ArgumentTypeError as e:
        print(f"robotd {args.command}: {e}", file=sys.stderr)
        return EXIT_USAGE
    except KeyboardInterrupt:
        print(f"robotd {args.command}: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
