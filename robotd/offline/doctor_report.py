"""`robotd doctor`'s lines: one Check per line, a mark in front (docs/doctor.md)."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from typing import TextIO

from robotd.errors import RobotdError

PASS, FAIL, WARN, SKIP = "✔", "✘", "!", "–"


@dataclass(frozen=True)
class Check:
    name: str
    mark: str
    detail: str
    todo: str = ""

    def line(self) -> str:
        return f"{self.mark} {self.name}: {self.detail}" + (f" → {self.todo}" if self.todo else "")


@dataclass
class Report:
    out: TextIO
    checks: list[Check] = field(default_factory=list)

    def add(self, name: str, mark: str, detail: str, todo: str = "") -> Check:
        c = Check(name, mark, " ".join(detail.split()), todo)
        self.checks.append(c)
        print(c.line(), file=self.out, flush=True)
        return c

    def ask(self, text: str) -> None:
        """A request to the person at the robot (turn the wheel, keep still): no mark, so it reads apart."""
        print(f"  … {text}", file=self.out, flush=True)

    def release(self, what: str, close: Callable[[], None]) -> None:
        """close(): a device that will not close is a warning line, never a traceback that hides the report."""
        try:
            close()
        except Exception as e:
            self.add(f"{what} closes", WARN, say(e), "if it misbehaves next time, power the robot off and on")

    @property
    def failed(self) -> list[Check]:
        return [c for c in self.checks if c.mark == FAIL]


def say(e: BaseException) -> str:
    """A device's complaint as one sentence: robotd's own errors as they are, anything else with its type."""
    return str(e) if isinstance(e, RobotdError) else f"{type(e).__name__}: {e}"
