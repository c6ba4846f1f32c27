"""worker_main driven in the test process through real multiprocessing Pipes."""

from __future__ import annotations

import gc
import multiprocessing as mp
import signal
import threading

from robotd.daemon.worker import WorkerSpec, worker_main


def run_worker(spec: WorkerSpec, messages: list) -> list:
    """worker_main on this thread (it sets a signal handler, which only the main thread may), fed messages from
    another thread (they may fill the pipe); a reader thread empties the result pipe meanwhile so the worker
    never blocks on it. After the last message the worker meets EOF: it must end, not hang."""
    frames_rx, frames_tx = mp.Pipe(duplex=False)
    results_rx, results_tx = mp.Pipe(duplex=False)
    replies: list = []

    def feed() -> None:
        for m in messages:
            frames_tx.send(m)
        frames_tx.close()

    def read() -> None:
        try:
            while True:
                replies.append(results_rx.recv())
        except EOFError:
            pass

    threads = [threading.Thread(target=feed), threading.Thread(target=read)]
    for t in threads:
        t.start()
    sigint = signal.getsignal(signal.SIGINT)
    try:
        worker_main(spec, frames_rx, results_tx)
    finally:
        signal.signal(signal.SIGINT, sigint)
        gc.unfreeze()
        results_tx.close()
        for t in threads:
            t.join(timeout=60)
    assert not any(t.is_alive() for t in threads)
    return replies
