"""systemd's notify protocol, written to $NOTIFY_SOCKET directly (no extra dependency)."""

from __future__ import annotations

import contextlib
import os
import socket


class Notifier:
    """READY=1, WATCHDOG=1, STOPPING=1 and STATUS=… to systemd; does nothing outside a Type=notify unit."""

    def __init__(self, environ: dict[str, str] | None = None) -> None:
        env = os.environ if environ is None else environ
        path = env.get("NOTIFY_SOCKET", "")
        self.address = "\0" + path[1:] if path.startswith("@") else path  # '@' is the abstract namespace
        usec = env.get("WATCHDOG_USEC", "")
        pid = env.get("WATCHDOG_PID", "")
        mine = not pid or pid == str(os.getpid())
        self.watchdog_s = int(usec) / 1e6 if usec.isdigit() and mine else None
        self._sock: socket.socket | None = None
        if self.address:
            self._sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)

    @property
    def enabled(self) -> bool:
        return self._sock is not None

    def send(self, message: str) -> None:
        if self._sock is None:
            return
        with contextlib.suppress(OSError):  # systemd gone (shutdown): nothing to tell
            self._sock.sendto(message.encode(), self.address)

    def close(self) -> None:
        if self._sock is not None:
            self._sock.close()
            self._sock = None
