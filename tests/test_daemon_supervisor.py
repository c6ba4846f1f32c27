"""The worker supervisor with real spawned processes: back-off, the cap, and a daemon that keeps answering."""

from __future__ import annotations

import asyncio
import json
import logging
import os

from robotd.config import parse
from robotd.daemon.drivers import build_drivers, camera_model_from_config
from robotd.daemon.health import Counters
from robotd.daemon.service import Service
from robotd.daemon.supervisor import WorkerSupervisor
from robotd.daemon.worker import WorkerProcess, WorkerSpec
from robotd.loopback import free_port, loopback_config, open_session


def crash_at_once(spec, frames, results) -> None:
    """A worker's entry point that dies before it is ready (as one that cannot import OpenCV would)."""
    os._exit(3)


def crashing_worker(spec: WorkerSpec) -> WorkerProcess:
    return WorkerProcess(spec, target=crash_at_once)


def test_a_worker_that_keeps_dying_is_restarted_with_growing_delays_then_left_failed(caplog):
    spec = WorkerSpec("unused", 4, camera_model_from_config(parse({})), "keyframe", None)
    counters = Counters()
    started: list[int] = []

    def start(s: WorkerSpec) -> WorkerProcess:
        started.append(len(started))
        return crashing_worker(s)

    async def main() -> WorkerSupervisor:
        sup = WorkerSupervisor(lambda: spec, counters, on_pose=lambda r: None, start_worker=start,
                               max_failures=4, failure_window_s=600.0, backoff_s=0.01)  # fmt: skip
        sup.start()
        ready = await sup.wait_ready(120.0)
        assert not ready
        sup.close()
        return sup

    with caplog.at_level(logging.INFO, logger="robotd"):
        sup = asyncio.run(main())
    assert sup.failed is not None and "died 4 times" in sup.failed and "exit code 3" in sup.failed
    assert sup.problem() == ("failed", sup.failed)
    assert len(started) == 4 and counters.worker_restarts == 3  # no fifth start
    restarts = [r.args for r in caplog.records if "restarting it in" in r.getMessage()]
    assert [a[1] for a in restarts] == [0.01, 0.02, 0.04]  # doubling with each death in the window
    assert any(r.levelno == logging.ERROR and "flow worker failed" in r.getMessage() for r in caplog.records)


def hang_before_ready(spec, frames, results) -> None:
    """A worker's entry point that never gets ready nor exits (an import stuck on a failing SD card)."""
    import time

    time.sleep(600)


def test_a_restarted_worker_that_never_gets_ready_is_killed_and_counted(caplog):
    spec = WorkerSpec("unused", 4, camera_model_from_config(parse({})), "keyframe", None)
    counters = Counters()
    started: list[WorkerProcess] = []

    def start(s: WorkerSpec) -> WorkerProcess:  # the first dies at once, every restart hangs
        started.append(WorkerProcess(s, target=crash_at_once if not started else hang_before_ready))
        return started[-1]

    async def main() -> WorkerSupervisor:
        sup = WorkerSupervisor(lambda: spec, counters, on_pose=lambda r: None, start_worker=start,
                               max_failures=3, failure_window_s=600.0, backoff_s=0.01, ready_timeout_s=0.5)  # fmt: skip
        sup.start()
        assert not await sup.wait_ready(120.0)
        sup.close()
        return sup

    with caplog.at_level(logging.INFO, logger="robotd"):
        sup = asyncio.run(main())
    assert sup.failed is not None and "died 3 times" in sup.failed and "SIGKILL" in sup.failed
    assert len(started) == 3 and all(not w.process.is_alive() for w in started)  # none left hanging
    killed = [r for r in caplog.records if "not ready" in r.getMessage() and "killing it" in r.getMessage()]
    assert len(killed) == 2  # each restart, not the first start (the service waits for that one)


def test_a_daemon_whose_worker_fails_keeps_serving_health_and_status(short_drive):
    port = free_port()
    cfg = parse({"robot_id": "wf", "encoder": {"driver": "none"}, "illuminator": {"mock": True},
                 "control": {"socket": None}, "camera": {"replay_loops": 20},
                 "worker": {"max_failures": 2, "failure_window_s": 600},
                 "zenoh": loopback_config(connect=port)})  # fmt: skip
    with open_session(loopback_config(listen=port)) as session, build_drivers(cfg, replay=short_drive) as drivers:
        svc = Service(cfg, drivers=drivers, start_worker=crashing_worker)

        async def main() -> tuple[int, list[dict], dict]:
            loop = asyncio.get_running_loop()
            failed, arrived = asyncio.Event(), asyncio.Event()
            health: list[dict] = []

            def arrive(h: dict) -> None:
                health.append(h)
                arrived.set()
                if h["state"] == "failed":
                    failed.set()

            def on_health(sample) -> None:  # a zenoh thread: hand it to the loop
                loop.call_soon_threadsafe(arrive, json.loads(sample.payload.to_bytes()))

            sub = session.declare_subscriber("robotd/wf/health", on_health)
            run = asyncio.create_task(svc.run())
            await asyncio.wait_for(failed.wait(), 120)
            n = len(health)
            while len(health) < n + 2:  # the health loop goes on after the failure
                arrived.clear()
                await asyncio.wait_for(arrived.wait(), 30)
            replies = await loop.run_in_executor(None, lambda: list(session.get("robotd/wf/status", timeout=10.0)))
            status = json.loads(replies[0].ok.payload.to_bytes())
            svc.stop("test over")
            code = await asyncio.wait_for(run, 60)
            sub.undeclare()
            return code, health, status

        code, health, status = asyncio.run(main())
    assert code == 0 and svc.exit_reason == "test over"
    failed = [h for h in health if h["state"] == "failed"]
    assert failed and all("worker: died 2 times" in h["reason"] for h in failed)
    assert status["health"]["state"] == "failed" and "worker" in status["health"]["reason"]
    assert health[-1]["state"] == "stopped"
    assert svc.counters.worker_restarts == 1 and svc.counters.frames_processed == 0
