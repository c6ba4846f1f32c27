"""`robotd bench --daemon`: the whole daemon on a real-time replay, measured from outside.

A drive is simulated, `robotd run --replay` plays it in real time with a Zenoh subscriber on loopback, and
/proc is sampled twice a second for the CPU time and resident memory of the daemon and its flow worker.
Dropped frames and the daemon's own latency (frame read → pose published) come from its health messages, one
1 s window each; the poses' lag at the subscriber is timed here.

With ros2=True (`bench --daemon --ros2`) the first drive runs three times: ROS 2 publishing off, on (the bench
subscribes to every ROS key, so that the daemon serialises and sends them all), and on with a subscriber to the
camera preview at its highest rate; the rows say what ROS 2 adds to the daemon's latency and CPU and whether the
preview costs the capture any frame.

Beside the daemon runs a control: a jitter probe, a process of the daemon's scheduling class that sleeps 1 ms
on CLOCK_MONOTONIC again and again and notes how late each wake-up is. A shared or loaded machine wakes its
processes late; what the probe suffers in the same seconds is the machine's share of the daemon's latency.
"""

from __future__ import annotations

import contextlib
import inspect
import itertools
import json
import os
import signal
import struct
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np
import yaml

from robotd.loopback import free_port, loopback_config, open_session
from robotd.messages import Health
from robotd.sim.simulate import SimSpec, simulate

CLK_TCK = os.sysconf("SC_CLK_TCK")
PAGE = os.sysconf("SC_PAGE_SIZE")
WINDOW_S = 1.0  # the daemon's health period, set in the bench's config: each health message is one window
LATE_MS = 5.0  # a wake-up or a window's p99 later than this counts as a hiccup


def _probe(out: str) -> None:
    """The jitter probe's process (standard library only; its source is run with `python -c`).

    Sleeps 1 ms on CLOCK_MONOTONIC (time.sleep is clock_nanosleep there) until SIGTERM, then writes its start
    time and, per wake-up, the milliseconds since the start and the overshoot in nanoseconds to `out`.
    """
    import array
    import signal
    import struct
    import time

    stop = []
    signal.signal(signal.SIGTERM, lambda *_: stop.append(True))
    t_ms, late_ns = array.array("i"), array.array("i")
    mono = time.monotonic_ns
    t0 = mono()
    while not stop:
        a = mono()
        time.sleep(0.001)
        b = mono()
        t_ms.append((b - t0) // 1_000_000)
        late_ns.append(min(b - a - 1_000_000, 2**31 - 1))
    with open(out, "wb") as f:
        f.write(struct.pack("=qq", t0, len(t_ms)))
        t_ms.tofile(f)
        late_ns.tofile(f)


def _read_probe(path: Path) -> tuple[np.ndarray, np.ndarray]:
    """The probe's wake-ups: CLOCK_MONOTONIC ns (to the millisecond) and overshoot in ns."""
    raw = path.read_bytes()
    t0, n = struct.unpack_from("=qq", raw)
    t_ms = np.frombuffer(raw, "=i4", n, 16).astype(np.int64)
    late = np.frombuffer(raw, "=i4", n, 16 + 4 * n).astype(np.int64)
    return t0 + t_ms * 1_000_000, late


def _start_probe(out: Path) -> subprocess.Popen:
    src = inspect.getsource(_probe) + "\nimport sys\n_probe(sys.argv[1])\n"
    return subprocess.Popen([sys.executable, "-c", src, str(out)])


def _match_scheduling(src_pid: int, dst_pid: int) -> str:
    """Gives `dst_pid` the scheduling policy, priority, nice value and CPUs of `src_pid`; says which they are."""
    policy, param = os.sched_getscheduler(src_pid), os.sched_getparam(src_pid)
    nice, cpus = os.getpriority(os.PRIO_PROCESS, src_pid), os.sched_getaffinity(src_pid)
    with contextlib.suppress(OSError):  # both are the bench's children and so alike already, unless this fails
        if (os.sched_getscheduler(dst_pid), os.sched_getparam(dst_pid)) != (policy, param):
            os.sched_setscheduler(dst_pid, policy, param)
        if os.getpriority(os.PRIO_PROCESS, dst_pid) != nice:
            os.setpriority(os.PRIO_PROCESS, dst_pid, nice)
        if os.sched_getaffinity(dst_pid) != cpus:
            os.sched_setaffinity(dst_pid, cpus)
    names = {os.SCHED_OTHER: "other", os.SCHED_FIFO: "fifo", os.SCHED_RR: "rr", os.SCHED_BATCH: "batch",
             os.SCHED_IDLE: "idle"}  # fmt: skip
    prio = f" {param.sched_priority}" if policy in (os.SCHED_FIFO, os.SCHED_RR) else ""
    return f"{names.get(policy, policy)}{prio} nice {nice} cpus {','.join(map(str, sorted(cpus)))}"


def spread(values) -> dict:
    """The distribution of per-window figures: median, p90 and the worst, and how many windows."""
    v = np.asarray(values, dtype=float)
    if v.size == 0:
        return {"median": None, "p90": None, "max": None, "windows": 0}
    return {"median": round(float(np.percentile(v, 50)), 3), "p90": round(float(np.percentile(v, 90)), 3),
            "max": round(float(v.max()), 3), "windows": int(v.size)}  # fmt: skip


def jitter_stats(t_ns, late_ns, t_from: int | None = None, t_to: int | None = None,
                 window_s: float = WINDOW_S) -> dict:  # fmt: skip
    """The probe's overshoots between `t_from` and `t_to` (CLOCK_MONOTONIC ns; default: all of them).

    Over the whole span: p50, p99 and the worst overshoot, how many exceed LATE_MS and that count per 30 s.
    Per whole `window_s` window from `t_from`: the overshoot's p99, as its median, p90 and worst window.
    """
    t, late = np.asarray(t_ns, dtype=np.int64), np.asarray(late_ns, dtype=np.int64)
    t_from = int(t[0]) if t_from is None else t_from
    t_to = int(t[-1]) if t_to is None else t_to
    keep = (t >= t_from) & (t <= t_to)
    t, ms = t[keep], late[keep] / 1e6
    duration = (t_to - t_from) / 1e9
    if ms.size == 0:
        return {"samples": 0, "duration_s": round(duration, 1)}
    window_ns = round(window_s * 1e9)
    whole = int((t_to - t_from) // window_ns)
    idx = (t - t_from) // window_ns
    bounds = np.searchsorted(idx, np.arange(whole + 1))  # t is in time order, so idx is sorted
    p99s = [np.percentile(ms[a:b], 99) for a, b in itertools.pairwise(bounds) if b > a]
    over = int((ms > LATE_MS).sum())
    return {
        "samples": int(ms.size),
        "duration_s": round(duration, 1),
        "p50_ms": round(float(np.percentile(ms, 50)), 3),
        "p99_ms": round(float(np.percentile(ms, 99)), 3),
        "max_ms": round(float(ms.max()), 3),
        f"over_{LATE_MS:g}ms": over,
        f"over_{LATE_MS:g}ms_per_30s": round(over * 30 / duration, 1) if duration > 0 else None,
        "window_p99_ms": spread(p99s),
    }


def coincident(window_ends_ns, window_p99_ms, t_ns, late_ns, window_s: float = WINDOW_S) -> dict:
    """The daemon's windows whose p99 exceeds LATE_MS, and how many of them the probe overshot LATE_MS in too.

    A health message at `end` covers the frames published in (end - window_s, end].
    """
    t, late = np.asarray(t_ns, dtype=np.int64), np.asarray(late_ns, dtype=np.int64)
    slow = [int(e) for e, p in zip(window_ends_ns, window_p99_ms, strict=True) if p > LATE_MS]
    window_ns = round(window_s * 1e9)
    both = 0
    for end in slow:
        a, b = np.searchsorted(t, end - window_ns, side="right"), np.searchsorted(t, end, side="right")
        both += bool(b > a and late[a:b].max() > LATE_MS * 1e6)
    return {f"windows_over_{LATE_MS:g}ms": len(slow), "of_which_probe_over_too": both}


def pose_lag(recv_ns, capture_ns) -> dict:
    """How much later than the run's fastest pose each pose reached the subscriber, counted from its capture.

    Replayed frames carry the recording's clock, so the constant offset to CLOCK_MONOTONIC is unknown: it is
    taken from the fastest pose, and what is left is each pose's lag beyond that one (p50, p99, worst).
    """
    d = np.asarray(recv_ns, dtype=np.int64) - np.asarray(capture_ns, dtype=np.int64)
    if d.size == 0:
        return {}
    ms = (d - d.min()) / 1e6
    return {"p50_ms": round(float(np.percentile(ms, 50)), 3), "p99_ms": round(float(np.percentile(ms, 99)), 3),
            "max_ms": round(float(ms.max()), 3), "poses": int(ms.size)}  # fmt: skip


def _tree(pid: int) -> list[int]:
    pids, out = [pid], []
    while pids:
        p = pids.pop()
        out.append(p)
        try:
            with open(f"/proc/{p}/task/{p}/children") as f:
                pids.extend(int(c) for c in f.read().split())
        except OSError:
            pass
    return out


def cpu_rss(pids: list[int]) -> tuple[float, int]:
    """CPU seconds (user + system) and resident bytes of the processes, from /proc; a process gone counts 0."""
    cpu, rss = 0.0, 0
    for p in pids:
        try:
            with open(f"/proc/{p}/stat") as f:
                fields = f.read().rsplit(")", 1)[1].split()
            cpu += (int(fields[11]) + int(fields[12])) / CLK_TCK
            with open(f"/proc/{p}/statm") as f:
                rss += int(f.read().split()[1]) * PAGE
        except OSError:
            pass
    return cpu, rss


def _stop(proc: subprocess.Popen) -> None:
    if proc.poll() is None:
        proc.send_signal(signal.SIGTERM)
        try:
            proc.wait(10)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()


def measure(rec: Path, workdir: Path, loops: int = 1, slow_subscriber_ms: float = 0.0, *, ros2: bool = False,
            preview_hz: float | None = None) -> dict:  # fmt: skip
    """One real-time run of the daemon on rec. ros2: with ROS 2 publishing on and a subscriber to every ROS key;
    preview_hz: with a subscriber to the camera preview at that rate (none otherwise)."""
    # The subscribers listen and the daemon connects to them: the link is up before the daemon's first frame.
    ports = [free_port()] + ([free_port()] if slow_subscriber_ms > 0 else [])
    cfg = workdir / "bench.yaml"
    extra: dict = {"ros2": {"enabled": True}} if ros2 else {}
    if preview_hz is not None:
        extra["preview"] = {"hz": preview_hz}
    cfg.write_text(yaml.safe_dump({"robot_id": "bench", "encoder": {"driver": "replay"},
                                   "camera": {"replay_loops": loops}, "zenoh": loopback_config(connect=ports),
                                   "control": {"socket": None}, "health": {"period_s": WINDOW_S},
                                   **extra}))  # fmt: skip
    health: list[Health] = []
    poses_recv, poses_t = [], []  # when each pose reached the subscriber (CLOCK_MONOTONIC) and its capture time
    odom_recv: list[int] = []  # when each /odom sample did
    ros_samples = [0]
    previews = [0]
    done = threading.Event()

    def on_ros(sample) -> None:
        ros_samples[0] += 1
        if "/nav_msgs::msg::dds_::Odometry_/" in str(sample.key_expr):
            odom_recv.append(time.monotonic_ns())

    def on_preview(sample) -> None:
        previews[0] += 1

    def on_sample(sample) -> None:
        if str(sample.key_expr).endswith("/pose"):
            recv = time.monotonic_ns()
            poses_t.append(json.loads(sample.payload.to_bytes())["t_ns"])
            poses_recv.append(recv)
            return
        h = Health.model_validate(json.loads(sample.payload.to_bytes()))
        health.append(h)
        if h.state == "stopped":
            done.set()

    slow_seen = [0]

    def slow(sample) -> None:  # a subscriber that cannot keep up: each pose takes it this long
        time.sleep(slow_subscriber_ms / 1000.0)
        slow_seen[0] += 1

    probe_out = workdir / f"jitter-probe-{os.getpid()}.bin"
    with contextlib.ExitStack() as stack:
        session = stack.enter_context(open_session(loopback_config(listen=ports[0])))
        # Pose and health by name: a robotd/bench/** subscriber would ask for the camera preview as well.
        for name in ("pose", "health"):
            session.declare_subscriber(f"robotd/bench/{name}", on_sample)
        if ros2:
            session.declare_subscriber("0/**", on_ros)
        if preview_hz is not None:
            session.declare_subscriber("robotd/bench/image", on_preview)
        if slow_subscriber_ms > 0:
            # Its own session, which the daemon connects to as well: its back-pressure is on its own link.
            slow_session = stack.enter_context(open_session(loopback_config(listen=ports[1])))
            slow_session.declare_subscriber("robotd/bench/pose", slow)
        probe = _start_probe(probe_out)
        stack.callback(_stop, probe)
        proc = subprocess.Popen([sys.executable, "-m", "robotd.cli", "run", "--config", str(cfg), "--replay", str(rec)])
        stack.callback(_stop, proc)
        sched = _match_scheduling(proc.pid, probe.pid)
        samples = []
        t_start = None
        while proc.poll() is None:
            if t_start is None and poses_recv:
                t_start = time.monotonic()
                cpu0, _ = cpu_rss(_tree(proc.pid))
                parent0, _ = cpu_rss([proc.pid])
            if t_start is not None:
                cpu, rss = cpu_rss(_tree(proc.pid))
                parent, _ = cpu_rss([proc.pid])
                samples.append((time.monotonic(), cpu, rss))
            time.sleep(0.5)
        done.wait(5)
        _stop(probe)
    probe_t, probe_late = _read_probe(probe_out)
    probe_out.unlink()
    steady = [h for h in health if h.state != "stopped" and h.frames > 0]
    span = (poses_recv[0], poses_recv[-1]) if poses_recv else ()  # while the poses flowed
    p99s = [h.latency_ms_p99 for h in steady]
    if not samples:  # the daemon ended before its first pose: report how, rather than fail on empty figures
        return {"recording": rec.name, "frames_published": len(poses_recv), "exit_code": proc.returncode,
                "error": "the daemon published no pose"}  # fmt: skip
    t1, cpu1, _ = samples[-1]
    rss = [r for _, _, r in samples]
    ros2_figures = {}
    if ros2:  # each /odom after its JSON pose, at the subscriber (the i-th of each belong to the same frame)
        ros2_figures = {"ros2": True, "ros2_samples_received": ros_samples[0], "odom_received": len(odom_recv),
                        "odom_after_pose_ms": _after(odom_recv, poses_recv)}  # fmt: skip
    return {
        "recording": rec.name,
        "frames_published": len(poses_recv),
        "frames_dropped": health[-1].frames_dropped if health else None,
        # The daemon's own latency, frame read → pose published, as its 1 s health windows give it.
        "latency_ms_p50_median": spread([h.latency_ms_p50 for h in steady])["median"],
        "latency_ms_p99_median": spread(p99s)["median"],
        "latency_ms_p99_p90": spread(p99s)["p90"],
        "latency_ms_p99_worst": spread(p99s)["max"],
        "latency_windows": len(steady),
        "latency_slow_windows": coincident([h.t_ns for h in steady], p99s, probe_t, probe_late),
        # Over the whole run, at the subscriber: capture → pose received, beyond the fastest pose.
        "pose_lag_ms": pose_lag(poses_recv, poses_t),
        # The control: the machine's own wake-up lateness while the poses flowed.
        "jitter_probe": {**jitter_stats(probe_t, probe_late, *span), "sched": sched},
        "cpu_share_of_one_core": round((cpu1 - cpu0) / (t1 - t_start), 3),
        # the daemon's own process (capture, event loop, Zenoh, ROS 2, preview), without the flow worker
        "cpu_share_daemon_process": round((parent - parent0) / (t1 - t_start), 3),
        "rss_mb_peak": round(max(rss) / 2**20, 1),
        "rss_mb_first": round(rss[0] / 2**20, 1),
        "rss_mb_last": round(rss[-1] / 2**20, 1),
        "exit_code": proc.returncode,
        **(
            {"slow_subscriber_ms": slow_subscriber_ms, "slow_subscriber_received": slow_seen[0]}
            if slow_subscriber_ms > 0
            else {}
        ),
        **(_soak(samples, steady) if loops > 1 else {}),
        **ros2_figures,
        **({"preview_hz": preview_hz, "previews_received": previews[0]} if preview_hz is not None else {}),
    }


def _after(later_ns: list[int], earlier_ns: list[int]) -> dict:
    n = min(len(later_ns), len(earlier_ns))
    if n == 0:
        return {}
    ms = (np.asarray(later_ns[:n], dtype=np.int64) - np.asarray(earlier_ns[:n], dtype=np.int64)) / 1e6
    return {"p50": round(float(np.percentile(ms, 50)), 3), "p99": round(float(np.percentile(ms, 99)), 3)}


def ros2_comparison(rows: list[dict]) -> str:
    """What ROS 2 publishing added to the daemon (its latency's median window p50 and its CPU), and the frames
    dropped with the preview subscribed, from the rows of main(ros2=True)."""
    off, on, pv = rows[0], rows[1], rows[2]
    if any("error" in r for r in (off, on, pv)):
        return "ros2 comparison: a run failed (see its row)"
    dp50 = on["latency_ms_p50_median"] - off["latency_ms_p50_median"]
    dcpu = on["cpu_share_daemon_process"] - off["cpu_share_daemon_process"]
    return (f"ros2 on vs off: p50 {off['latency_ms_p50_median']:g} → {on['latency_ms_p50_median']:g} ms "
            f"({dp50:+.3f} ms; target ≤ +0.2), the daemon process's CPU {off['cpu_share_daemon_process']:g} → "
            f"{on['cpu_share_daemon_process']:g} cores ({dcpu * 100:+.1f} % of a core; target ≤ +5 %), "
            f"{on['odom_received']} /odom received of {on['frames_published']} poses, /odom after its pose p50 "
            f"{on['odom_after_pose_ms'].get('p50')} ms; with the preview at {pv['preview_hz']:g} Hz subscribed: "
            f"{pv['previews_received']} previews, {pv['frames_dropped']} frames dropped "
            f"(off: {off['frames_dropped']}, on: {on['frames_dropped']})")  # fmt: skip


def _soak(samples: list[tuple[float, float, int]], steady: list[Health]) -> dict:
    """Minute by minute: resident memory and the latency p99 of the 1 s windows (median and worst)."""
    t0 = samples[0][0]
    minutes = []
    for m in range(int((samples[-1][0] - t0) // 60) + 1):
        rss = [r for t, _, r in samples if m * 60 <= t - t0 < (m + 1) * 60]
        p99 = sorted(h.latency_ms_p99 for h in steady if m * 60 <= h.uptime_s - steady[0].uptime_s < (m + 1) * 60)
        if rss and p99:
            minutes.append({"minute": m, "rss_mb": round(max(rss) / 2**20, 1),
                            "p99_median_ms": p99[len(p99) // 2], "p99_worst_ms": p99[-1]})  # fmt: skip
    # Growth from the minutes' peaks: the very last samples are taken while the daemon shuts its worker down.
    full = minutes[:-1] if len(minutes) > 2 else minutes
    return {
        "duration_s": round(samples[-1][0] - t0, 1),
        "rss_growth_mb": round(max(m["rss_mb"] for m in full) - full[0]["rss_mb"], 1),
        "rss_growth_after_first_minute_mb": round(full[-1]["rss_mb"] - full[1]["rss_mb"], 1) if len(full) > 1 else None,
        "windows_over_5ms": sum(h.latency_ms_p99 > 5.0 for h in steady),
        "windows": len(steady),
        "minutes": minutes,
    }


def _fmt(*values) -> str:
    return " / ".join("–" if v is None else f"{v:g}" for v in values)


def table(rows: list[dict]) -> str:
    """The daemon's latency beside the jitter probe's, one drive a row, as Markdown (times in ms)."""
    lines = [
        "| drive | frames (dropped) | daemon p50 | daemon p99: median / p90 / worst 1 s window | slow windows"
        " (probe late too) | pose lag p50 / p99 / max | probe p50 / p99 / max | probe > 5 ms per 30 s"
        " | probe p99: median / p90 / worst 1 s window | CPU (cores) | RSS peak (MB) |",
        "|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        if "error" in r:
            lines.append(f"| {r['recording']} | {r['error']} (exit {r['exit_code']}) |" + " |" * 9)
            continue
        lag, jit, slow = r["pose_lag_ms"], r["jitter_probe"], r["latency_slow_windows"]
        w = jit.get("window_p99_ms", {})
        lines.append(
            f"| {r['recording']} | {r['frames_published']} ({r['frames_dropped']}) | {_fmt(r['latency_ms_p50_median'])}"
            f" | {_fmt(r['latency_ms_p99_median'], r['latency_ms_p99_p90'], r['latency_ms_p99_worst'])}"
            f" | {slow['windows_over_5ms']} of {r['latency_windows']} ({slow['of_which_probe_over_too']})"
            f" | {_fmt(lag.get('p50_ms'), lag.get('p99_ms'), lag.get('max_ms'))}"
            f" | {_fmt(jit.get('p50_ms'), jit.get('p99_ms'), jit.get('max_ms'))}"
            f" | {_fmt(jit.get('over_5ms_per_30s'))} ({jit.get('over_5ms')} in {jit.get('duration_s')} s)"
            f" | {_fmt(w.get('median'), w.get('p90'), w.get('max'))}"
            f" | {_fmt(r['cpu_share_of_one_core'])} | {_fmt(r['rss_mb_peak'])} |"
        )
    sched = next((r["jitter_probe"]["sched"] for r in rows if "jitter_probe" in r), "–")
    lines.append(
        "\ndaemon: frame read → pose published, per 1 s health window; slow windows: daemon p99 > 5 ms, in brackets"
        " those in which the probe also woke > 5 ms late. pose lag: capture → pose at the bench's subscriber over"
        " the whole run, beyond the fastest pose. probe: a 1 ms sleep's overshoot in a process of the daemon's"
        f" scheduling class ({sched}) over the same seconds."
    )
    return "\n".join(lines)


ROS2_RUNS = (("ros2 off", False, None), ("ros2 on", True, None), ("ros2 on, preview 30 Hz", True, 30.0))


def main(workdir: str | None, specs: list[tuple[str, SimSpec]], loops: int = 1,
         slow_subscriber_ms: float = 0.0, ros2: bool = False) -> list[dict]:  # fmt: skip
    """The daemon on each drive; ros2=True: the first drive three times (ROS2_RUNS), compared on stderr."""
    if ros2:
        specs = specs[:1]
    with tempfile.TemporaryDirectory(prefix="robotd-bench-daemon-") as tmp:
        root = Path(workdir or tmp)
        root.mkdir(parents=True, exist_ok=True)
        out = []
        for name, spec in specs:
            rec = root / name
            if not (rec / "truth.tum").exists():
                print(f"simulating {name} ...", file=sys.stderr, flush=True)
                simulate(rec, spec)
            runs = ROS2_RUNS if ros2 else ((None, False, None),)
            for label, with_ros2, preview_hz in runs:
                print(f"running the daemon on {name} in real time{f' ({label})' if label else ''} ...",
                      file=sys.stderr, flush=True)  # fmt: skip
                row = measure(rec, root, loops, slow_subscriber_ms, ros2=with_ros2, preview_hz=preview_hz)
                if label:
                    row["recording"] = f"{name} ({label})"
                out.append(row)
                print(json.dumps(out[-1]), file=sys.stderr, flush=True)
        if ros2:
            print(ros2_comparison(out), file=sys.stderr, flush=True)
        return out


DEFAULT_SPECS = [
    ("patrol-320x240-120fps", SimSpec("patrol", 320, 240, 120.0, ("brick",), 7).with_all_effects()),
    ("s-curve-640x480-90fps", SimSpec("s-curve", 640, 480, 90.0, ("camera",), 8).with_all_effects()),
]
