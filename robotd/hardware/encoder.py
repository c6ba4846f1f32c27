"""Wheel encoder drivers: the ACE-128 on eight GPIO inputs, a microcontroller on a serial line, and a replay.

Every driver is an `Encoder` (the Protocol below): it runs its own thread and hands each sample to a
callback as EncoderSample(t_ns, position), with t_ns from time.monotonic_ns() — CLOCK_MONOTONIC, the clock
libcamera's SensorTimestamp uses — so frames and wheel share one time line (replay keeps the recording's own
times). Invalid readings are counted, never passed on. robotd.estimator.wheel turns positions into metres.

Serial line protocol (one line per reading, ASCII, NMEA-style checksum):

    $ACE,<seq>,<position>*<XX>\\r\\n

seq counts readings modulo 65536 (gaps reveal lost lines), position is 0…127 (255 marks an invalid code the
microcontroller read), XX is the XOR of every byte between '$' and '*' as two hex digits. Lines that do not
parse or whose checksum fails are counted and skipped; when the port vanishes the driver reopens it with
back-off.

The same line may carry the microcontroller's IMU (docs/imu.md), with the same checksum rule and its own seq:

    $IMU,<seq>,<gx>,<gy>,<gz>,<ax>,<ay>,<az>*<XX>\\r\\n

angular rate in rad/s and specific force in m/s², in the IMU's own axes, as decimal numbers. SerialAce128
hands these lines to the SerialImu it was given (robotd/hardware/imu.py), stamped on arrival like its own;
without one, well-formed $IMU lines are skipped and corrupt ones counted as bad lines.
"""

from __future__ import annotations

import contextlib
import logging
import math
import re
import threading
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING, Protocol, runtime_checkable

from robotd.hardware import ace128
from robotd.hardware.driver_thread import DriverThread

if TYPE_CHECKING:
    from robotd.hardware.imu import SerialImu

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class EncoderSample:
    t_ns: int
    position: int  # 0 … counts_per_rev-1


@dataclass
class EncoderStats:
    samples: int = 0
    invalid: int = 0  # readings that are not a valid code (or out of range)
    bad_lines: int = 0  # serial lines that did not parse or failed the checksum
    lost_lines: int = 0  # serial sequence gaps
    reconnects: int = 0


SampleCallback = Callable[[EncoderSample], None]


@runtime_checkable
class Encoder(Protocol):
    """What the daemon needs of a wheel encoder driver.

    start() runs the driver's own thread, which calls callback with every sample; close() stops it (idempotent).
    `problem` is None while the driver works, else one sentence for health (e.g. a serial port that is gone).
    """

    stats: EncoderStats
    closed: bool

    @property
    def problem(self) -> str | None: ...

    def start(self, callback: SampleCallback) -> None: ...

    def close(self) -> None: ...


class EncoderThread(DriverThread):
    """An encoder driver's thread (its life is DriverThread's): _run() calls _emit for each sample until _stop is
    set; _release() gives the device back."""

    name = "encoder"

    def __init__(self) -> None:
        super().__init__()
        self.stats = EncoderStats()

    def _emit(self, t_ns: int, position: int) -> None:
        self.stats.samples += 1
        if self._callback is not None:
            self._callback(EncoderSample(t_ns, position))

    def __enter__(self):
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


class GpioAce128(EncoderThread):
    """The ACE-128 wired to eight GPIO inputs (P1…P8 in `pins`), polled at poll_hz through gpiozero.

    The contacts close to ground, so the inputs use pull-ups and read active-low. A sample is passed on when
    the position changes, and every heartbeat_s while it does not, so a standing robot is seen as standing.
    """

    name = "encoder-gpio"

    def __init__(
        self, pins: Sequence[int], *, poll_hz: float = 500.0, heartbeat_s: float = 0.05, pin_factory=None
    ) -> None:
        super().__init__()
        from gpiozero import DigitalInputDevice

        if len(pins) != 8:
            raise ValueError(f"the ACE-128 has 8 contacts; got {len(pins)} pins")
        self._inputs: list[DigitalInputDevice] = []
        try:
            for p in pins:
                self._inputs.append(DigitalInputDevice(p, pull_up=True, pin_factory=pin_factory))
        except Exception:  # no GPIO here, or a pin in use: release the ones already claimed
            self._release()
            raise
        self._period = 1.0 / poll_hz
        self._heartbeat_ns = int(heartbeat_s * 1e9)

    def read_position(self) -> int:
        return ace128.decode(ace128.reading_from_bits([d.value for d in self._inputs]))

    def _run(self) -> None:
        last, last_t = None, 0
        next_t = time.monotonic()
        while not self._stop.is_set():
            pos = self.read_position()
            now = time.monotonic_ns()
            if pos == ace128.INVALID:
                self.stats.invalid += 1
            elif pos != last or now - last_t >= self._heartbeat_ns:
                self._emit(now, pos)
                last, last_t = pos, now
            next_t += self._period
            delay = next_t - time.monotonic()
            if delay > 0:
                self._stop.wait(delay)
            else:
                next_t = time.monotonic()  # fell behind (a busy core): do not try to catch up in a burst

    def _release(self) -> None:
        for d in self._inputs:
            d.close()


def checksum(body: bytes) -> int:
    c = 0
    for b in body:
        c ^= b
    return c


def format_line(seq: int, position: int) -> bytes:
    """A protocol line, as the microcontroller sends it (for fakes and tests)."""
    body = f"ACE,{seq % 65536},{position}".encode("ascii")
    return b"$" + body + f"*{checksum(body):02X}\r\n".encode("ascii")


def _checked_body(line: bytes) -> bytes | None:
    """What lies between '$' and '*' in a line whose checksum is right, else None."""
    line = line.strip()
    if not line.startswith(b"$") or b"*" not in line:
        return None
    body, _, tail = line[1:].rpartition(b"*")
    if len(tail) != 2 or not all(c in b"0123456789abcdefABCDEF" for c in tail):
        return None
    return body if int(tail, 16) == checksum(body) else None


def parse_line(line: bytes) -> tuple[int, int] | None:
    """(seq, position) of a well-formed line with a correct checksum, else None."""
    body = _checked_body(line)
    if body is None:
        return None
    try:
        tag, seq, pos = body.split(b",")
        if tag != b"ACE":
            return None
        return int(seq), int(pos)
    except ValueError:
        return None


IMU_PREFIX = b"$IMU,"
_SEQ = re.compile(rb"[0-9]{1,5}")
_NUMBER = re.compile(rb"[-+]?([0-9]+\.?[0-9]*|\.[0-9]+)([eE][-+]?[0-9]{1,3})?")

Vector = tuple[float, float, float]


def format_imu_line(seq: int, gyro: Sequence[float], accel: Sequence[float]) -> bytes:
    """An $IMU line, as the microcontroller sends it (for fakes and tests): rad/s and m/s², six decimals."""
    fields = ",".join(f"{v:.6f}" for v in (*gyro, *accel))
    body = f"IMU,{seq % 65536},{fields}".encode("ascii")
    return b"$" + body + f"*{checksum(body):02X}\r\n".encode("ascii")


def parse_imu_line(line: bytes) -> tuple[int, Vector, Vector] | None:
    """(seq, gyro, accel) of a well-formed $IMU line with a correct checksum, else None.

    Seven fields after the tag: seq 0…65535, then six finite decimal numbers (an exponent is allowed)."""
    body = _checked_body(line)
    if body is None:
        return None
    parts = body.split(b",")
    if len(parts) != 8 or parts[0] != b"IMU" or not _SEQ.fullmatch(parts[1]):
        return None
    seq = int(parts[1])
    if seq > 65535 or not all(_NUMBER.fullmatch(p) for p in parts[2:]):
        return None
    v = [float(p) for p in parts[2:]]
    if not all(math.isfinite(x) for x in v):  # 1e999 parses as inf
        return None
    return seq, (v[0], v[1], v[2]), (v[3], v[4], v[5])


def _low_latency(port) -> bool:
    """Asks the port's driver for low latency (Linux's ASYNC_LOW_LATENCY, which pyserial sets): an FTDI adapter
    then hands on what it has after 1 ms instead of its default 16. Lines are stamped when they arrive, so every
    millisecond the adapter holds them is latency in the wheel's stamps (docs/calibration.md, "The encoder's
    latency"). True if the driver took it; a pty, loop:// or a non-Linux port cannot, and that is fine (pyserial
    raises ValueError for a Linux driver without it, NotImplementedError on macOS and the BSDs)."""
    set_mode = getattr(port, "set_low_latency_mode", None)
    if set_mode is None:
        return False
    try:
        set_mode(True)
    except (ValueError, OSError, NotImplementedError) as e:
        log.debug("encoder: %s has no low-latency mode (%s)", port.port, e)
        return False
    return True


class SerialAce128(EncoderThread):
    """ACE-128 readings from a microcontroller on a serial line (any pyserial URL: /dev/ttyACM0, loop://).

    A port that is absent (at start or later) is reopened with back-off; meanwhile `problem` says so and the
    daemon goes on with the flow alone. Given `imu`, the port's $IMU lines feed it (it shares the port's fate);
    the encoder's thread runs both.
    """

    name = "encoder-serial"

    def __init__(
        self, port: str, *, baudrate: int = 115200, reopen_max_s: float = 5.0, imu: SerialImu | None = None
    ) -> None:
        super().__init__()
        self.port, self.baudrate = port, baudrate
        self._reopen_max_s = reopen_max_s
        self._serial = None
        self.low_latency: bool | None = None  # whether the port's driver took ASYNC_LOW_LATENCY; None: never opened
        self._why_closed = "not opened yet"
        self.connected = threading.Event()
        self.imu = imu
        if imu is not None:
            imu._attach(self)

    @property
    def problem(self) -> str | None:
        if self.connected.is_set():
            return None
        return f"serial port {self.port} is not open ({self._why_closed}); reopening it"

    def _open(self):
        import serial

        port = serial.serial_for_url(self.port, baudrate=self.baudrate, timeout=0.1)
        try:
            self.low_latency = _low_latency(port)
        except BaseException:
            port.close()  # not left open behind a retry that opens it again
            raise
        return port

    def _run(self) -> None:
        import serial

        backoff = 0.1
        last_seq = None
        told = False  # one log line per outage, not one per retry
        while not self._stop.is_set():
            if self._serial is None:
                try:
                    self._serial = self._open()
                except (serial.SerialException, OSError) as e:
                    self._why_closed = str(e) or type(e).__name__
                    if not told:
                        log.warning("encoder: cannot open serial port %s (%s); retrying (check encoder.port)",
                                    self.port, self._why_closed)  # fmt: skip
                        told = True
                    self._stop.wait(backoff)
                    backoff = min(self._reopen_max_s, backoff * 2)
                    continue
                if self.imu is not None:
                    self.imu._port_opened()  # before connected: the IMU's silence is timed from here
                self.connected.set()
                if told:
                    log.info("encoder: serial port %s is open again", self.port)
                else:
                    log.info("encoder: reading serial port %s%s", self.port,
                             " (low-latency mode)" if self.low_latency else "")  # fmt: skip
                told = False
                backoff = 0.1
            try:
                line = self._serial.readline()
            except (serial.SerialException, OSError, TypeError) as e:
                # The port vanished (USB unplugged, EOF): reopen it when it comes back.
                self._why_closed = f"it went away: {e}" if str(e) else "it went away"
                log.warning("encoder: serial port %s went away; reopening it", self.port)
                told = True
                self._drop_port()
                self.stats.reconnects += 1
                if self.imu is not None:
                    self.imu._port_lost()
                continue
            if not line:
                continue
            now = time.monotonic_ns()
            if line.startswith(IMU_PREFIX):
                if self.imu is not None:
                    self.imu.feed_line(line, now)  # counts its own bad lines
                elif parse_imu_line(line) is None:
                    self.stats.bad_lines += 1
                continue
            parsed = parse_line(line)
            if parsed is None:
                self.stats.bad_lines += 1
                continue
            seq, pos = parsed
            if last_seq is not None and seq != (last_seq + 1) % 65536:
                self.stats.lost_lines += (seq - last_seq - 1) % 65536
            last_seq = seq
            if not 0 <= pos < ace128.COUNTS_PER_REV:
                self.stats.invalid += 1
                continue
            self._emit(now, pos)

    def _drop_port(self) -> None:
        self.connected.clear()
        if self._serial is not None:
            with contextlib.suppress(Exception):
                self._serial.close()
        self._serial = None

    def _release(self) -> None:
        self._drop_port()


class ReplayEncoder(EncoderThread):
    """A recording's encoder.csv played in real time at its own timestamps.

    origin() gives the CLOCK_MONOTONIC time at which the replay began (the replay camera's, read when the
    encoder starts, after the camera has opened), so frames and wheel stay in step.
    """

    name = "encoder-replay"

    def __init__(self, t_ns, positions, *, rec_t0_ns: int, origin: Callable[[], int], loops: int = 1,
                 period_ns: int = 0) -> None:  # fmt: skip
        super().__init__()
        self._t = [int(t) for t in t_ns]
        self._p = [int(p) for p in positions]
        self._rec_t0, self._origin = rec_t0_ns, origin
        self._loops, self._period = loops, period_ns  # as the replay camera's, so both stay in step

    def _run(self) -> None:
        mono_t0 = self._origin()
        # A pass begins at its first frame or its first sample, whichever is earlier (`robotd record` writes
        # with the first frame the samples since the frame before it), and lasts one period.
        start = min(self._rec_t0, self._t[0]) if self._t else self._rec_t0
        for k in range(self._loops):
            shift = k * self._period
            for t, p in zip(self._t, self._p, strict=True):
                if k < self._loops - 1 and t - start >= self._period:
                    break  # the next pass's first sample is due before it: that pass starts there
                due = mono_t0 + (t + shift - self._rec_t0)
                delay = (due - time.monotonic_ns()) / 1e9
                if delay > 0 and self._stop.wait(delay):
                    return
                if self._stop.is_set():
                    return
                self._emit(t + shift, p)
