"""What a host check is made of: a finding, a report, the reader it reads, the options.

Every check is a pure function of what a :class:`HostReader` returns, so tests hand it a
fake host and only :class:`host.checks.system.SystemReader` reads the live one.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import asdict, dataclass
from typing import Protocol

OK, WARN, FAIL, NA = "ok", "warn", "fail", "n/a"
STATUSES = (OK, WARN, FAIL, NA)
UNLIMITED = -1  # RLIM_INFINITY as the reader reports it

DEFAULT_RT_PRIORITY = 80


@dataclass(frozen=True)
class Check:
    """One finding: ``status`` is one of ``ok``, ``warn``, ``fail``, ``n/a``."""

    name: str
    status: str
    found: str
    fix: str = ""

    def __post_init__(self) -> None:
        if self.status not in STATUSES:
            raise ValueError(f"{self.name}: status {self.status!r} is not one of {STATUSES}")


@dataclass(frozen=True)
class HostReport:
    checks: tuple[Check, ...]

    @property
    def ready(self) -> bool:
        return not any(c.status == FAIL for c in self.checks)

    def count(self, status: str) -> int:
        return sum(1 for c in self.checks if c.status == status)

    def to_dict(self) -> dict:
        return {
            "ready": self.ready,
            "summary": {s: self.count(s) for s in STATUSES},
            "checks": [asdict(c) for c in self.checks],
        }


@dataclass(frozen=True)
class CommandResult:
    returncode: int
    stdout: str
    stderr: str = ""


@dataclass(frozen=True)
class Trial:
    """The outcome of trying something on a throwaway process."""

    ok: bool
    detail: str


class HostReader(Protocol):
    """What the checks read. Every method returns ``None`` when the thing is absent."""

    def read(self, path: str) -> str | None: ...
    def listdir(self, path: str) -> list[str] | None: ...
    def run(self, argv: Sequence[str]) -> CommandResult | None: ...
    def uname_version(self) -> str: ...
    def uname_release(self) -> str: ...
    def rlimit(self, name: str) -> tuple[int, int] | None: ...
    def cpu_count(self) -> int | None: ...
    def affinity(self) -> set[int] | None: ...
    def try_sched_fifo(self, priority: int) -> Trial: ...
    def try_mlockall(self) -> Trial: ...


@dataclass(frozen=True)
class Options:
    """What the deployment expects of the host."""

    rt_priority: int = DEFAULT_RT_PRIORITY
    channels: tuple[str, ...] = ()  # CAN interfaces that must exist, up, and well configured
    fd: bool = False  # the channels must have CAN FD on
    check_can: bool = True  # False judges a host for emulator-only use (CAN checks n/a)
