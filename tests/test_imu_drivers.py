"""The IMU drivers: I2cImu against a fake at the smbus2 boundary (a register map per chip), SerialImu fed by the
serial encoder over a real pty and pyserial's loop://.

The fake's registers are written out from the data sheets' register maps (addresses, byte order) rather than
from the driver's tables, and the expected readings from the data sheets' sensitivities.
"""

from __future__ import annotations

import errno
import itertools
import math
import os
import sys
import threading
import time

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from robotd.errors import EXIT_UNAVAILABLE, DeviceUnavailable
from robotd.hardware.encoder import SerialAce128, checksum, format_imu_line, format_line, parse_imu_line
from robotd.hardware.imu import Imu, SerialImu
from robotd.hardware.imu_i2c import I2cImu
from tests.callbacks import Samples

G = 9.80665
DEG = math.pi / 180


# -- a fake I²C bus at the smbus2 boundary ----------------------------------------------------------------------
class FakeChip:
    """One chip's 256 registers, with its WHO_AM_I, its reset, and its outputs.

    kind "mpu": MPU-6050 register map (RM-MPU-6000A): WHO_AM_I 0x75; PWR_MGMT_1 0x6B, bit 7 DEVICE_RESET, which
    leaves the chip asleep (0x40); outputs ACCEL_XOUT_H 0x3B … GYRO_ZOUT_L 0x48, high byte first, temperature at
    0x41. kind "st": LSM6DS3 register map: WHO_AM_I 0x0F; CTRL3_C 0x12, bit 0 SW_RESET (cleared by the chip,
    IF_INC set again); outputs OUTX_L_G 0x22 … OUTZ_H_XL 0x2D, low byte first.
    """

    def __init__(self, kind: str, who_am_i: int, *, extra: dict[int, int] | None = None) -> None:
        self.kind = kind
        self.who_am_i = who_am_i
        self.extra = dict(extra or {})
        self.regs = bytearray(256)
        self.writes: list[tuple[int, int]] = []
        self.raw = ((3, -2, 1), (0, 0, 8192))  # at rest: the gyro's offsets, gravity on z
        self.live = False  # like a measuring chip's noise: the gyro's x reading changes by one count each read
        self.power_on_reset()

    def power_on_reset(self) -> None:
        self.regs[:] = bytes(256)
        if self.kind == "mpu":
            self.regs[0x75] = self.who_am_i
            self.regs[0x6B] = 0x40  # SLEEP
        else:
            self.regs[0x0F] = self.who_am_i
            self.regs[0x12] = 0x04  # IF_INC
        for reg, value in self.extra.items():
            self.regs[reg] = value
        self.set_raw(*self.raw)

    def write(self, reg: int, value: int) -> None:
        self.writes.append((reg, value))
        mpu_reset = self.kind == "mpu" and reg == 0x6B and value & 0x80
        st_reset = self.kind == "st" and reg == 0x12 and value & 0x01
        if mpu_reset or st_reset:
            self.power_on_reset()
        else:
            self.regs[reg] = value

    def set_raw(self, gyro: tuple[int, int, int], accel: tuple[int, int, int]) -> None:
        self.raw = (gyro, accel)

        def put(reg_high: int, reg_low: int, v: int) -> None:
            self.regs[reg_high], self.regs[reg_low] = (v >> 8) & 0xFF, v & 0xFF

        if self.kind == "mpu":
            for k, v in enumerate(accel):
                put(0x3B + 2 * k, 0x3C + 2 * k, v)
            put(0x41, 0x42, 0)
            for k, v in enumerate(gyro):
                put(0x43 + 2 * k, 0x44 + 2 * k, v)
        else:
            for k, v in enumerate(gyro):
                put(0x23 + 2 * k, 0x22 + 2 * k, v)
            for k, v in enumerate(accel):
                put(0x29 + 2 * k, 0x28 + 2 * k, v)

    def written(self, reg: int) -> list[int]:
        return [v for r, v in self.writes if r == reg]


class FakeI2c:
    """The bus /dev/i2c-N with chips by address; factory() is the bus_factory. Every transfer wakes wait_for."""

    def __init__(self, chips: dict[int, FakeChip]) -> None:
        self.chips = chips
        self.cond = threading.Condition()
        self.buses: list[FakeSMBus] = []
        self.open_error: OSError | None = None
        self.gone = False  # the chip NACKs everything (unplugged, or a brown-out)
        self.fail_block_reads = 0  # that many burst reads fail, then all is well

    def factory(self, bus: int) -> FakeSMBus:
        with self.cond:
            self.cond.notify_all()
            if self.open_error is not None:
                raise self.open_error
            b = FakeSMBus(self, bus)
            self.buses.append(b)
            return b

    def wait_for(self, predicate, timeout: float = 30.0) -> bool:
        with self.cond:
            return self.cond.wait_for(predicate, timeout)


class FakeSMBus:
    """smbus2.SMBus's methods as the driver uses them, with smbus2's signatures and its OSError on a NACK."""

    def __init__(self, world: FakeI2c, bus: int) -> None:
        self.world, self.bus, self.closed = world, bus, False

    def _chip(self, i2c_addr: int) -> FakeChip:
        self.world.cond.notify_all()
        if self.closed:
            raise OSError(errno.EBADF, "Bad file descriptor")
        chip = self.world.chips.get(i2c_addr)
        if chip is None or self.world.gone:
            raise OSError(errno.EREMOTEIO, "Remote I/O error")
        return chip

    def read_byte_data(self, i2c_addr, register, force=None):
        with self.world.cond:
            return self._chip(i2c_addr).regs[register]

    def write_byte_data(self, i2c_addr, register, value, force=None):
        with self.world.cond:
            self._chip(i2c_addr).write(register, value)

    def read_i2c_block_data(self, i2c_addr, register, length, force=None):
        if length > 32:
            raise ValueError("Desired block length over 32 bytes")  # smbus2's I2C_SMBUS_BLOCK_MAX
        with self.world.cond:
            chip = self._chip(i2c_addr)
            if self.world.fail_block_reads > 0:
                self.world.fail_block_reads -= 1
                raise OSError(errno.EIO, "Input/output error")
            if chip.live:
                (gx, gy, gz), accel = chip.raw
                chip.set_raw((gx ^ 1, gy, gz), accel)
            return list(chip.regs[register : register + length])

    def close(self):
        self.closed = True


CHIPS = [  # name, kind, WHO_AM_I (register 0x75 for InvenSense, 0x0F for ST), an address it sits at
    ("MPU-6050", "mpu", 0x68, 0x68),
    ("MPU-6500", "mpu", 0x70, 0x69),
    ("MPU-9250", "mpu", 0x71, 0x68),
    ("LSM6DS3", "st", 0x69, 0x6A),
    ("LSM6DS3TR-C", "st", 0x6A, 0x6B),
    ("LSM6DSOX", "st", 0x6C, 0x6A),
]
CHIP_IDS = [c[0] for c in CHIPS]


def make(kind: str, who: int, at: int, **kw) -> tuple[FakeI2c, FakeChip, I2cImu]:
    chip = FakeChip(kind, who, extra={0x18: 0xE0} if kind == "st" else None)
    world = FakeI2c({at: chip})
    # The fake's outputs stand still unless chip.live, which the scaling tests cannot have: these tests do not
    # look for a chip whose outputs froze.
    kw.setdefault("stuck_after_s", None)
    imu = I2cImu(bus_factory=world.factory, **kw)
    return world, chip, imu


# -- I2cImu: detection, set-up, scaling -------------------------------------------------------------------------
@pytest.mark.parametrize(("name", "kind", "who", "address"), CHIPS, ids=CHIP_IDS)
def test_i2c_chip_is_found_by_who_am_i_at_its_address(name, kind, who, address):
    _, _, imu = make(kind, who, address)  # address None: 0x68, 0x69, 0x6A, 0x6B tried in turn
    try:
        assert imu.chip == name and imu.address == address
        assert isinstance(imu, Imu) and imu.problem is None and not imu.closed
    finally:
        imu.close()
    _, _, imu = make(kind, who, address, address=address)  # or asked for there
    imu.close()
    assert imu.chip == name


@pytest.mark.parametrize(("name", "kind", "who", "address"), [c for c in CHIPS if c[1] == "mpu"], ids=str)
def test_invensense_rate_filter_and_ranges_written_as_the_register_map_says(name, kind, who, address):
    _, chip, imu = make(kind, who, address, rate_hz=200.0, gyro_range_dps=500, accel_range_g=4)
    imu.close()
    assert chip.writes[0] == (0x6B, 0x80)  # PWR_MGMT_1: DEVICE_RESET first
    assert chip.regs[0x6B] == 0x01  # awake (SLEEP clear), clock from the PLL (CLKSEL = 1)
    assert chip.regs[0x6C] == 0x00  # PWR_MGMT_2: no axis in standby
    assert chip.regs[0x19] == 4  # SMPLRT_DIV: 1 kHz / (1 + 4) = 200 Hz
    assert chip.regs[0x1A] == 2  # CONFIG: DLPF_CFG 2 (94-98 Hz, under half of 200 Hz)
    assert chip.regs[0x1B] == 1 << 3  # GYRO_CONFIG: FS_SEL 1, ±500 °/s
    assert chip.regs[0x1C] == 1 << 3  # ACCEL_CONFIG: AFS_SEL 1, ±4 g
    if name == "MPU-6050":
        assert chip.written(0x1D) == []  # no ACCEL_CONFIG2 on the MPU-6050
    else:
        assert chip.regs[0x1D] == 2  # ACCEL_CONFIG2: A_DLPF_CFG 2, ACCEL_FCHOICE_B 0
    assert imu.rate_hz == 200.0 and imu.gyro_range_dps == 500 and imu.accel_range_g == 4


@pytest.mark.parametrize(
    ("rate", "gyro", "accel", "div", "dlpf", "fs_sel", "afs_sel", "rate_set", "gyro_set"),
    [
        (100.0, 2000, 16, 9, 3, 3, 3, 100.0, 2000),
        (1000.0, 250, 2, 0, 1, 0, 0, 1000.0, 250),
        (300.0, 1000, 8, 2, 2, 2, 2, 1000 / 3, 1000),  # the divider's rate at or above the one asked for
        (200.0, 125, 4, 4, 2, 0, 1, 200.0, 250),  # no ±125 °/s on an MPU: its smallest range, ±250
    ],
)
def test_invensense_other_rates_and_ranges(rate, gyro, accel, div, dlpf, fs_sel, afs_sel, rate_set, gyro_set):
    _, chip, imu = make("mpu", 0x68, 0x68, rate_hz=rate, gyro_range_dps=gyro, accel_range_g=accel)
    imu.close()
    assert (chip.regs[0x19], chip.regs[0x1A]) == (div, dlpf)
    assert (chip.regs[0x1B], chip.regs[0x1C]) == (fs_sel << 3, afs_sel << 3)
    assert imu.rate_hz == pytest.approx(rate_set) and imu.gyro_range_dps == gyro_set


@pytest.mark.parametrize(("name", "kind", "who", "address"), [c for c in CHIPS if c[1] == "st"], ids=str)
def test_st_rate_and_ranges_written_as_the_data_sheet_says(name, kind, who, address):
    _, chip, imu = make(kind, who, address, rate_hz=200.0, gyro_range_dps=500, accel_range_g=4)
    imu.close()
    assert chip.writes[0] == (0x12, 0x01)  # CTRL3_C: SW_RESET first
    assert chip.regs[0x12] == 0x44  # CTRL3_C: BDU and IF_INC
    assert chip.regs[0x10] == 0b0101_10_00  # CTRL1_XL: ODR_XL 0101 = 208 Hz, FS_XL 10 = ±4 g
    assert chip.regs[0x11] == 0b0101_01_00  # CTRL2_G: ODR_G 0101 = 208 Hz, FS_G 01 = ±500 °/s
    assert imu.rate_hz == 208.0
    if name == "LSM6DSOX":
        assert chip.regs[0x18] == 0xE2  # CTRL9_XL: I3C_disable set, the other bits kept
    else:
        assert chip.written(0x18) == []


@pytest.mark.parametrize(
    ("rate", "gyro", "accel", "ctrl1_xl", "ctrl2_g", "rate_set"),
    [
        (100.0, 125, 16, 0b0100_01_00, 0b0100_00_10, 104.0),  # 104 Hz; FS_125; FS_XL 01 = ±16 g
        (1000.0, 2000, 8, 0b1000_11_00, 0b1000_11_00, 1660.0),  # 1.66 kHz; ±2000 °/s; FS_XL 11 = ±8 g
        (50.0, 1000, 2, 0b0011_00_00, 0b0011_10_00, 52.0),  # 52 Hz; ±1000 °/s; FS_XL 00 = ±2 g
        (200.0, 250, 4, 0b0101_10_00, 0b0101_00_00, 208.0),
    ],
)
def test_st_other_rates_and_ranges(rate, gyro, accel, ctrl1_xl, ctrl2_g, rate_set):
    _, chip, imu = make("st", 0x69, 0x6A, rate_hz=rate, gyro_range_dps=gyro, accel_range_g=accel)
    imu.close()
    assert (chip.regs[0x10], chip.regs[0x11]) == (ctrl1_xl, ctrl2_g)
    assert imu.rate_hz == rate_set and imu.gyro_range_dps == gyro


# Data sheet sensitivities at ±500 °/s and ±4 g: MPU-6050 PS §6.1-6.2: 65.5 LSB/(°/s), 8192 LSB/g;
# LSM6DS3 / LSM6DSOX data sheets, table "Mechanical characteristics": 17.50 mdps/LSB, 0.122 mg/LSB.
SCALING = {
    "mpu": ((-655, 131, 6550), (-4096, 0, 8192), (-10.0, 2.0, 100.0), (-0.5, 0.0, 1.0)),
    "st": ((-400, 40, 4000), (-1000, 0, 8000), (-7.0, 0.7, 70.0), (-0.122, 0.0, 0.976)),
}


@pytest.mark.parametrize(("name", "kind", "who", "address"), CHIPS, ids=CHIP_IDS)
def test_i2c_readings_scaled_to_rad_s_and_m_s2_and_stamped_on_the_monotonic_clock(name, kind, who, address):
    world, chip, imu = make(kind, who, address, gyro_range_dps=500, accel_range_g=4)
    raw_gyro, raw_accel, dps, g = SCALING[kind]
    with world.cond:
        chip.set_raw(raw_gyro, raw_accel)
    samples = Samples()
    t0 = time.monotonic_ns()
    imu.start(samples)
    try:
        assert samples.wait_for(lambda s: len(s) >= 5)
    finally:
        imu.close()
    t1 = time.monotonic_ns()
    for s in samples.items:
        assert s.gyro == pytest.approx(tuple(d * DEG for d in dps), rel=1e-9)
        assert s.accel == pytest.approx(tuple(a * G for a in g), rel=1e-9)
    stamps = [s.t_ns for s in samples.items]
    assert all(b > a for a, b in itertools.pairwise(stamps))
    assert t0 <= stamps[0] and stamps[-1] <= t1
    assert imu.stats.samples == len(samples.items) and imu.stats.invalid == 0


def test_saturated_axes_are_invalid_until_the_reading_is_back_in_range():
    world, chip, imu = make("mpu", 0x68, 0x68)
    with world.cond:
        chip.set_raw((0, 32767, 0), (0, 0, 8192))  # gyro y at the end of its range
    samples = Samples()
    imu.start(samples)
    try:
        assert world.wait_for(lambda: imu.stats.invalid >= 3)
        assert samples.items == []
        with world.cond:
            chip.set_raw((0, 0, 0), (-32768, 0, 8192))  # now accel x
            invalid = imu.stats.invalid
        assert world.wait_for(lambda: imu.stats.invalid >= invalid + 3)
        assert samples.items == []
        with world.cond:
            chip.set_raw((0, 100, 0), (0, 0, 8192))
        assert samples.wait_for(lambda s: len(s) >= 1)
        assert samples.items[0].gyro[1] == pytest.approx(100 / 65.5 * DEG)
    finally:
        imu.close()
    assert imu.stats.reconnects == 0 and imu.problem is None


# -- I2cImu: faults ---------------------------------------------------------------------------------------------
def test_a_single_bus_error_is_counted_and_reading_goes_on():
    world, _, imu = make("st", 0x6C, 0x6A)
    samples = Samples()
    imu.start(samples)
    try:
        assert samples.wait_for(lambda s: len(s) >= 2)
        with world.cond:
            world.fail_block_reads = 1
        assert samples.wait_for(lambda s: imu.stats.invalid == 1 and len(s) >= 5)
    finally:
        imu.close()
    assert imu.stats.reconnects == 0 and imu.problem is None and len(world.buses) == 1


def test_repeated_bus_errors_set_the_problem_and_the_bus_is_reopened_and_the_chip_set_up_again():
    world, chip, imu = make("mpu", 0x68, 0x68, reopen_after_errors=3, reopen_max_s=0.2)
    samples = Samples()
    imu.start(samples)
    try:
        assert samples.wait_for(lambda s: len(s) >= 3)
        with world.cond:
            world.gone = True  # unplugged: every transfer is NACKed
            chip.power_on_reset()  # and it forgets its settings
        assert world.wait_for(lambda: imu.stats.reconnects >= 1 and len(world.buses) >= 2)
        problem = imu.problem
        assert problem is not None and "MPU-6050" in problem and "0x68" in problem and "/dev/i2c-1" in problem
        assert "\n" not in problem and imu.stats.invalid >= 3
        resets = chip.written(0x6B).count(0x80)
        with world.cond:
            n = len(samples.items)
            world.gone = False
        assert samples.wait_for(lambda s: len(s) >= n + 3)
        assert imu.problem is None
    finally:
        imu.close()
    assert chip.written(0x6B).count(0x80) == resets + 1  # reset and set up again on reopening
    assert chip.regs[0x19] == 4 and chip.regs[0x1B] == 0x08 and chip.regs[0x6B] == 0x01
    assert all(b.closed for b in world.buses)  # the old bus handles were closed, the last one by close()


def test_a_chip_reset_by_a_power_dip_without_bus_errors_is_found_and_set_up_again():
    # A dip shorter than reopen_after_errors failed transfers: the chip answers again, but as after power-on: an
    # MPU asleep with every output register 0 (RM-MPU-6000A: reset value 0x00 but PWR_MGMT_1 0x40), an ST chip
    # powered down; its outputs no longer change. It must not pass for a robot standing still.
    chip = FakeChip("mpu", 0x68)
    world = FakeI2c({0x68: chip})
    with world.cond:
        chip.set_raw((10, -20, 30), (100, 200, 8192))
        chip.live = True
    imu = I2cImu(bus_factory=world.factory, reopen_max_s=0.2)  # the default stuck_after_s
    samples = Samples()
    imu.start(samples)
    try:
        assert samples.wait_for(lambda s: len(s) >= 3)
        with world.cond:
            chip.live = False
            chip.raw = ((0, 0, 0), (0, 0, 0))
            chip.power_on_reset()
            resets = chip.written(0x6B).count(0x80)
            n = len(samples.items)
        assert world.wait_for(lambda: imu.stats.reconnects >= 1 and chip.written(0x6B).count(0x80) > resets
                              and chip.regs[0x6B] == 0x01, timeout=10)  # fmt: skip
        problem = imu.problem
        assert problem is not None and "MPU-6050 at 0x68 on /dev/i2c-1" in problem and "\n" not in problem
        assert imu.stats.invalid > 0
        # Its reset state (every output 0) never reached the callback as a reading.
        assert all(any(s.gyro) or any(s.accel) for s in samples.items)
        with world.cond:  # set up again, it measures again
            chip.set_raw((12, -20, 30), (100, 200, 8192))
            chip.live = True
        assert samples.wait_for(lambda s: len(s) >= n + 3 and imu.problem is None)
    finally:
        imu.close()


def test_a_chip_whose_outputs_stay_frozen_keeps_the_problem_and_is_set_up_again_each_time():
    chip = FakeChip("st", 0x6C, extra={0x18: 0xE0})
    world = FakeI2c({0x6A: chip})
    with world.cond:
        chip.set_raw((40, -40, 400), (0, 0, 8000))  # and never live: the same reading every time
    imu = I2cImu(bus_factory=world.factory, reopen_max_s=0.2, stuck_after_s=0.05)  # 20 readings at 200 Hz
    samples = Samples()
    imu.start(samples)
    try:
        # Reset (CTRL3_C SW_RESET) and set up at start, and again each time it is found stuck.
        assert world.wait_for(lambda: imu.stats.reconnects >= 2 and chip.written(0x12).count(0x01) >= 3, timeout=10)
        assert "the same reading" in imu.problem
    finally:
        imu.close()
    assert len(samples.items) == 19  # the first 19 could be a chip standing still; none after
    assert imu.stats.invalid >= 21


def test_a_bus_that_cannot_be_reopened_keeps_the_problem_until_it_can():
    world, _, imu = make("mpu", 0x68, 0x68, reopen_after_errors=2, reopen_max_s=0.2)
    samples = Samples()
    imu.start(samples)
    try:
        assert samples.wait_for(lambda s: len(s) >= 1)
        with world.cond:
            world.open_error = FileNotFoundError(errno.ENOENT, "No such file or directory")
            world.gone = True
        assert world.wait_for(lambda: imu.problem is not None and "cannot reopen /dev/i2c-1" in imu.problem)
        with world.cond:
            world.open_error = None
            world.gone = False
            n = len(samples.items)
        assert samples.wait_for(lambda s: len(s) > n and imu.problem is None)
    finally:
        imu.close()


def assert_one_line(e: pytest.ExceptionInfo, *parts: str) -> None:
    msg = str(e.value)
    assert "\n" not in msg and e.value.exit_code == EXIT_UNAVAILABLE
    for p in parts:
        assert p in msg, (p, msg)


def test_no_device_on_the_bus_is_one_line_naming_imu_address():
    world = FakeI2c({})
    with pytest.raises(DeviceUnavailable) as e:
        I2cImu(bus_factory=world.factory)
    assert_one_line(e, "imu.address", "0x68, 0x69, 0x6A, 0x6B", "/dev/i2c-1")
    with pytest.raises(DeviceUnavailable) as e:
        I2cImu(3, 0x6B, bus_factory=world.factory)
    assert_one_line(e, "imu.address", "0x6B", "/dev/i2c-3", "i2cdetect -y 3")
    assert "0x68" not in str(e.value)
    assert all(b.closed for b in world.buses)


def test_an_unsupported_who_am_i_is_rejected_naming_what_answered():
    world = FakeI2c({0x68: FakeChip("mpu", 0x12)})  # e.g. an ICM-20602, or a real-time clock at 0x68
    with pytest.raises(DeviceUnavailable) as e:
        I2cImu(bus_factory=world.factory)
    assert_one_line(e, "imu.address", "0x68", "0x12", "MPU-6050", "LSM6DSOX")
    assert all(b.closed for b in world.buses)


def test_a_missing_or_forbidden_bus_is_one_line_naming_imu_bus():
    world = FakeI2c({0x68: FakeChip("mpu", 0x68)})
    world.open_error = FileNotFoundError(errno.ENOENT, "No such file or directory")
    with pytest.raises(DeviceUnavailable) as e:
        I2cImu(bus_factory=world.factory)
    assert_one_line(e, "imu.bus", "/dev/i2c-1", "raspi-config")
    world.open_error = PermissionError(errno.EACCES, "Permission denied")
    with pytest.raises(DeviceUnavailable) as e:
        I2cImu(bus_factory=world.factory)
    assert_one_line(e, "imu.bus", "i2c group")


def test_smbus2_missing_is_one_line(monkeypatch):
    monkeypatch.setitem(sys.modules, "smbus2", None)  # import smbus2 now raises ImportError
    with pytest.raises(DeviceUnavailable) as e:
        I2cImu()
    assert_one_line(e, "imu.driver", "smbus2")


def test_the_default_bus_factory_is_smbus2(monkeypatch):
    import smbus2

    world = FakeI2c({0x69: FakeChip("mpu", 0x70)})
    monkeypatch.setattr(smbus2, "SMBus", world.factory)
    imu = I2cImu(1)
    imu.close()
    assert imu.chip == "MPU-6500" and world.buses[0].bus == 1


def test_closing_the_i2c_imu_joins_its_thread_and_closes_the_bus():
    world, _, imu = make("st", 0x6A, 0x6B)
    before = set(threading.enumerate())
    samples = Samples()
    imu.start(samples)
    mine = [t for t in threading.enumerate() if t not in before]
    assert [t.name for t in mine] == ["imu-i2c"]
    assert samples.wait_for(lambda s: s)
    imu.close()
    assert imu.closed and not any(t.is_alive() for t in mine) and world.buses[-1].closed
    imu.close()  # idempotent
    _, _, never_started = make("mpu", 0x68, 0x68)
    never_started.close()
    never_started.close()
    assert never_started.closed


# -- SerialImu over the serial encoder's port ---------------------------------------------------------------------
def imu_line_body(body: bytes) -> bytes:
    """A line with a correct checksum around any body (for lines whose fields are wrong)."""
    return b"$" + body + f"*{checksum(body):02X}\r\n".encode("ascii")


def test_imu_line_format_and_parse():
    line = format_imu_line(7, (0.0012, -0.0003, 0.052), (0.12, -0.05, 9.80665))
    assert line.startswith(b"$IMU,7,0.001200,-0.000300,0.052000,0.120000,-0.050000,9.806650*") and line.endswith(
        b"\r\n"
    )
    seq, gyro, accel = parse_imu_line(line)
    assert (
        seq == 7 and gyro == pytest.approx((0.0012, -0.0003, 0.052)) and accel == pytest.approx((0.12, -0.05, 9.80665))
    )
    assert parse_imu_line(line.replace(b"9.806650", b"9.806651")) is None  # checksum no longer matches
    assert parse_imu_line(imu_line_body(b"IMU,1,1e-3,0,0,0,0,9.8")) == (1, (0.001, 0.0, 0.0), (0.0, 0.0, 9.8))
    for body in [b"IMU,1,0,0,0,0,0", b"IMU,1,0,0,0,0,0,0,0", b"IMU,x,0,0,0,0,0,0", b"IMU,70000,0,0,0,0,0,0",
                 b"IMU,1,nan,0,0,0,0,0", b"IMU,1,inf,0,0,0,0,0", b"IMU,1,1e999,0,0,0,0,0", b"IMU,1,1_0,0,0,0,0,0",
                 b"IMU,1, 1,0,0,0,0,0", b"ACE,1,0,0,0,0,0,0", b"IMU,-1,0,0,0,0,0,0"]:  # fmt: skip
        assert parse_imu_line(imu_line_body(body)) is None, body


class WatchedImu(SerialImu):
    """A SerialImu that tells the test when its port went away (no callback announces it)."""

    def __init__(self, **kw) -> None:
        super().__init__(**kw)
        self.port_lost = threading.Event()

    def _port_lost(self) -> None:
        super()._port_lost()
        self.port_lost.set()


def test_serial_imu_over_a_pty_mixed_with_encoder_lines():
    master, slave = os.openpty()
    port = os.ttyname(slave)
    now = [0]
    imu = WatchedImu(stale_after_s=0.5, clock=lambda: now[0])
    enc = SerialAce128(port, reopen_max_s=0.2, imu=imu)
    assert isinstance(imu, Imu)
    imu_samples, enc_samples = Samples(), Samples()
    imu.start(imu_samples)
    enc.start(enc_samples)
    t0 = time.monotonic_ns()
    try:
        assert enc.connected.wait(5)
        assert imu.problem is None  # just opened: not silent for long yet
        readings = [((0.01, -0.02, 0.5), (0.1, 0.2, 9.8)), ((0.0, 0.0, -0.25), (-1.5, 0.0, 9.7)),
                    ((1e-4, 2e-4, 3e-4), (0.0, 0.0, 9.80665))]  # fmt: skip
        os.write(master, format_line(0, 10))
        os.write(master, format_imu_line(0, *readings[0]))
        os.write(master, format_line(1, 11))
        os.write(master, format_imu_line(1, *readings[1]))
        os.write(master, format_imu_line(2, *readings[1]).replace(b"*", b"0*"))  # bad checksum
        os.write(master, imu_line_body(b"IMU,3,0.1,0.2,zz,0,0,9.8"))  # good checksum, bad field
        os.write(master, format_imu_line(5, *readings[2]))  # seq 2 and 3 arrived broken, 4 never came
        os.write(master, format_line(2, 12))
        # Lines are read in order: the encoder's last sample comes after every IMU line was handled.
        assert enc_samples.wait_for(lambda s: len(s) == 3)
        assert [s.position for s in enc_samples.items] == [10, 11, 12]
        assert len(imu_samples.items) == 3
        for s, (gyro, accel) in zip(imu_samples.items, readings, strict=True):
            assert s.gyro == pytest.approx(gyro, abs=1e-6) and s.accel == pytest.approx(accel, abs=1e-6)
        stamps = [s.t_ns for s in imu_samples.items]
        assert t0 <= stamps[0] <= stamps[1] <= stamps[2] <= time.monotonic_ns()
        assert imu.stats.samples == 3 and imu.stats.invalid == 2 and imu.stats.lost == 3
        assert enc.stats.bad_lines == 0 and enc.stats.lost_lines == 0 and enc.stats.invalid == 0  # its own
        assert imu.problem is None

        now[0] += 10**9  # a second without an $IMU line, the port open
        assert "no valid $IMU line" in imu.problem and port in imu.problem
        os.write(master, format_imu_line(6, *readings[0]))
        os.write(master, format_line(3, 13))
        assert enc_samples.wait_for(lambda s: len(s) == 4)
        assert imu.problem is None and imu.stats.lost == 3

        os.close(master)  # the port vanishes
        master = None
        assert imu.port_lost.wait(30)
        assert imu.stats.reconnects >= 1
    finally:
        enc.close()
        imu.close()
        if master is not None:
            os.close(master)
        os.close(slave)


def test_serial_imu_problem_when_the_port_is_down_or_nothing_feeds_it():
    imu = SerialImu()
    assert "encoder.driver: serial" in imu.problem  # no serial encoder carries its lines
    SerialAce128("/nonexistent/ttyACM9", imu=imu)  # never started: its port is not open
    assert "/nonexistent/ttyACM9" in imu.problem and "not open" in imu.problem
    with pytest.raises(ValueError, match="already"):
        SerialAce128("loop://", imu=imu)


def test_imu_lines_without_a_serial_imu_are_skipped_and_corrupt_ones_counted():
    enc = SerialAce128("loop://")
    samples = Samples()
    enc.start(samples)
    try:
        assert enc.connected.wait(5)
        enc._serial.write(format_imu_line(0, (0, 0, 0), (0, 0, 9.8)))
        enc._serial.write(format_imu_line(1, (0, 0, 0), (0, 0, 9.8)).replace(b"9.8", b"9.9"))
        enc._serial.write(format_line(0, 42))
        assert samples.wait_for(lambda s: s)
        assert enc.stats.bad_lines == 1 and samples.items[0].position == 42
    finally:
        enc.close()


@settings(max_examples=300, deadline=None)
@given(st.binary(max_size=120))
def test_random_bytes_never_raise_out_of_the_imu_line_parser(data):
    assert parse_imu_line(data) is None or len(parse_imu_line(data)) == 3
    assert parse_imu_line(b"$IMU," + data) is None or len(parse_imu_line(b"$IMU," + data)) == 3


@settings(max_examples=200, deadline=None)
@given(st.integers(0, 65535), st.lists(st.floats(-1e4, 1e4, allow_nan=False), min_size=6, max_size=6))
def test_imu_lines_round_trip(seq, values):
    parsed = parse_imu_line(format_imu_line(seq, values[:3], values[3:]))
    assert parsed is not None and parsed[0] == seq
    assert (*parsed[1], *parsed[2]) == pytest.approx(values, abs=1e-6)


def test_random_bytes_among_imu_lines_never_stop_the_poller():
    import numpy as np

    rng = np.random.default_rng(12)
    imu = SerialImu()
    enc = SerialAce128("loop://", imu=imu)
    samples = Samples()
    imu.start(samples)
    enc.start(lambda s: None)
    try:
        assert enc.connected.wait(5)
        for k in range(200):
            enc._serial.write(b"$IMU," + bytes(rng.integers(0, 256, int(rng.integers(1, 60)), dtype=np.uint8)))
            if k % 10 == 0:
                enc._serial.write(b"\r\n" + format_imu_line(k, (0.0, 0.0, 0.1), (0.0, 0.0, 9.8)))
        enc._serial.write(b"\r\n" + format_imu_line(9999, (0.0, 0.0, 0.7), (0.0, 0.0, 9.8)))
        assert samples.wait_for(lambda s: s and s[-1].gyro[2] == pytest.approx(0.7))
        assert enc._thread.is_alive() and imu.stats.invalid > 0
    finally:
        enc.close()
        imu.close()
