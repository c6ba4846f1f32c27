"""The control socket (robotd/daemon/control.py) over a real Unix socket, with a recorder that records calls."""

from __future__ import annotations

import asyncio
import json
import socket
import threading
from pathlib import Path

import pytest

from robotd.daemon import control
from robotd.daemon.control import ControlServer


class FakeRecorder:
    """What the control socket needs of a Recorder: done, stop(), wait(), summary(), path."""

    def __init__(self, path: Path, duration_s: float | None) -> None:
        self.path, self.duration_s = path, duration_s
        self.done = threading.Event()
        self.stops = 0

    def stop(self) -> None:
        self.stops += 1
        self.done.set()

    def wait(self, timeout_s: float) -> bool:
        return self.done.wait(timeout_s)

    def summary(self) -> dict:
        return {"path": str(self.path), "frames": 3, "frames_lost": 0, "encoder_samples": 0, "error": None}


class Daemon:
    """The service's two callbacks."""

    def __init__(self) -> None:
        self.started: list[FakeRecorder] = []
        self.stopped: list[FakeRecorder] = []
        self.recording: asyncio.Event | None = None  # set when a recording starts, for a test that waits on it

    def start_recording(self, path: Path, duration_s: float | None) -> FakeRecorder:
        if path.name == "refused":
            raise FileExistsError(f"{path} exists and is not an empty directory")
        r = FakeRecorder(path, duration_s)
        self.started.append(r)
        if self.recording is not None:
            self.recording.set()
        return r

    def stop_recording(self, recorder: FakeRecorder) -> None:
        self.stopped.append(recorder)
        recorder.stop()


async def talk(path: Path, request: dict | bytes, *, until: str = "done", then: bytes | None = None) -> list[dict]:
    """Sends a request, reads events until one named `until` (or an error); `then` is sent after 'started'."""
    reader, writer = await asyncio.open_unix_connection(str(path))
    writer.write(request if isinstance(request, bytes) else (json.dumps(request) + "\n").encode())
    await writer.drain()
    events = []
    while True:
        line = await asyncio.wait_for(reader.readline(), 30)
        if not line:
            break
        events.append(json.loads(line))
        if events[-1]["event"] == "started" and then is not None:
            writer.write(then)
            await writer.drain()
        if events[-1]["event"] in (until, "error"):
            break
    writer.close()
    return events


def serve(tmp_path: Path, body, daemon: Daemon | None = None):
    daemon = daemon or Daemon()
    path = tmp_path / "run" / "control.sock"

    async def main():
        daemon.recording = asyncio.Event()
        server = ControlServer(path, daemon.start_recording, daemon.stop_recording)
        await server.start()
        try:
            return await body(server, path)
        finally:
            await server.close()

    return daemon, path, asyncio.run(main())


@pytest.mark.parametrize(
    ("request_", "message"),
    [
        ({"cmd": "dance"}, 'expected {"cmd": "record"'),
        ({"cmd": "record", "path": "relative/dir"}, "must be absolute"),
        ({"cmd": "record", "path": "/tmp/x", "duration_s": 0}, "duration_s must be positive"),
        ({"cmd": "record"}, "path"),
        ({"cmd": "record", "path": "/tmp/refused"}, "exists and is not an empty directory"),
        (b"not json\n", "Expecting value"),
    ],
)
def test_bad_requests_are_refused_with_one_error_event(tmp_path, request_, message):
    daemon, _, events = serve(tmp_path, lambda server, path: talk(path, request_))
    assert len(events) == 1 and events[0]["event"] == "error" and message in events[0]["message"]
    assert daemon.started == []


def test_a_recording_reports_progress_refuses_a_second_and_ends_when_the_client_leaves(tmp_path, monkeypatch):
    monkeypatch.setattr(control, "PROGRESS_EVERY_S", 0.05)
    target = tmp_path / "rec"

    async def body(server, path):
        reader, writer = await asyncio.open_unix_connection(str(path))
        writer.write((json.dumps({"cmd": "record", "path": str(target), "duration_s": None}) + "\n").encode())
        first = [json.loads(await asyncio.wait_for(reader.readline(), 30)) for _ in range(2)]
        second = await talk(path, {"cmd": "record", "path": str(tmp_path / "other")})  # while the first runs
        writer.close()  # leaving without "stop" ends the recording too
        await asyncio.wait_for(asyncio.get_running_loop().run_in_executor(None, server_done.wait, 30), 60)
        return first, second

    server_done = threading.Event()
    daemon = Daemon()
    stop_recording = daemon.stop_recording

    def stop_and_tell(recorder):
        stop_recording(recorder)
        server_done.set()

    daemon.stop_recording = stop_and_tell
    _, path, (first, second) = serve(tmp_path, body, daemon)
    assert first[0] == {"event": "started", "path": str(target), "duration_s": None}
    assert first[1]["event"] == "progress" and first[1]["frames"] == 3
    assert second[0]["event"] == "error" and "already running" in second[0]["message"]
    assert len(daemon.started) == 1 and daemon.started[0].done.is_set()
    assert not path.exists()  # close() removed the socket


def test_stop_ends_the_recording_with_a_done_event(tmp_path):
    target = tmp_path / "rec"

    async def body(server, path):
        return await talk(path, {"cmd": "record", "path": str(target), "duration_s": 5}, then=b'{"cmd": "stop"}\n')

    daemon, _, events = serve(tmp_path, body)
    assert events[0]["event"] == "started" and events[0]["duration_s"] == 5.0
    assert events[-1] == {"event": "done", **daemon.started[0].summary()}
    assert daemon.stopped and daemon.stopped[0] is daemon.started[0]


def test_a_daemon_that_stops_ends_the_recording_and_tells_the_client(tmp_path):
    daemon = None

    async def body(server, path):
        client = asyncio.create_task(talk(path, {"cmd": "record", "path": str(tmp_path / "rec")}))
        await asyncio.wait_for(daemon.recording.wait(), 30)
        await server.close()
        return await client

    daemon = Daemon()
    daemon_, _, events = serve(tmp_path, body, daemon)
    assert daemon_ is daemon and daemon.started[0].done.is_set()
    assert events[0]["event"] == "started" and events[-1]["event"] == "done"


def test_a_stale_socket_is_replaced_and_a_live_one_is_not_taken_over(tmp_path):
    path = tmp_path / "control.sock"
    stale = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    stale.bind(str(path))
    stale.close()  # left behind by a daemon that was killed: nobody answers

    async def main():
        first = ControlServer(path, Daemon().start_recording, Daemon().stop_recording)
        await first.start()
        try:
            second = ControlServer(path, Daemon().start_recording, Daemon().stop_recording)
            with pytest.raises(OSError, match="another daemon"):
                await second.start()
            assert oct(path.stat().st_mode & 0o777) == "0o660"
        finally:
            await first.close()

    asyncio.run(main())
    assert not path.exists()
