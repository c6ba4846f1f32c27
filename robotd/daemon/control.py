"""The daemon's local control socket: how `robotd record` asks the running daemon to record.

A Unix socket, never the network (nothing that arrives over Zenoh changes the daemon). One JSON object per
line. The client sends {"cmd": "record", "path": ABSOLUTE_DIR, "duration_s": S or null}; the daemon answers
{"event": "started", ...}, then {"event": "progress", "frames": N, ...} every second, then {"event": "done",
...} when the duration is reached, the client sends {"cmd": "stop"} or closes the connection, or the daemon
stops. A refusal is {"event": "error", "message": ...}. One recording at a time.
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import os
import socket
import stat
from collections.abc import Callable
from pathlib import Path

from robotd.daemon.recorder import Recorder

PROGRESS_EVERY_S = 1.0


def _line(obj: dict) -> bytes:
    return (json.dumps(obj) + "\n").encode()


def _answers(path: Path) -> bool:
    with socket.socket(socket.AF_UNIX, socket.SOCK_STREAM) as s:
        try:
            s.connect(str(path))
        except OSError:
            return False
        return True


class ControlServer:
    """start_recording(path, duration_s) -> Recorder is the service's; it raises ValueError/OSError to refuse."""

    def __init__(self, path: Path, start_recording: Callable[[Path, float | None], Recorder],
                 stop_recording: Callable[[Recorder], None]) -> None:  # fmt: skip
        self.path = path
        self._start = start_recording
        self._stop = stop_recording
        self._server: asyncio.AbstractServer | None = None
        self._active: Recorder | None = None
        self._handlers: set[asyncio.Task] = set()

    async def start(self) -> None:
        self.path.parent.mkdir(parents=True, exist_ok=True)
        with contextlib.suppress(FileNotFoundError):
            if stat.S_ISSOCK(self.path.stat().st_mode):
                if _answers(self.path):
                    raise OSError(f"another daemon is using {self.path}")
                self.path.unlink()  # left behind by a daemon that was killed
        self._server = await asyncio.start_unix_server(self._serve, path=str(self.path))
        os.chmod(self.path, 0o660)  # the daemon's user and group: whoever may record on this robot

    async def close(self) -> None:
        if self._active is not None:
            self._stop(self._active)
        for task in list(self._handlers):
            with contextlib.suppress(asyncio.TimeoutError, asyncio.CancelledError):
                await asyncio.wait_for(asyncio.shield(task), timeout=5.0)  # let "done" reach the client
        if self._server is not None:
            self._server.close()
            with contextlib.suppress(Exception):
                await self._server.wait_closed()
        with contextlib.suppress(FileNotFoundError):
            self.path.unlink()

    async def _serve(self, reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        task = asyncio.current_task()
        assert task is not None
        self._handlers.add(task)
        try:
            await self._session(reader, writer)
        except (ConnectionError, asyncio.IncompleteReadError):
            pass
        finally:
            self._handlers.discard(task)
            writer.close()
            with contextlib.suppress(Exception):
                await writer.wait_closed()

    async def _session(self, reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        try:
            request = json.loads(await asyncio.wait_for(reader.readline(), timeout=10.0))
            if not isinstance(request, dict) or request.get("cmd") != "record":
                raise ValueError('expected {"cmd": "record", "path": ..., "duration_s": ...}')
            path = Path(request["path"])
            if not path.is_absolute():
                raise ValueError(f"the path must be absolute, not {str(path)!r}")
            duration = request.get("duration_s")
            duration = None if duration is None else float(duration)
            if duration is not None and duration <= 0:
                raise ValueError("duration_s must be positive")
            if self._active is not None:
                raise ValueError(f"a recording is already running, to {self._active.path}")
            recorder = self._start(path, duration)
        except (TimeoutError, ValueError, KeyError, TypeError, OSError) as e:
            writer.write(_line({"event": "error", "message": str(e) or type(e).__name__}))
            await writer.drain()
            return
        self._active = recorder
        try:
            writer.write(_line({"event": "started", "path": str(path), "duration_s": duration}))
            await writer.drain()
            incoming = asyncio.ensure_future(reader.readline())
            while not recorder.done.is_set():
                await asyncio.wait({incoming}, timeout=PROGRESS_EVERY_S)
                if incoming.done():
                    # "stop", or the client went away (b""): either way this recording ends.
                    self._stop(recorder)
                    with contextlib.suppress(Exception):
                        incoming.result()
                    break
                writer.write(_line({"event": "progress", **recorder.summary()}))
                await writer.drain()
            incoming.cancel()
            await asyncio.get_running_loop().run_in_executor(None, recorder.wait, 10.0)
        finally:
            self._active = None
            self._stop(recorder)
        with contextlib.suppress(ConnectionError):
            writer.write(_line({"event": "done", **recorder.summary()}))
            await writer.drain()
