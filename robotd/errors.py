"""Errors that meet people. Each carries one sentence: what went wrong, where, and what to do."""

from __future__ import annotations

# Exit codes, from BSD sysexits(3), so that scripts and systemd can tell the causes apart.
EXIT_OK = 0
EXIT_USAGE = 64  # EX_USAGE: the command line is wrong
EXIT_DATAERR = 65  # EX_DATAERR: an input file (recording, trajectory) is malformed
EXIT_NOINPUT = 66  # EX_NOINPUT: an input file or directory does not exist
EXIT_UNAVAILABLE = 69  # EX_UNAVAILABLE: the daemon (or a library the command needs) is not there
EXIT_CANTCREAT = 73  # EX_CANTCREAT: an output cannot be written
EXIT_CONFIG = 78  # EX_CONFIG: the configuration is invalid


class RobotdError(Exception):
    """Base of every error robotd reports to a person instead of a traceback."""

    exit_code = 1


class RecordingError(RobotdError, ValueError):
    """A recording is missing, malformed or inconsistent."""

    exit_code = EXIT_DATAERR


class RecordingMissing(RecordingError, FileNotFoundError):
    """A recording, or a file it must contain, does not exist."""

    exit_code = EXIT_NOINPUT


class TrajectoryError(RobotdError, ValueError):
    """A TUM trajectory file is missing or malformed."""

    exit_code = EXIT_DATAERR


class ConfigError(RobotdError, ValueError):
    """The configuration file is missing or invalid."""

    exit_code = EXIT_CONFIG


class Unavailable(RobotdError):
    """Something the command needs is not there: a running daemon, an optional package."""

    exit_code = EXIT_UNAVAILABLE


class OutputError(RobotdError):
    """An output cannot be written (or the daemon refused to write it)."""

    exit_code = EXIT_CANTCREAT


class DeviceUnavailable(Unavailable):
    """A device the daemon needs cannot be opened, and it cannot run without it. The message names the config key
    to change and what to do (e.g. 'illuminator.mock: true' off a Pi)."""


class UsageError(RobotdError, ValueError):
    """The command line is wrong in a way argparse cannot see (e.g. a malformed zenoh endpoint)."""

    exit_code = EXIT_USAGE


class InputMissing(RobotdError, FileNotFoundError):
    """An input file the command was given does not exist."""

    exit_code = EXIT_NOINPUT


class ConfigMissing(ConfigError, FileNotFoundError):
    """The configuration file does not exist."""

    exit_code = EXIT_NOINPUT
