"""Lifecycle logging: the standard library's, to stderr, which systemd sends to the journal.

Zenoh health is for machines; these lines are for the person who runs `journalctl -u robotd` or watches a
terminal. Modules log through `logging.getLogger(__name__)`; only the command line calls setup().
"""

from __future__ import annotations

import logging
import sys

LEVELS = ("debug", "info", "warning", "error")


def setup(level: str = "info") -> None:
    """Lines like `robotd.daemon.capture: camera failed: …` on stderr. Under systemd (JOURNAL_STREAM set) the
    journal stamps the time itself, so it is left out; at a terminal it is kept."""
    import os

    fmt = "%(name)s %(levelname)s: %(message)s" if os.environ.get("JOURNAL_STREAM") else (
        "%(asctime)s %(name)s %(levelname)s: %(message)s")  # fmt: skip
    handler = logging.StreamHandler(sys.stderr)
    handler.setFormatter(logging.Formatter(fmt, datefmt="%H:%M:%S"))
    root = logging.getLogger("robotd")
    root.handlers[:] = [handler]
    root.setLevel(level.upper())
    root.propagate = False
