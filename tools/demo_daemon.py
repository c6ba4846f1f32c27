#!/usr/bin/env python3
"""Part of tools/demo: runs `robotd run --replay REC` on fake hardware with a Zenoh subscriber on loopback
(multicast scouting off) and prints what the subscriber received. Usage: demo_daemon.py REC WORKDIR"""

from __future__ import annotations

import json
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import yaml

from robotd.loopback import free_port, loopback_config, open_session
from robotd.messages import Health, Pose
from robotd.offline.evaluate import compare
from robotd.tum import Trajectory, read_tum

rec, work = Path(sys.argv[1]), Path(sys.argv[2])
port = free_port()
# The subscriber listens and the daemon connects to it: the link is up before the daemon's first frame.
cfg = work / "robotd.yaml"
cfg.write_text(yaml.safe_dump({"robot_id": "demo", "encoder": {"driver": "replay"},
                              "zenoh": loopback_config(connect=port), "control": {"socket": None}}))

poses: list[Pose] = []
health: list[Health] = []
stopped = threading.Event()


def on_sample(sample) -> None:  # zenoh's thread: parse and append only
    data = json.loads(sample.payload.to_bytes())
    if str(sample.key_expr).endswith("/pose"):
        poses.append(Pose.model_validate(data))
    else:
        health.append(Health.model_validate(data))
        if health[-1].state == "stopped":
            stopped.set()


with open_session(loopback_config(listen=port)) as session:
    # By name: a wildcard would also take the IMU readings and ask for the camera preview (robotd/demo/image).
    subs = [session.declare_subscriber(f"robotd/demo/{topic}", on_sample) for topic in ("pose", "health")]
    t0 = time.monotonic()
    daemon = subprocess.Popen([sys.executable, "-m", "robotd.cli", "run", "--config", str(cfg), "--replay", str(rec)])
    stopped.wait(timeout=300)
    code = daemon.wait(timeout=30)
    wall = time.monotonic() - t0
if code != 0 or not poses:
    sys.exit(f"the daemon exited with {code} after {len(poses)} poses")
span = (poses[-1].t_ns - poses[0].t_ns) / 1e9
truth = read_tum(rec / "truth.tum")
first = [i for i, t in enumerate(truth.t_ns) if t == poses[0].t_ns]
est = Trajectory(np.array([p.t_ns for p in poses]), np.array([[p.x_m, p.y_m] for p in poses]),
                 np.array([p.yaw_rad for p in poses]))
acc = compare(est, truth) if first and first[0] == 0 else {}
ok_health = [h for h in health if h.state != "stopped"]
p99 = max((h.latency_ms_p99 for h in ok_health), default=float("nan"))
print(f"daemon (robotd run --replay, Zenoh on 127.0.0.1:{port}): exit {code} after {wall:.1f} s")
print(f"  received {len(poses)} poses at {len(poses) / span:.1f}/s and {len(health)} health messages, "
      f"last state '{health[-1].state}', LED duty {health[-1].led_duty}, frames dropped {health[-1].frames_dropped}, "
      f"worst latency p99 {p99:.2f} ms")
last = poses[-1]
print(f"  final pose x {last.x_m:+.4f} m, y {last.y_m:+.4f} m, yaw {last.yaw_rad:+.4f} rad; "
      + (f"against truth: end error {acc['end_err_pct']:.3f} % of {acc['path_m']:.2f} m, "
         f"yaw error {acc['yaw_err_deg']:+.3f}°" if acc else "(subscriber joined late: no truth comparison)"))
