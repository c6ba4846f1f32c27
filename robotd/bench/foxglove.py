"""`python -m robotd.bench.foxglove`: does `robotd foxglove` keep up with a fleet? (4 robots × 120 poses/s)

A zenoh router on loopback; `robotd foxglove --connect` it as a real process; one Publisher per robot (the
daemon's own Zenoh publisher) putting poses at the rate for the duration, health once a second and, with
--imu-rate, IMU readings; a plain WebSocket client of Foxglove's protocol (FoxgloveClient, no foxglove-sdk in
it) subscribed to every robot's pose, tf, robotd/pose, path, health and imu. Measured: poses delivered to the
client per robot (of those put, and the bridge's own count), latency from put to the client's receipt (one
machine, one clock), the bridge's CPU from /proc. Needs the dev extra (websockets, protobuf).

FoxgloveClient is also what tests/test_foxglove.py checks the bridge with.
"""

from __future__ import annotations

import argparse
import base64
import json
import re
import signal
import struct
import subprocess
import sys
import threading
import time
from collections import defaultdict

from robotd.bench.daemon import cpu_rss
from robotd.messages import Health, Imu, Pose, key

SUBPROTOCOL = "foxglove.sdk.v1"


class FoxgloveClient:
    """A Foxglove WebSocket client (subprotocol foxglove.sdk.v1) on a reader thread: keeps serverInfo, the
    advertised channels (by topic), and every data message of its subscriptions as (receipt monotonic ns, log
    time ns, payload); decodes protobuf channels from the schema they were advertised with (google.protobuf)."""

    def __init__(self, url: str, *, open_timeout_s: float = 10.0) -> None:
        from websockets.sync.client import connect

        # entered, not used as a `with`: the connection outlives this call (websockets 17 warns otherwise)
        self.ws = connect(url, subprotocols=[SUBPROTOCOL], open_timeout=open_timeout_s, max_size=None).__enter__()
        self.subprotocol = self.ws.subprotocol
        self.server_info: dict | None = None
        self.channels: dict[str, dict] = {}
        self.data: dict[str, list[tuple[int, int, bytes]]] = defaultdict(list)
        self.unexpected: list[str] = []
        self.resubscribed = 0
        self._subs: dict[int, str] = {}
        self._next_sub = 1
        self._classes: dict[str, type] = {}
        self._cond = threading.Condition()
        self._stop = threading.Event()
        self._reader = threading.Thread(target=self._read, name="foxglove-client", daemon=True)
        self._reader.start()

    def _read(self) -> None:
        from websockets.exceptions import ConnectionClosed

        while not self._stop.is_set():
            try:
                m = self.ws.recv(timeout=0.2)
            except TimeoutError:
                continue
            except ConnectionClosed:
                return
            now = time.monotonic_ns()
            with self._cond:
                if isinstance(m, str):
                    self._on_text(json.loads(m))
                elif m[0] == 1:  # message data: opcode, uint32 subscription id, uint64 log time, payload
                    sub_id, log_time = struct.unpack_from("<IQ", m, 1)
                    self.data[self._subs.get(sub_id, f"?{sub_id}")].append((now, log_time, m[13:]))
                else:
                    self.unexpected.append(f"binary opcode {m[0]}")
                self._cond.notify_all()

    def _on_text(self, msg: dict) -> None:
        op = msg.get("op")
        if op == "serverInfo":
            self.server_info = msg
        elif op == "advertise":
            for ch in msg["channels"]:
                self.channels[ch["topic"]] = ch
        elif op == "unadvertise":
            gone = set(msg["channelIds"])
            self.channels = {t: c for t, c in self.channels.items() if c["id"] not in gone}
        elif op == "status" and (m := re.fullmatch(r"Unknown channel ID: (\d+)", msg.get("message", ""))):
            self._resubscribe(int(m[1]))
        else:
            self.unexpected.append(json.dumps(msg))

    def _resubscribe(self, channel_id: int) -> None:
        """foxglove-sdk sends a channel's advertise before it adds the channel to the client's map
        (ConnectedClient::advertise_channels), so a subscription that comes back at once can be refused as an
        unknown channel: ask again, as often as that happens, with the refused (thus unused) subscription id."""
        topic = next((t for t, c in self.channels.items() if c["id"] == channel_id), None)
        sub_ids = [sid for sid, t in self._subs.items() if t == topic]
        if topic is None or not sub_ids:
            self.unexpected.append(f"unknown channel {channel_id}")
            return
        self.resubscribed += 1
        self.ws.send(json.dumps({"op": "subscribe", "subscriptions": [{"id": sub_ids[0], "channelId": channel_id}]}))

    def wait_for(self, predicate, timeout_s: float) -> bool:
        """Waits until predicate(self) holds (checked under the reader's lock); whether it did."""
        with self._cond:
            return self._cond.wait_for(lambda: predicate(self), timeout_s)

    def subscribe(self, topics: list[str]) -> None:
        subs = []
        with self._cond:
            for t in topics:
                sid, self._next_sub = self._next_sub, self._next_sub + 1
                self._subs[sid] = t
                subs.append({"id": sid, "channelId": self.channels[t]["id"]})
        self.ws.send(json.dumps({"op": "subscribe", "subscriptions": subs}))

    def unsubscribe(self, topics: list[str]) -> None:
        with self._cond:
            ids = [sid for sid, t in self._subs.items() if t in topics]
        self.ws.send(json.dumps({"op": "unsubscribe", "subscriptionIds": ids}))

    def count(self, topic: str) -> int:
        with self._cond:
            return len(self.data.get(topic, ()))

    def messages(self, topic: str) -> list:
        """The topic's data so far, decoded: protobuf messages, or JSON as Python objects."""
        with self._cond:
            ch, payloads = self.channels[topic], [p for _, _, p in self.data.get(topic, ())]
        if ch["encoding"] == "json":
            return [json.loads(p) for p in payloads]
        if ch["encoding"] != "protobuf":
            raise ValueError(f"{topic}: encoding {ch['encoding']} not decoded here")
        cls = self._message_class(ch)
        return [cls.FromString(p) for p in payloads]

    def _message_class(self, ch: dict) -> type:
        cls = self._classes.get(ch["schemaName"])
        if cls is None:
            from google.protobuf import descriptor_pb2, descriptor_pool, message_factory

            files = descriptor_pb2.FileDescriptorSet.FromString(base64.b64decode(ch["schema"]))
            pool = descriptor_pool.DescriptorPool()
            for f in files.file:
                pool.Add(f)
            cls = message_factory.GetMessageClass(pool.FindMessageTypeByName(ch["schemaName"]))
            self._classes[ch["schemaName"]] = cls
        return cls

    def close(self) -> None:
        self._stop.set()
        self.ws.close()
        self._reader.join(timeout=5)

    def __enter__(self) -> FoxgloveClient:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def _wait_line(stream, needle: str, timeout_s: float) -> str:
    got: list[str] = []
    found = threading.Event()

    def read() -> None:
        for line in stream:
            got.append(line)
            if needle in line:
                found.set()
                return

    threading.Thread(target=read, daemon=True).start()
    if not found.wait(timeout_s):
        raise RuntimeError(f"robotd foxglove did not say {needle!r} within {timeout_s} s: {''.join(got)[-2000:]}")
    return got[-1]


def run(robots: int = 4, rate_hz: float = 120.0, seconds: float = 10.0, imu_hz: float = 0.0) -> dict:
    from robotd.daemon.publisher import Publisher
    from robotd.loopback import free_port, loopback_config, open_session

    ids = [f"r{i + 1}" for i in range(robots)]
    zport, wsport = free_port(), free_port()
    router = open_session(loopback_config(mode="router", listen=zport))
    cmd = [sys.executable, "-m", "robotd.cli", "foxglove", "--connect", f"tcp/127.0.0.1:{zport}", "--port", str(wsport)]
    bridge = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    pubs: list = []
    imu_session = client = None
    try:
        _wait_line(bridge.stderr, "serving", 30)
        pubs = [Publisher(r, loopback_config(mode="client", connect=zport)) for r in ids]
        imu_session = open_session(loopback_config(mode="client", connect=zport))
        imu_pubs = [imu_session.declare_publisher(key(r, "imu")) for r in ids]
        deadline = time.monotonic() + 20
        while not all(p.has_pose_subscribers() for p in pubs) and time.monotonic() < deadline:
            time.sleep(0.05)
        client = FoxgloveClient(f"ws://127.0.0.1:{wsport}")
        # Poses until every robot's channels are advertised; then subscribe; then the measured stream.
        topics = [f"/{r}/{t}" for r in ids for t in ("pose", "tf", "robotd/pose", "path", "health", "imu")]
        seq0 = 0
        while seq0 < 200 and not client.wait_for(lambda c: all(t in c.channels for t in topics), 0.05):
            for p in pubs:
                p.publish_pose(_pose(seq0).model_dump_json())
            seq0 += 1
        client.subscribe(topics)
        time.sleep(1.0)  # the subscription reaches the server
        n = int(seconds * rate_hz)
        sent_ns: dict[str, list[int]] = {r: [0] * n for r in ids}

        def drive(i: int) -> None:
            pub, imu_pub, r = pubs[i], imu_pubs[i], ids[i]
            t0 = time.monotonic()
            imus = 0
            for k in range(n):
                sent_ns[r][k] = time.monotonic_ns()
                pub.publish_pose(_pose(seq0 + k).model_dump_json())
                if (k + 1) % int(rate_hz) == 0:
                    pub.publish_health(_health().model_dump_json())
                while imu_hz and imus < (k + 1) * imu_hz / rate_hz:
                    imu_pub.put(Imu(t_ns=time.monotonic_ns(), gyro_rps=(0.0, 0.0, 0.1),
                                    accel_mps2=(0.0, 0.0, 9.81)).model_dump_json())  # fmt: skip
                    imus += 1
                time.sleep(max(0.0, t0 + (k + 1) / rate_hz - time.monotonic()))

        cpu0, wall0 = cpu_rss([bridge.pid])[0], time.monotonic()
        threads = [threading.Thread(target=drive, args=(i,)) for i in range(robots)]
        for t in threads:
            t.start()
        for t in threads:
            t.join()
        client.wait_for(lambda c: all(c.count(f"/{r}/pose") >= seq0 + n for r in ids), 5.0)
        cpu, wall = cpu_rss([bridge.pid])[0] - cpu0, time.monotonic() - wall0
        lat_ms, delivered = [], {}
        for r in ids:
            with client._cond:
                receipts = [recv for recv, _, _ in client.data[f"/{r}/pose"]]
            seqs = set()
            for recv, msg in zip(receipts, client.messages(f"/{r}/pose"), strict=True):
                k = round(msg.pose.position.x * 1e3) - seq0
                if 0 <= k < n:
                    seqs.add(k)
                    lat_ms.append((recv - sent_ns[r][k]) / 1e6)
            delivered[r] = len(seqs)
        imu_delivered = {r: client.count(f"/{r}/imu") for r in ids}
        path_messages = {r: client.count(f"/{r}/path") for r in ids}
        bridge.send_signal(signal.SIGINT)
        out, err = bridge.communicate(timeout=30)
        if bridge.returncode != 0 or not out.strip():
            raise RuntimeError(f"robotd foxglove exited {bridge.returncode}: {err[-3000:]}")
        summary = json.loads(out.strip().splitlines()[-1])
    finally:
        if client is not None:
            client.close()
        for p in pubs:
            p.close()
        if imu_session is not None:
            imu_session.close()
        router.close()
        if bridge.poll() is None:
            bridge.kill()
    lat_ms.sort()

    def q(f: float) -> float | None:
        return round(lat_ms[min(len(lat_ms) - 1, int(f * len(lat_ms)))], 2) if lat_ms else None

    return {"robots": robots, "rate_hz": rate_hz, "imu_hz": imu_hz, "seconds": seconds, "poses_put_per_robot": n,
            "poses_delivered": delivered, "delivered_fraction": round(sum(delivered.values()) / (n * robots), 4),
            "imu_delivered": imu_delivered, "latency_ms": {"p50": q(0.5), "p99": q(0.99), "max": q(1.0)},
            "bridge_cpu_percent_of_a_core": round(100.0 * cpu / wall, 1), "path_messages": path_messages,
            "bridge_summary": summary}  # fmt: skip


def _pose(seq: int) -> Pose:
    return Pose(t_ns=time.monotonic_ns(), seq=seq, x_m=seq * 1e-3, y_m=0.0, yaw_rad=0.0, vx_mps=0.12,
                yaw_rate_rps=0.0, cov=[1e-6, 0, 0, 0, 1e-6, 0, 0, 0, 1e-4], quality=0.9, source="fused")  # fmt: skip


def _health() -> Health:
    return Health(state="ok", t_ns=time.monotonic_ns(), fps=120.0, frames_dropped=0, worker_restarts=0,
                  latency_ms_p50=1.0, latency_ms_p99=2.0, led_duty=0.5, encoder_invalid=0, uptime_s=1.0)  # fmt: skip


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m robotd.bench.foxglove", description=__doc__.splitlines()[0])
    ap.add_argument("--robots", type=int, default=4)
    ap.add_argument("--rate", type=float, default=120.0, help="poses per second per robot")
    ap.add_argument("--seconds", type=float, default=10.0)
    ap.add_argument("--imu-rate", type=float, default=0.0, help="IMU readings per second per robot (the daemon: 200)")
    a = ap.parse_args(argv)
    print(json.dumps(run(a.robots, a.rate, a.seconds, a.imu_rate)))
    return 0


if __name__ == "__main__":
    sys.exit(main())
