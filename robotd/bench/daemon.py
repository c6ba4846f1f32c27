"""`robotd bench --daemon`: the whole daemon on a real-time replay, measured from outside.

A drive is simulated, `robotd run --replay` plays it in real time with a Zenoh subscriber on loopback, and
/proc is sampled twice a second for the CPU time and resident memory of the daemon and its flow worker.
Dropped frames and latency come from the daemon's own health messages.
"""

from __future__ import annotations

import contextlib
import json
import os
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import yaml

from robotd.loopback import free_port, loopback_config, open_session
from robotd.messages import Health
from robotd.sim.simulate import SimSpec, simulate

CLK_TCK = os.sysconf("SC_CLK_TCK")
PAGE = os.sysconf("SC_PAGE_SIZE")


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


def _cpu_rss(pids: list[int]) -> tuple[float, int]:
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


def measure(rec: Path, workdir: Path, loops: int = 1, slow_subscriber_ms: float = 0.0) -> dict:
    # The subscribers listen and the daemon connects to them: the link is up before the daemon's first frame.
    ports = [free_port()] + ([free_port()] if slow_subscriber_ms > 0 else [])
    cfg = workdir / "bench.yaml"
    cfg.write_text(yaml.safe_dump({"robot_id": "bench", "encoder": {"driver": "replay"},
                                   "camera": {"replay_loops": loops}, "zenoh": loopback_config(connect=ports),
                                   "control": {"socket": None}}))  # fmt: skip
    health: list[Health] = []
    poses = [0]
    done = threading.Event()

    def on_sample(sample) -> None:
        if str(sample.key_expr).endswith("/pose"):
            poses[0] += 1
            return
        h = Health.model_validate(json.loads(sample.payload.to_bytes()))
        health.append(h)
        if h.state == "stopped":
            done.set()

    slow_seen = [0]

    def slow(sample) -> None:  # a subscriber that cannot keep up: each pose takes it this long
        time.sleep(slow_subscriber_ms / 1000.0)
        slow_seen[0] += 1

    with contextlib.ExitStack() as stack:
        session = stack.enter_context(open_session(loopback_config(listen=ports[0])))
        session.declare_subscriber("robotd/bench/**", on_sample)
        if slow_subscriber_ms > 0:
            # Its own session, which the daemon connects to as well: its back-pressure is on its own link.
            slow_session = stack.enter_context(open_session(loopback_config(listen=ports[1])))
            slow_session.declare_subscriber("robotd/bench/pose", slow)
        proc = subprocess.Popen([sys.executable, "-m", "robotd.cli", "run", "--config", str(cfg), "--replay", str(rec)])
        samples = []
        t_start = None
        while proc.poll() is None:
            if t_start is None and poses[0] > 0:
                t_start = time.monotonic()
                cpu0, _ = _cpu_rss(_tree(proc.pid))
            if t_start is not None:
                cpu, rss = _cpu_rss(_tree(proc.pid))
                samples.append((time.monotonic(), cpu, rss))
            time.sleep(0.5)
        done.wait(5)
    steady = [h for h in health if h.state != "stopped" and h.frames > 0]
    t1, cpu1, _ = samples[-1]
    rss = [r for _, _, r in samples]
    return {
        "recording": rec.name,
        "frames_published": poses[0],
        "frames_dropped": health[-1].frames_dropped if health else None,
        "latency_ms_p50_median": sorted(h.latency_ms_p50 for h in steady)[len(steady) // 2],
        "latency_ms_p99_median": sorted(h.latency_ms_p99 for h in steady)[len(steady) // 2],
        "latency_ms_p99_worst": max(h.latency_ms_p99 for h in steady),
        "cpu_share_of_one_core": round((cpu1 - cpu0) / (t1 - t_start), 3),
        "rss_mb_peak": round(max(rss) / 2**20, 1),
        "rss_mb_first": round(rss[0] / 2**20, 1),
        "rss_mb_last": round(rss[-1] / 2**20, 1),
        "exit_code": proc.returncode,
        **({"slow_subscriber_ms": slow_subscriber_ms, "slow_subscriber_received": slow_seen[0]}
           if slow_subscriber_ms > 0 else {}),
        **(_soak(samples, steady) if loops > 1 else {}),
    }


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


def main(workdir: str | None, specs: list[tuple[str, SimSpec]], loops: int = 1,
         slow_subscriber_ms: float = 0.0) -> list[dict]:  # fmt: skip
    with tempfile.TemporaryDirectory(prefix="robotd-bench-daemon-") as tmp:
        root = Path(workdir or tmp)
        root.mkdir(parents=True, exist_ok=True)
        out = []
        for name, spec in specs:
            rec = root / name
            if not (rec / "truth.tum").exists():
                print(f"simulating {name} ...", file=sys.stderr, flush=True)
                simulate(rec, spec)
            print(f"running the daemon on {name} in real time ...", file=sys.stderr, flush=True)
            out.append(measure(rec, root, loops, slow_subscriber_ms))
            print(json.dumps(out[-1]), file=sys.stderr, flush=True)
        return out


DEFAULT_SPECS = [
    ("patrol-320x240-120fps", SimSpec("patrol", 320, 240, 120.0, ("brick",), 7).with_all_effects()),
    ("s-curve-640x480-90fps", SimSpec("s-curve", 640, 480, 90.0, ("camera",), 8).with_all_effects()),
]
