"""Zenoh on 127.0.0.1 with multicast scouting and gossip off: how the benchmarks, the demo and the end-to-end
tests connect a daemon and its subscribers without touching the network (zenoh's default config scouts it)."""

from __future__ import annotations

import copy
import json
import socket

SCOUTING_OFF = {"multicast": {"enabled": False}, "gossip": {"enabled": False}}


def free_port() -> int:
    """A TCP port on 127.0.0.1 that was free a moment ago."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def loopback_config(*, mode: str = "peer", listen: int | list[int] | None = None,
                    connect: int | list[int] | None = None) -> dict:  # fmt: skip
    """A zenoh configuration (as a dict, also usable as robotd's `zenoh:` section) on 127.0.0.1 only."""
    cfg: dict = {"mode": mode, "scouting": copy.deepcopy(SCOUTING_OFF)}  # its own: yaml would alias a shared one
    for name, ports in (("listen", listen), ("connect", connect)):
        if ports is not None:
            ports = [ports] if isinstance(ports, int) else ports
            cfg[name] = {"endpoints": [f"tcp/127.0.0.1:{p}" for p in ports]}
    return cfg


def open_session(cfg: dict):
    import zenoh

    return zenoh.open(zenoh.Config.from_json5(json.dumps(cfg)))
