"""The statistics of `bench --daemon`'s jitter probe and latency windows, on synthetic series (no timing here)."""

from __future__ import annotations

import array
import struct

import numpy as np
import pytest

from robotd.bench.daemon import _read_probe, coincident, jitter_stats, pose_lag, spread, table

MS = 1_000_000
S = 1_000_000_000


def _series(seconds: int, late_ms: dict[int, float], base_ms: float = 0.1) -> tuple[np.ndarray, np.ndarray]:
    """One wake-up a millisecond for `seconds` from t = 10 s, each `base_ms` late except those in `late_ms`."""
    n = seconds * 1000
    t = 10 * S + np.arange(n, dtype=np.int64) * MS
    late = np.full(n, round(base_ms * MS), dtype=np.int64)
    for i, ms in late_ms.items():
        late[i] = round(ms * MS)
    return t, late


def test_whole_run_figures_and_the_count_per_30_s() -> None:
    # 60 s, three wake-ups over 5 ms (one in second 2, two in second 40) and one of exactly 5 ms, which is not over.
    t, late = _series(60, {2_500: 7.0, 40_100: 12.0, 40_200: 6.0, 50_000: 5.0})
    st = jitter_stats(t, late, 10 * S, 70 * S)
    assert st["samples"] == 60_000
    assert st["duration_s"] == 60.0
    assert st["p50_ms"] == pytest.approx(0.1)
    assert st["p99_ms"] == pytest.approx(0.1)
    assert st["max_ms"] == pytest.approx(12.0)
    assert st["over_5ms"] == 3
    assert st["over_5ms_per_30s"] == pytest.approx(1.5)


def test_the_distribution_of_1_s_windows() -> None:
    # Second k (of 10) has its 1000 wake-ups late by k ms for the last 20 of them: its p99 is k ms.
    t, late = _series(10, {})
    for k in range(10):
        late[k * 1000 + 980 : (k + 1) * 1000] = k * MS
    st = jitter_stats(t, late, 10 * S, 20 * S)
    w = st["window_p99_ms"]
    assert w["windows"] == 10
    assert w["median"] == pytest.approx(4.5)
    assert w["p90"] == pytest.approx(8.1)
    assert w["max"] == pytest.approx(9.0)


def test_only_the_asked_span_and_whole_windows_count() -> None:
    t, late = _series(10, {500: 50.0, 9_900: 30.0})
    # From 11 s to 15.5 s: the 50 ms wake-up at 10.5 s and the 30 ms one at 19.9 s are outside.
    st = jitter_stats(t, late, 11 * S, 15 * S + S // 2)
    assert st["samples"] == 4_501
    assert st["max_ms"] == pytest.approx(0.1)
    assert st["over_5ms"] == 0
    assert st["window_p99_ms"]["windows"] == 4  # the half second at the end is not a whole window


def test_an_empty_span() -> None:
    t, late = _series(2, {})
    assert jitter_stats(t, late, 100 * S, 101 * S)["samples"] == 0
    assert spread([]) == {"median": None, "p90": None, "max": None, "windows": 0}


def test_slow_daemon_windows_that_the_probe_saw_too() -> None:
    t, late = _series(10, {3_400: 9.0})  # the probe woke 9 ms late at 13.4 s
    ends = [(10 + k) * S for k in range(1, 11)]  # health at 11 s … 20 s, each covering the second before it
    p99 = [1.0] * 10
    p99[3] = 8.0  # the window (13 s, 14 s]: the probe was late in it too
    p99[7] = 6.0  # (17 s, 18 s]: the daemon alone
    p99[0] = 5.0  # not over
    assert coincident(ends, p99, t, late) == {"windows_over_5ms": 2, "of_which_probe_over_too": 1}


def test_pose_lag_is_counted_beyond_the_fastest_pose() -> None:
    capture = np.arange(100, dtype=np.int64) * 8 * MS + 123  # recording clock
    offset = 5 * S  # unknown to the bench
    lag = np.full(100, 2 * MS)
    lag[10] = MS  # the fastest pose
    lag[50] = 21 * MS
    lg = pose_lag(capture + offset + lag, capture)
    assert lg["poses"] == 100
    assert lg["p50_ms"] == pytest.approx(1.0)
    assert lg["max_ms"] == pytest.approx(20.0)
    assert pose_lag([], []) == {}


def test_the_probe_file_reads_back(tmp_path) -> None:
    # The layout _probe writes: start time and count, then ms since the start and overshoot ns, native int32.
    t0 = 7 * S + 12_345
    t_ms, late = array.array("i", [1, 2, 4]), array.array("i", [40_000, 2_000_000, 123])
    path = tmp_path / "probe.bin"
    with open(path, "wb") as f:
        f.write(struct.pack("=qq", t0, 3))
        t_ms.tofile(f)
        late.tofile(f)
    t, ov = _read_probe(path)
    assert t.tolist() == [t0 + MS, t0 + 2 * MS, t0 + 4 * MS]
    assert ov.tolist() == [40_000, 2_000_000, 123]


def test_the_table_puts_the_probe_beside_the_daemon() -> None:
    t, late = _series(30, {1_000: 6.0})
    row = {
        "recording": "drive",
        "frames_published": 3600,
        "frames_dropped": 0,
        "latency_ms_p50_median": 2.5,
        "latency_ms_p99_median": 4.0,
        "latency_ms_p99_p90": 6.0,
        "latency_ms_p99_worst": 9.5,
        "latency_windows": 30,
        "latency_slow_windows": {"windows_over_5ms": 4, "of_which_probe_over_too": 1},
        "pose_lag_ms": {"p50_ms": 0.5, "p99_ms": 3.0, "max_ms": 8.0, "poses": 3600},
        "jitter_probe": {**jitter_stats(t, late, 10 * S, 40 * S), "sched": "other nice 0 cpus 0,1"},
        "cpu_share_of_one_core": 0.4,
        "rss_mb_peak": 120.0,
    }
    out = table([row])
    assert "| drive | 3600 (0) | 2.5 | 4 / 6 / 9.5 | 4 of 30 (1) | 0.5 / 3 / 8 | 0.1 / 0.1 / 6 |" in out
    assert "| 1 (1 in 30.0 s) |" in out
    assert "other nice 0 cpus 0,1" in out


def test_a_daemon_that_published_nothing_is_a_row_saying_so():
    row = {"recording": "r", "frames_published": 0, "exit_code": 69, "error": "the daemon published no pose"}
    text = table([row])
    assert "| r | the daemon published no pose (exit 69) |" in text and "–" in text
