"""The live host: files, directories, commands, limits, and trials in a throwaway process."""

from __future__ import annotations

import os
import subprocess
import sys
from collections.abc import Sequence

from host.checks.model import UNLIMITED, CommandResult, Trial

try:
    import resource
except ImportError:  # not a Unix: no resource limits to read
    resource = None


_FIFO_TRIAL = """
import os, sys
try:
    os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(int(sys.argv[1])))
    print("ok", os.sched_getscheduler(0) == os.SCHED_FIFO)
except OSError as e:
    print("error", e.errno, e.strerror)
"""

_MLOCK_TRIAL = """
import ctypes, os
libc = ctypes.CDLL(None, use_errno=True)
MCL_CURRENT, MCL_FUTURE, MCL_ONFAULT = 1, 2, 4
rc = libc.mlockall(MCL_CURRENT | MCL_FUTURE | MCL_ONFAULT)
if rc != 0 and ctypes.get_errno() == 22:  # EINVAL: kernel before 4.4 has no MCL_ONFAULT
    rc = libc.mlockall(MCL_CURRENT | MCL_FUTURE)
if rc == 0:
    libc.munlockall()
    print("ok")
else:
    e = ctypes.get_errno()
    print("error", e, os.strerror(e))
"""


class SystemReader:
    """The live host. Trials run in a throwaway child process, which then exits."""

    def __init__(self, timeout_s: float = 10.0) -> None:
        self.timeout_s = timeout_s

    def read(self, path: str) -> str | None:
        try:
            with open(path, encoding="utf-8", errors="replace") as f:
                return f.read()
        except OSError:
            return None

    def listdir(self, path: str) -> list[str] | None:
        try:
            return sorted(os.listdir(path))
        except OSError:
            return None

    def run(self, argv: Sequence[str]) -> CommandResult | None:
        try:
            p = subprocess.run(list(argv), capture_output=True, text=True, timeout=self.timeout_s, check=False)
        except (OSError, subprocess.SubprocessError):
            return None
        return CommandResult(p.returncode, p.stdout, p.stderr)

    def uname_version(self) -> str:
        return os.uname().version

    def uname_release(self) -> str:
        return os.uname().release

    def rlimit(self, name: str) -> tuple[int, int] | None:
        if resource is None:
            return None
        res = getattr(resource, f"RLIMIT_{name}", None)
        if res is None:
            return None
        soft, hard = resource.getrlimit(res)
        inf = resource.RLIM_INFINITY
        return (UNLIMITED if soft == inf else soft, UNLIMITED if hard == inf else hard)

    def cpu_count(self) -> int | None:
        return os.cpu_count()

    def affinity(self) -> set[int] | None:
        try:
            return set(os.sched_getaffinity(0))
        except (AttributeError, OSError):
            return None

    def _trial(self, code: str, *args: str) -> Trial:
        result = self.run([sys.executable, "-c", code, *args])
        if result is None:
            return Trial(False, "could not start a trial process")
        lines = result.stdout.strip().splitlines() or result.stderr.strip().splitlines()[-1:]
        text = lines[-1] if lines else "no output from the trial process"
        if text.startswith("ok"):
            return Trial(True, "")
        return Trial(False, text.removeprefix("error ").strip())

    def try_sched_fifo(self, priority: int) -> Trial:
        if not hasattr(os, "sched_setscheduler"):
            return Trial(False, "no sched_setscheduler on this platform")
        return self._trial(_FIFO_TRIAL, str(priority))

    def try_mlockall(self) -> Trial:
        return self._trial(_MLOCK_TRIAL)
