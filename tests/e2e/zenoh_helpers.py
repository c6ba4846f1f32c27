"""Real Zenoh sessions on loopback for the end-to-end tests (multicast scouting always off)."""

from __future__ import annotations

import json
import threading
from collections import defaultdict

import zenoh

from robotd.loopback import free_port, loopback_config, open_session  # noqa: F401 (the tests' helpers)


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
