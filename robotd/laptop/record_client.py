"""`robotd record OUT`: asks the running daemon, over its local control socket, to record the live camera and
encoder into OUT (a robotd-recording/1 directory), and reports progress until the duration is up or Ctrl-C.

The daemon writes the files (it owns the frames; the camera has one owner), so OUT must be somewhere the
daemon's user may write: under systemd that is /var/lib/robotd.
"""

from __future__ import annotations

import json
import socket
import sys
from collections.abc import Callable
from pathlib import Path

from robotd.errors import OutputError, Unavailable


class _Lines:
    """JSON lines from a socket. Not a generator: a Ctrl-C inside recv must leave it usable."""

    def __init__(self, sock: socket.socket) -> None:
        self._sock, self._buf = sock, b""

    def next(self) -> dict | None:
        while b"\n" not in self._buf:
            chunk = self._sock.recv(65536)
            if not chunk:
                return None
            self._buf += chunk
        line, self._buf = self._buf.split(b"\n", 1)
        return json.loads(line)


def record(out: Path, duration_s: float | None, socket_path: Path,
           progress: Callable[[dict], None] | None = None) -> dict:  # fmt: skip
    """Records until done; returns the daemon's summary. Ctrl-C ends the recording cleanly."""
    out = out.expanduser().absolute()
    sock = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    try:
        sock.connect(str(socket_path))
    except (FileNotFoundError, ConnectionRefusedError):
        sock.close()
        raise Unavailable(f"no daemon answers on {socket_path}: is robotd running with control.socket set "
                          f"to this path? (--socket PATH)") from None  # fmt: skip
    except PermissionError:
        sock.close()
        raise Unavailable(f"not allowed to use {socket_path}: run as the robotd user or in its group") from None
    with sock:
        sock.sendall((json.dumps({"cmd": "record", "path": str(out), "duration_s": duration_s}) + "\n").encode())
        lines = _Lines(sock)
        while True:
            try:
                event = lines.next()
            except KeyboardInterrupt:
                sock.sendall(b'{"cmd": "stop"}\n')  # the daemon closes the recording and answers "done"
                continue
            if event is None:
                raise Unavailable("the daemon closed the connection before the recording was done")
            kind = event.get("event")
            if kind == "error":
                raise OutputError(f"the daemon refused: {event.get('message')}")
            if kind == "progress" and progress is not None:
                progress(event)
            if kind == "done":
                if event.get("error"):
                    raise OutputError(f"the recording to {out} ended early: {event['error']}")
                return event


def show_progress(event: dict) -> None:
    if sys.stderr.isatty():
        print(f"\rrecording {event['path']}: {event['frames']} frames, {event['frames_lost']} lost",
              end="", file=sys.stderr, flush=True)  # fmt: skip
