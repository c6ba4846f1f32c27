"""`robotd doctor`'s checks of what surrounds the devices: Zenoh opens, the control socket's directory, the systemd
unit's user and groups."""

from __future__ import annotations

import grp
import os
import pwd
import stat
from dataclasses import dataclass
from pathlib import Path

from robotd.config import Config
from robotd.errors import ConfigError
from robotd.offline.doctor_report import FAIL, PASS, SKIP, Report

# The installed unit, else the checkout's.
UNIT_FILES = (Path("/etc/systemd/system/robotd.service"),
              Path(__file__).resolve().parents[2] / "systemd/robotd.service")  # fmt: skip


def check_zenoh(report: Report, cfg: Config) -> None:
    from robotd.zenoh_config import describe, from_section

    try:
        import zenoh

        session = zenoh.open(from_section(cfg.zenoh))
    except ConfigError as e:
        report.add("zenoh opens", FAIL, str(e))
        return
    except Exception as e:
        report.add("zenoh opens", FAIL, f"cannot open a session: {describe(e)}",
                   "check zenoh.connect/listen endpoints and that the router is running")  # fmt: skip
        return
    try:
        zid = str(session.info.zid())
    finally:
        session.close()
    mode = cfg.zenoh.get("mode", "peer")
    report.add("zenoh opens", PASS, f"a {mode} session ({zid}), closed again")


@dataclass(frozen=True)
class Unit:
    """What the systemd unit says about the daemon's user and its directories."""

    path: Path | None
    user: str = "robotd"
    groups: tuple[str, ...] = ()
    runtime_directory: str | None = None

    @classmethod
    def read(cls, path: Path | None = None) -> Unit:
        for p in (path,) if path is not None else UNIT_FILES:
            if p is not None and p.is_file():
                keys: dict[str, str] = {}
                for line in p.read_text(encoding="utf-8").splitlines():
                    k, sep, v = line.strip().partition("=")
                    if sep and not k.startswith("#"):
                        keys[k.strip()] = v.strip()
                return cls(p, keys.get("User", "robotd"), tuple(keys.get("SupplementaryGroups", "").split()),
                           keys.get("RuntimeDirectory"))  # fmt: skip
        return cls(None)


def _writable_by(path: Path, user: pwd.struct_passwd | None) -> bool:
    if user is None:
        return os.access(path, os.W_OK | os.X_OK)
    st = path.stat()
    if user.pw_uid == 0:
        return True
    if st.st_uid == user.pw_uid:
        return bool(st.st_mode & stat.S_IWUSR and st.st_mode & stat.S_IXUSR)
    groups = {g.gr_gid for g in grp.getgrall() if user.pw_name in g.gr_mem} | {user.pw_gid}
    if st.st_gid in groups:
        return bool(st.st_mode & stat.S_IWGRP and st.st_mode & stat.S_IXGRP)
    return bool(st.st_mode & stat.S_IWOTH and st.st_mode & stat.S_IXOTH)


def _user(name: str) -> pwd.struct_passwd | None:
    try:
        return pwd.getpwnam(name)
    except KeyError:
        return None


def check_control_socket(report: Report, cfg: Config, unit: Unit) -> None:
    sock = cfg.control.socket
    if sock is None:
        report.add("control socket", SKIP, "skipped: control.socket: null")
        return
    d = Path(sock).parent
    if unit.runtime_directory and d == Path("/run") / unit.runtime_directory:
        report.add("control socket", PASS, f"{d} is made for the daemon by systemd (RuntimeDirectory= in {unit.path})")
        return
    user = _user(unit.user)
    who = unit.user if user is not None else "this user"
    if not d.is_dir():
        report.add("control socket", FAIL, f"{d} does not exist",
                   f"create it, writable by {who}, or set control.socket (null: no socket)")  # fmt: skip
    elif not _writable_by(d, user):
        report.add("control socket", FAIL, f"{d} is not writable by {who}",
                   f"chown {unit.user} {d}, or set control.socket")  # fmt: skip
    else:
        report.add("control socket", PASS, f"{d} is writable by {who}")


def needed_groups(cfg: Config) -> dict[str, str]:
    """The groups whose devices the configured drivers open, each with the config key that needs it."""
    need = {}
    if cfg.camera.driver == "picamera2":
        need["video"] = "camera.driver: picamera2"
    if not cfg.illuminator.mock:
        need["gpio"] = "the LED (illuminator.mock: false)"
    if cfg.encoder.driver == "gpio":
        need["gpio"] = "encoder.driver: gpio"
    if cfg.encoder.driver == "serial":
        need["dialout"] = f"encoder.driver: serial ({cfg.encoder.port})"
    if cfg.imu.driver == "i2c":
        need["i2c"] = f"imu.driver: i2c (/dev/i2c-{cfg.imu.bus})"
    return need


def check_groups(report: Report, cfg: Config, unit: Unit) -> None:
    need = needed_groups(cfg)
    if not need:
        report.add("unit's groups", SKIP, "skipped: the configured drivers open no device nodes (sim, replay, "
                   "mock pins)")  # fmt: skip
        return
    user = _user(unit.user)
    if user is None:
        report.add("unit's groups", FAIL, f"no user {unit.user} (User= in {unit.path or 'the unit'})",
                   f"sudo useradd --system --home /var/lib/robotd --groups {','.join(sorted(need))} "
                   f"{unit.user}")  # fmt: skip
        return
    missing_groups, without = [], []
    for g in sorted(set(need) | set(unit.groups)):
        try:
            gr = grp.getgrnam(g)
        except KeyError:
            missing_groups.append(g)
            continue
        if g in need and not (user.pw_name in gr.gr_mem or gr.gr_gid == user.pw_gid or g in unit.groups):
            without.append(g)
    if missing_groups:
        report.add("unit's groups", FAIL, f"no group {', '.join(missing_groups)} on this system",
                   "systemd will not start a unit whose SupplementaryGroups= names a group that does not exist: "
                   "create it (sudo groupadd) or take it out of the unit")  # fmt: skip
    elif without:
        report.add("unit's groups", FAIL, f"{unit.user} is not in {', '.join(without)}, which "
                   + "; ".join(need[g] for g in without) + " needs",
                   f"sudo usermod -aG {','.join(without)} {unit.user}")  # fmt: skip
    else:
        report.add("unit's groups", PASS, f"{unit.user} has {', '.join(sorted(need))}")
