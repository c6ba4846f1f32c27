"""The IMU on the Raspberry Pi's I²C bus through smbus2: InvenSense MPU-6050/6500/9250 and ST LSM6DS3/LSM6DS3TR-C/
LSM6DSOX, told apart by their WHO_AM_I register.

I2cImu finds the chip at `address` (or at the first of 0x68, 0x69, 0x6A, 0x6B that holds a supported one), resets
it, sets the output data rate, the low-pass filter and both full-scale ranges, then reads gyro and accelerometer in
one burst per sample from its own thread at rate_hz, stamped with time.monotonic_ns() taken right after the read
(CLOCK_MONOTONIC, the frames' clock), converted to rad/s and m/s² in the chip's own axes.

Faults, as the serial encoder's (robotd/hardware/encoder.py): a chip that cannot be found or set up when the
daemon starts is fatal — DeviceUnavailable (exit 69), one line naming the config key (imu.bus, imu.address,
imu.driver) — as a GPIO pin or the LED that will not open: an I²C chip is wired, not plugged, so its absence at
start is a wiring or configuration fault that waiting does not mend (docs/daemon.md: a device that will not open
at start stops the daemon with one line; systemd's Restart=on-failure tries again). Once running, every failed
bus transfer counts in stats.invalid; reopen_after_errors of them in a row set `problem` (naming the chip, the
address and the bus) and the bus is reopened and the chip found and set up again, with back-off from 0.1 s
doubling to reopen_max_s, counted in stats.reconnects; `problem` is None again with the first good reading.
A reading with any axis at the end of its range (raw +32767 or -32768, saturated) counts as invalid.

A chip can also come back from a power dip shorter than those transfers: it answers, but as after power-on — an
MPU asleep with every output register 0, an ST chip powered down — and its outputs no longer change. So a reading
with all six axes 0 (the reset state: a measuring chip always sees gravity and noise) counts as invalid, and the
same reading stuck_after_s long (at least STUCK_MIN_READS in a row; a measuring chip's noise changes some axis
from one reading to the next, and its rate is at least the reading rate) sets `problem` and the chip is found
and set up again as above; readings that stay the same after that are invalid, and it is set up again each
stuck_after_s, until a reading differs.

Sources of the registers and constants (each table below names its own):
  [K-INV] Linux drivers/iio/imu/inv_mpu6050/inv_mpu_iio.h and inv_mpu_core.c (raspberrypi/linux);
  [DS-MPU] InvenSense MPU-6000/MPU-6050 Product Specification PS-MPU-6000A, §6.1-6.2 (sensitivities);
  [K-ST] Linux drivers/iio/imu/st_lsm6dsx/st_lsm6dsx_core.c (raspberrypi/linux);
  [AF-ST] Adafruit_CircuitPython_LSM6DS, adafruit_lsm6ds/__init__.py, lsm6ds33.py, lsm6ds3trc.py, lsm6dsox.py.
"""

from __future__ import annotations

import contextlib
import errno
import logging
import math
import struct
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any, ClassVar

from robotd.errors import DeviceUnavailable
from robotd.estimator.imu import ImuSample
from robotd.hardware.driver_thread import DriverThread
from robotd.hardware.imu import ImuStats

log = logging.getLogger(__name__)

STANDARD_GRAVITY = 9.80665  # m/s² per g
DEG = math.pi / 180.0
DEFAULT_ADDRESSES = (0x68, 0x69, 0x6A, 0x6B)  # MPU: 0x68/0x69 (AD0 low/high); LSM6DS: 0x6A/0x6B (SA0 low/high)
SATURATED = (32767, -32768)

GYRO_RANGES_DPS = (125, 250, 500, 1000, 2000)
ACCEL_RANGES_G = (2, 4, 8, 16)


@dataclass(frozen=True)
class ChipSettings:
    """What a chip was set to: its output data rate and ranges, and the scale of one raw count."""

    rate_hz: float
    gyro_range_dps: int
    accel_range_g: int
    gyro_rad_s_per_lsb: float
    accel_m_s2_per_lsb: float


class _Family:
    """A register-compatible family of chips: how to find one, set it up, and read it."""

    WHO_AM_I: ClassVar[int]
    CHIPS: ClassVar[dict[int, str]]  # WHO_AM_I value → chip name

    def configure(self, bus, address: int, chip: str, rate_hz: float, gyro_dps: int, accel_g: int) -> ChipSettings:
        raise NotImplementedError

    def read(self, bus, address: int) -> tuple[int, int, int, int, int, int] | None:
        """Raw (gx, gy, gz, ax, ay, az) counts in one burst, or None if the transfer came back short."""
        raise NotImplementedError


class InvenSense(_Family):
    """MPU-6050 / MPU-6500 / MPU-9250 (and MPU-9255), sharing the MPU-6050's register map for what is used here."""

    # [K-INV] inv_mpu_iio.h: INV_MPU6050_REG_WHOAMI 117 (0x75) and the *_WHOAMI_VALUE defines. 0x68 is also the
    # MPU-6000 and MPU-9150, which the kernel drives with the MPU-6050's register set.
    WHO_AM_I = 0x75
    CHIPS: ClassVar[dict[int, str]] = {0x68: "MPU-6050", 0x70: "MPU-6500", 0x71: "MPU-9250", 0x73: "MPU-9255"}
    HAS_ACCEL_CONFIG_2: ClassVar[frozenset[str]] = frozenset({"MPU-6500", "MPU-9250", "MPU-9255"})
    # [K-INV] inv_mpu_iio.h register addresses.
    SMPLRT_DIV = 0x19
    CONFIG = 0x1A  # DLPF_CFG in bits 2:0
    GYRO_CONFIG = 0x1B  # FS_SEL in bits 4:3 (INV_MPU6050_GYRO_CONFIG_FSR_SHIFT 3); FCHOICE_B (6500+) 1:0 = 0
    ACCEL_CONFIG = 0x1C  # AFS_SEL in bits 4:3 (INV_MPU6050_ACCL_CONFIG_FSR_SHIFT 3)
    ACCEL_CONFIG_2 = 0x1D  # MPU-6500 and later: the accelerometer's own DLPF (INV_MPU6500_REG_ACCEL_CONFIG_2)
    ACCEL_XOUT_H = 0x3B  # INV_MPU6050_REG_RAW_ACCEL: accel x,y,z, temperature, gyro x,y,z; 16 bit big-endian
    PWR_MGMT_1 = 0x6B
    PWR_MGMT_2 = 0x6C
    H_RESET = 0x80  # INV_MPU6050_BIT_H_RESET
    CLK_PLL = 0x01  # INV_CLK_PLL in CLKSEL (bits 2:0), SLEEP (0x40) clear: awake
    POWER_UP_S = 0.1  # INV_MPU6050_POWER_UP_TIME 100 ms, after the reset
    INTERNAL_HZ = 1000  # INV_MPU6050_INTERNAL_FREQ_HZ: the sample-rate divider's base while the DLPF is on
    # [K-INV] inv_mpu6050_set_lpf(): the first filter whose rate bound the sample rate reaches (bandwidth below
    # half the rate: no aliasing); the values are enum inv_mpu6050_filter_e (DLPF_CFG 1…6).
    DLPF_BY_RATE = ((400, 1), (200, 2), (90, 3), (40, 4), (20, 5), (10, 6))
    DLPF_SLOWEST = 6
    # [K-INV] enum inv_mpu6050_fsr_e / inv_mpu6050_accl_fs_e for the codes; [DS-MPU] §6.1 and §6.2 for the
    # sensitivities: 131, 65.5, 32.8, 16.4 LSB/(°/s) and 16384, 8192, 4096, 2048 LSB/g.
    GYRO_FS: ClassVar[dict[int, tuple[int, float]]] = {250: (0, 131.0), 500: (1, 65.5), 1000: (2, 32.8),
                                                        2000: (3, 16.4)}  # fmt: skip
    ACCEL_FS: ClassVar[dict[int, tuple[int, float]]] = {2: (0, 16384.0), 4: (1, 8192.0), 8: (2, 4096.0),
                                                         16: (3, 2048.0)}  # fmt: skip

    def configure(self, bus, address: int, chip: str, rate_hz: float, gyro_dps: int, accel_g: int) -> ChipSettings:
        bus.write_byte_data(address, self.PWR_MGMT_1, self.H_RESET)
        time.sleep(self.POWER_UP_S)
        bus.write_byte_data(address, self.PWR_MGMT_1, self.CLK_PLL)
        bus.write_byte_data(address, self.PWR_MGMT_2, 0x00)  # every axis of both sensors on
        # INV_MPU6050_FIFO_RATE_TO_DIVIDER: rate = 1 kHz / (1 + divider), at least the rate asked for.
        divider = min(255, max(0, int(self.INTERNAL_HZ // rate_hz) - 1))
        rate = self.INTERNAL_HZ / (divider + 1)
        dlpf = next((cfg for hz, cfg in self.DLPF_BY_RATE if rate >= hz), self.DLPF_SLOWEST)
        bus.write_byte_data(address, self.CONFIG, dlpf)
        if chip in self.HAS_ACCEL_CONFIG_2:
            bus.write_byte_data(address, self.ACCEL_CONFIG_2, dlpf)  # as inv_mpu6050_set_lpf_regs()
        bus.write_byte_data(address, self.SMPLRT_DIV, divider)
        # No ±125 °/s on these chips: the smallest range that holds the one asked for.
        gyro_range = min(r for r in self.GYRO_FS if r >= gyro_dps)
        fs_sel, lsb_per_dps = self.GYRO_FS[gyro_range]
        afs_sel, lsb_per_g = self.ACCEL_FS[accel_g]
        bus.write_byte_data(address, self.GYRO_CONFIG, fs_sel << 3)
        bus.write_byte_data(address, self.ACCEL_CONFIG, afs_sel << 3)
        return ChipSettings(rate, gyro_range, accel_g, DEG / lsb_per_dps, STANDARD_GRAVITY / lsb_per_g)

    def read(self, bus, address: int):
        data = bus.read_i2c_block_data(address, self.ACCEL_XOUT_H, 14)
        if len(data) != 14:
            return None
        ax, ay, az, _temp, gx, gy, gz = struct.unpack(">7h", bytes(data))
        return gx, gy, gz, ax, ay, az


class StLsm6ds(_Family):
    """ST LSM6DS3 / LSM6DS3TR-C / LSM6DSOX, whose control and output registers agree for what is used here."""

    # [K-ST] ST_LSM6DSX_REG_WHOAMI_ADDR 0x0f and .wai of st_lsm6dsx_sensor_settings: 0x69 LSM6DS3 (and LSM6DS3H;
    # [AF-ST] lsm6ds33.py: LSM6DS33), 0x6a LSM6DSL/LSM6DSM/ISM330DLC ([AF-ST] lsm6ds3trc.py: LSM6DS3TR-C),
    # 0x6c LSM6DSO/LSM6DSOX.
    WHO_AM_I = 0x0F
    CHIPS: ClassVar[dict[int, str]] = {0x69: "LSM6DS3", 0x6A: "LSM6DS3TR-C", 0x6C: "LSM6DSOX"}
    # [K-ST] odr_table / fs_table registers and [AF-ST] __init__.py's register constants.
    CTRL1_XL = 0x10  # ODR_XL bits 7:4, FS_XL bits 3:2
    CTRL2_G = 0x11  # ODR_G bits 7:4, FS_G bits 3:2, FS_125 bit 1
    CTRL3_C = 0x12  # BDU bit 6, IF_INC bit 2, SW_RESET bit 0
    CTRL9_XL = 0x18  # LSM6DSOX: I3C_disable bit 1 ([AF-ST] lsm6dsox.py sets it)
    OUTX_L_G = 0x22  # gyro x,y,z then accel x,y,z (OUTX_L_A 0x28); 16 bit little-endian
    SW_RESET = 0x01
    BDU = 0x40  # block data update: the two bytes of an axis come from one sample
    IF_INC = 0x04  # the address increments in a burst read (its reset value, written again with BDU)
    I3C_DISABLE = 0x02
    RESET_POLLS = 50  # [AF-ST] reset(): SW_RESET is polled until the chip clears it, 1 ms apart
    # [AF-ST] Rate: ODR codes 1…8 for 12.5…1660 Hz ([K-ST] lists 13…416 Hz as 1…6); the first at least the rate.
    ODR: ClassVar[tuple[tuple[float, int], ...]] = ((12.5, 1), (26.0, 2), (52.0, 3), (104.0, 4), (208.0, 5),
                                                     (416.0, 6), (833.0, 7), (1660.0, 8))  # fmt: skip
    # [K-ST] fs_table and [AF-ST] _add_gyro_ranges / _add_accel_ranges: (FS code, FS_125 bit, sensitivity)
    # in mdps/LSB and mg/LSB.
    GYRO_FS: ClassVar[dict[int, tuple[int, int, float]]] = {125: (0, 1, 4.375), 250: (0, 0, 8.75),
                                                             500: (1, 0, 17.5), 1000: (2, 0, 35.0),
                                                             2000: (3, 0, 70.0)}  # fmt: skip
    ACCEL_FS: ClassVar[dict[int, tuple[int, float]]] = {2: (0, 0.061), 4: (2, 0.122), 8: (3, 0.244),
                                                         16: (1, 0.488)}  # fmt: skip

    def configure(self, bus, address: int, chip: str, rate_hz: float, gyro_dps: int, accel_g: int) -> ChipSettings:
        bus.write_byte_data(address, self.CTRL3_C, self.SW_RESET)
        for _ in range(self.RESET_POLLS):
            if not bus.read_byte_data(address, self.CTRL3_C) & self.SW_RESET:
                break
            time.sleep(0.001)
        else:
            raise OSError(errno.EIO, "the chip did not finish its software reset")
        bus.write_byte_data(address, self.CTRL3_C, self.BDU | self.IF_INC)
        if chip == "LSM6DSOX":
            ctrl9 = bus.read_byte_data(address, self.CTRL9_XL)
            bus.write_byte_data(address, self.CTRL9_XL, ctrl9 | self.I3C_DISABLE)
        rate, odr = next(((hz, code) for hz, code in self.ODR if hz >= rate_hz), self.ODR[-1])
        fs_g, fs_125, mdps = self.GYRO_FS[gyro_dps]
        fs_xl, mg = self.ACCEL_FS[accel_g]
        bus.write_byte_data(address, self.CTRL1_XL, odr << 4 | fs_xl << 2)
        bus.write_byte_data(address, self.CTRL2_G, odr << 4 | fs_g << 2 | fs_125 << 1)
        return ChipSettings(rate, gyro_dps, accel_g, mdps / 1000.0 * DEG, mg / 1000.0 * STANDARD_GRAVITY)

    def read(self, bus, address: int):
        data = bus.read_i2c_block_data(address, self.OUTX_L_G, 12)
        if len(data) != 12:
            return None
        return struct.unpack("<6h", bytes(data))


FAMILIES: tuple[_Family, ...] = (InvenSense(), StLsm6ds())  # InvenSense first: see _identify
SUPPORTED = ", ".join(name for f in FAMILIES for name in f.CHIPS.values())
# Settling after the set-up, before the first reading is used: the kernel waits 60-70 ms for an MPU's gyro
# ([K-INV] INV_MPU6050_GYRO_STARTUP_TIME, INV_MPU6500_GYRO_STARTUP_TIME); the same bound serves the ST chips,
# whose turn-on time was not looked up.
SETTLE_S = 0.1
# A reading that stays exactly the same this long is a chip that stopped measuring (see the module's docstring).
STUCK_AFTER_S = 1.0
STUCK_MIN_READS = 20


def _hex(a: int) -> str:
    return f"0x{a:02X}"


def _identify(bus, address: int) -> tuple[_Family, str] | tuple[None, str] | None:
    """The supported chip at address: (family, name); (None, what it answered) for another device; None if
    nothing answers. The MPU's WHO_AM_I (0x75) is asked first: an MPU's register 0x0F holds a factory self-test
    trim that could look like an ST WHO_AM_I, while an ST chip's 0x75 is no identity (a user offset, 0 at reset,
    on the newer ones)."""
    answers = []
    for family in FAMILIES:
        try:
            value = bus.read_byte_data(address, family.WHO_AM_I)
        except OSError:
            if not answers:
                return None  # nothing at this address
            continue
        if value in family.CHIPS:
            return family, family.CHIPS[value]
        answers.append(f"register {_hex(family.WHO_AM_I)} = {_hex(value)}")
    return None, ", ".join(answers)


def _smbus2() -> Callable[[int], Any]:
    try:
        from smbus2 import SMBus
    except ImportError:
        raise DeviceUnavailable(
            "imu.driver: i2c needs the Python package smbus2, which is not installed (a dependency of robotd: "
            "reinstall robotd, or pip install smbus2)"
        ) from None
    return SMBus


class I2cImu(DriverThread):
    """An MPU-6050/6500/9250 or LSM6DS3/LSM6DS3TR-C/LSM6DSOX on /dev/i2c-<bus>, read in a thread at rate_hz.

    The constructor opens the bus, finds the chip and sets it up; one that is not there raises DeviceUnavailable
    naming the config key (fatal at start, see the module's docstring); later faults are counted, put in
    `problem`, and the bus reopened with back-off. After the constructor: `chip` (e.g. "MPU-6050"), `address`,
    `rate_hz` (the chip's output data rate: the nearest it has at or above the one asked for), `gyro_range_dps`
    and `accel_range_g` (as set: ±125 °/s on an MPU becomes ±250, its smallest). bus_factory(bus) returns an
    smbus2.SMBus-like object (read_byte_data, write_byte_data, read_i2c_block_data, close); default smbus2.SMBus.
    """

    name = "imu-i2c"

    def __init__(
        self,
        bus: int = 1,
        address: int | None = None,
        rate_hz: float = 200.0,
        gyro_range_dps: int = 500,
        accel_range_g: int = 4,
        *,
        bus_factory: Callable[[int], Any] | None = None,
        reopen_after_errors: int = 5,
        reopen_max_s: float = 5.0,
        stuck_after_s: float | None = STUCK_AFTER_S,
    ) -> None:
        if gyro_range_dps not in GYRO_RANGES_DPS:
            raise ValueError(f"gyro_range_dps must be one of {GYRO_RANGES_DPS}; got {gyro_range_dps}")
        if accel_range_g not in ACCEL_RANGES_G:
            raise ValueError(f"accel_range_g must be one of {ACCEL_RANGES_G}; got {accel_range_g}")
        if not rate_hz > 0:
            raise ValueError(f"rate_hz must be positive; got {rate_hz}")
        super().__init__()
        self.stats = ImuStats()
        self.bus_number = bus
        self.device = f"/dev/i2c-{bus}"
        self._factory = bus_factory if bus_factory is not None else _smbus2()
        self._asked = (rate_hz, gyro_range_dps, accel_range_g)
        self._period = 1.0 / rate_hz
        self._reopen_after = max(1, reopen_after_errors)
        self._reopen_max_s = reopen_max_s
        # Readings in a row that are all the same before the chip counts as stuck; None: never.
        self._stuck_reads = (None if stuck_after_s is None
                             else max(STUCK_MIN_READS, math.ceil(stuck_after_s * rate_hz)))  # fmt: skip
        self._problem: str | None = None
        self._bus = self._open_at_start()
        try:
            self.address, self._family, self.chip = self._find(address)
            try:
                self._setup()
            except OSError as e:
                raise DeviceUnavailable(
                    f"imu.address: the {self.chip} at {_hex(self.address)} on {self.device} stopped answering while "
                    f"being set up ({_why(e)}); check its wiring and power"
                ) from None
        except BaseException:
            self._close_bus()
            raise
        log.info("imu: %s at %s on %s, %g Hz, ±%d °/s, ±%d g", self.chip, _hex(self.address), self.device,
                 self.rate_hz, self.gyro_range_dps, self.accel_range_g)  # fmt: skip

    # -- start-up ---------------------------------------------------------------------------------------------------
    def _open_at_start(self):
        try:
            return self._factory(self.bus_number)
        except FileNotFoundError:
            raise DeviceUnavailable(
                f"imu.bus: {self.device} does not exist; enable I²C (sudo raspi-config nonint do_i2c 0, or "
                f"dtparam=i2c_arm=on in config.txt, then reboot) or set imu.bus"
            ) from None
        except PermissionError:
            raise DeviceUnavailable(
                f"imu.bus: no permission to open {self.device}; add the daemon's user to the i2c group"
            ) from None
        except OSError as e:
            raise DeviceUnavailable(f"imu.bus: cannot open {self.device} ({_why(e)})") from None

    def _find(self, address: int | None) -> tuple[int, _Family, str]:
        candidates: Sequence[int] = DEFAULT_ADDRESSES if address is None else (address,)
        others = []
        for a in candidates:
            found = _identify(self._bus, a)
            if found is None:
                continue
            family, what = found
            if family is not None:
                return a, family, what
            others.append(f"{_hex(a)} ({what})")
        where = ", ".join(_hex(a) for a in candidates)
        if others:
            raise DeviceUnavailable(
                f"imu.address: no supported IMU on {self.device}: the device at {'; '.join(others)} is none of "
                f"{SUPPORTED}" + (" (set imu.address if the IMU is elsewhere)" if address is None else "")
            )
        hint = "set imu.address" if address is None else "check imu.address"
        raise DeviceUnavailable(
            f"imu.address: no device answered at {where} on {self.device}; check the wiring (SDA GPIO 2, SCL GPIO "
            f"3, 3.3 V, GND) and power, or {hint} (i2cdetect -y {self.bus_number} lists what answers)"
        )

    def _setup(self) -> None:
        rate_hz, gyro, accel = self._asked
        s = self._family.configure(self._bus, self.address, self.chip, rate_hz, gyro, accel)
        self.rate_hz, self.gyro_range_dps, self.accel_range_g = s.rate_hz, s.gyro_range_dps, s.accel_range_g
        self._gyro_scale, self._accel_scale = s.gyro_rad_s_per_lsb, s.accel_m_s2_per_lsb
        time.sleep(SETTLE_S)

    # -- the Imu protocol -----------------------------------------------------------------------------------------
    @property
    def problem(self) -> str | None:
        return self._problem

    def _release(self) -> None:
        self._close_bus()

    def __enter__(self) -> I2cImu:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # -- the thread -----------------------------------------------------------------------------------------------
    def _where(self) -> str:
        return f"{self.chip} at {_hex(self.address)} on {self.device}"

    def _run(self) -> None:
        failures = 0
        last_raw, same = None, 0  # the last reading, and how many in a row before it were the same
        next_t = time.monotonic()
        while not self._stop.is_set():
            if self._bus is None:
                self._reopen()
                failures = 0
                next_t = time.monotonic()
                continue
            try:
                raw = self._family.read(self._bus, self.address)
            except OSError as e:
                self.stats.invalid += 1
                failures += 1
                if failures >= self._reopen_after:
                    self._problem = (f"{self._where()} does not answer ({_why(e)}); reopening the bus "
                                     "(check the wiring, imu.bus and imu.address)")  # fmt: skip
                    log.warning("imu: %s", self._problem)
                    self._close_bus()
                    self.stats.reconnects += 1
                    continue
            else:
                t_ns = time.monotonic_ns()
                failures = 0
                if raw is not None and raw == last_raw:
                    same += 1
                elif raw is not None:
                    last_raw, same = raw, 0
                n = self._stuck_reads
                if n is not None and same + 1 >= n:  # kept across setting up again: it must change to count
                    self.stats.invalid += 1
                    if (same + 1) % n == 0:
                        if self._problem is None:
                            log.warning("imu: %s gives the same reading %d times in a row; setting it up again",
                                        self._where(), n)  # fmt: skip
                        self._problem = (f"{self._where()} gives the same reading over and over: it no longer "
                                         "measures (a power dip resets it); setting it up again")  # fmt: skip
                        self._close_bus()
                        self.stats.reconnects += 1
                        continue
                elif raw is None or not any(raw) or any(v in SATURATED for v in raw):
                    self.stats.invalid += 1  # short, the reset state (all 0), or saturated
                else:
                    self._emit(t_ns, raw)
            next_t += self._period
            delay = next_t - time.monotonic()
            if delay > 0:
                self._stop.wait(delay)
            else:
                next_t = time.monotonic()  # fell behind (a busy core): no burst to catch up

    def _emit(self, t_ns: int, raw: Sequence[int]) -> None:
        if self._problem is not None:
            log.info("imu: %s answers again", self._where())
            self._problem = None
        g, a = self._gyro_scale, self._accel_scale
        gx, gy, gz, ax, ay, az = raw
        self.stats.samples += 1
        if self._callback is not None:
            self._callback(ImuSample(t_ns, (gx * g, gy * g, gz * g), (ax * a, ay * a, az * a)))

    def _reopen(self) -> None:
        """Reopens the bus, checks the chip is still the one found at start and sets it up again (it may have
        lost power, and with it its settings), with back-off; returns when done or stopping."""
        backoff = 0.1
        while not self._stop.wait(backoff):
            backoff = min(self._reopen_max_s, backoff * 2)
            try:
                bus = self._factory(self.bus_number)
            except OSError as e:
                self._problem = f"cannot reopen {self.device} ({_why(e)}); retrying"
                continue
            self._bus = bus
            try:
                found = _identify(bus, self.address)
                if found is not None and found[0] is self._family and found[1] == self.chip:
                    self._setup()
                    return
                what = "nothing answers" if found is None else f"it answers as {found[1]}"
                self._problem = (f"{self._where()} is gone ({what}); retrying (check the wiring, imu.bus "
                                 "and imu.address)")  # fmt: skip
            except OSError as e:
                self._problem = f"{self._where()} failed while being set up again ({_why(e)}); retrying"
            self._close_bus()

    def _close_bus(self) -> None:
        bus, self._bus = self._bus, None
        if bus is not None:
            with contextlib.suppress(Exception):
                bus.close()


def _why(e: OSError) -> str:
    return e.strerror or str(e) or type(e).__name__
