"""Real Zenoh sessions on loopback for the end-to-end tests (multicast scouting always off)."""

from __future__ import annotations

import json
import socket
import threading
from collections import defaultdict

import zenoh


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def loopback_config(*, mode: str = "peer", listen: int | None = None, connect: int | None = None) -> dict:
    cfg: dict = {"mode": mode, "scouting": {"multicast": {"enabled": False}, "gossip": {"enabled": False}}}
    if listen is not None:
        cfg["listen"] = {"endpoints": [f"tcp/127.0.0.1:{listen}"]}
    if connect is not None:
        cfg["connect"] = {"endpoints": [f"tcp/127.0.0.1:{connect}"]}
    return cfg


def open_session(cfg: dict) -> zenoh.Session:
    return zenoh.open(zenoh.Config.from_json5(json.dumps(cfg)))


class Collector:
    """Subscribes to a key expression and keeps every sample; callbacks only append (they run on zenoh's threads)."""

    def __init__(self, session: zenoh.Session, key_expr: str) -> None:
        self.samples: dict[str, list[dict]] = defaultdict(list)
        self.encodings: set[str] = set()
        self._cond = threading.Condition()
        self._sub = session.declare_subscriber(key_expr, self._on)

    def _on(self, sample) -> None:
        with self._cond:
            self.samples[str(sample.key_expr)].append(json.loads(sample.payload.to_bytes()))
            self.encodings.add(str(sample.encoding))
            self._cond.notify_all()

    def wait_for(self, predicate, timeout: float) -> bool:
        with self._cond:
            return self._cond.wait_for(lambda: predicate(self.samples), timeout)
