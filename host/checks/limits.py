"""Whether the loop's process may ask for real-time scheduling and locked memory.

Resource limits (RLIMIT_RTPRIO, RLIMIT_MEMLOCK), the capabilities that lift them, and two
trials on a throwaway process (SCHED_FIFO, mlockall) that say what the kernel really grants.
"""

from __future__ import annotations

import re

from host.checks.model import NA, OK, UNLIMITED, WARN, Check, HostReader, Options

# Linux capability numbers (include/uapi/linux/capability.h)
CAP_IPC_LOCK = 14
CAP_SYS_NICE = 23

MEMLOCK_WANTED = 512 * 1024 * 1024  # the controller maps a few hundred MiB (numpy, numba)


def effective_capabilities(status_text: str | None) -> int | None:
    """The CapEff bit mask from /proc/self/status, or None when unreadable."""
    if not status_text:
        return None
    m = re.search(r"^CapEff:\s*([0-9a-fA-F]+)\s*$", status_text, re.MULTILINE)
    return int(m.group(1), 16) if m else None


def has_capability(reader: HostReader, cap: int) -> bool:
    caps = effective_capabilities(reader.read("/proc/self/status"))
    return caps is not None and bool(caps >> cap & 1)


def _limit_text(value: int) -> str:
    return "unlimited" if value == UNLIMITED else str(value)


def _bytes_text(value: int) -> str:
    if value == UNLIMITED:
        return "unlimited"
    for unit, size in (("GiB", 1 << 30), ("MiB", 1 << 20), ("KiB", 1 << 10)):
        if value >= size:
            return f"{value / size:g} {unit}"
    return f"{value} B"


def check_rtprio_limit(reader: HostReader, options: Options) -> Check:
    name = "RLIMIT_RTPRIO"
    limits = reader.rlimit("RTPRIO")
    fix = (
        f"add `@edcal - rtprio {options.rt_priority + 10}` to /etc/security/limits.d/99-edcal.conf "
        f"(log in again), or `LimitRTPRIO={options.rt_priority + 10}` in the systemd unit"
    )
    if limits is None:
        return Check(name, NA, "resource limits not readable on this platform")
    soft, hard = limits
    found = f"soft {_limit_text(soft)}, hard {_limit_text(hard)}"
    if has_capability(reader, CAP_SYS_NICE):
        return Check(name, OK, f"{found}; CAP_SYS_NICE held, so any priority is allowed")

    def enough(v: int) -> bool:
        return v == UNLIMITED or v >= options.rt_priority

    if enough(soft):
        return Check(name, OK, f"{found}: SCHED_FIFO priority {options.rt_priority} allowed")
    if enough(hard):
        return Check(name, WARN, f"{found}: the soft limit is below priority {options.rt_priority}",
                     f"`ulimit -r {options.rt_priority}` in the starting shell, or {fix}")
    return Check(name, WARN, f"{found}: real-time priority {options.rt_priority} not allowed", fix)


def check_memlock_limit(reader: HostReader, options: Options) -> Check:
    name = "RLIMIT_MEMLOCK"
    limits = reader.rlimit("MEMLOCK")
    fix = ("add `@edcal - memlock unlimited` to /etc/security/limits.d/99-edcal.conf, "
           "or `LimitMEMLOCK=infinity` in the systemd unit")
    if limits is None:
        return Check(name, NA, "resource limits not readable on this platform")
    soft, hard = limits
    found = f"soft {_bytes_text(soft)}, hard {_bytes_text(hard)}"
    if has_capability(reader, CAP_IPC_LOCK):
        return Check(name, OK, f"{found}; CAP_IPC_LOCK held, so the limit does not apply")
    if soft == UNLIMITED or soft >= MEMLOCK_WANTED:
        return Check(name, OK, found)
    return Check(
        name, WARN,
        f"{found}: mlockall(MCL_CURRENT) fails once the process maps more than the limit, and the "
        f"controller maps a few hundred MiB; unlocked pages can fault in the loop",
        fix,
    )


def check_mlockall(reader: HostReader, options: Options) -> Check:
    name = "mlockall"
    trial = reader.try_mlockall()
    if trial.ok:
        return Check(name, OK, "mlockall(MCL_CURRENT | MCL_FUTURE) works on a throwaway process"
                               + (f" ({trial.detail})" if trial.detail else ""))
    return Check(name, WARN, f"mlockall failed on a throwaway process: {trial.detail}",
                 "raise RLIMIT_MEMLOCK (see above) or grant CAP_IPC_LOCK "
                 "(`AmbientCapabilities=CAP_IPC_LOCK` in the systemd unit)")


def check_sched_fifo(reader: HostReader, options: Options) -> Check:
    name = "SCHED_FIFO"
    trial = reader.try_sched_fifo(options.rt_priority)
    if trial.ok:
        detail = f" ({trial.detail})" if trial.detail else ""
        return Check(name, OK, f"SCHED_FIFO priority {options.rt_priority} granted to a throwaway "
                               f"process{detail}; see RT throttling before using it on a busy loop")
    return Check(name, WARN, f"SCHED_FIFO priority {options.rt_priority} refused: {trial.detail}",
                 "raise RLIMIT_RTPRIO (see above) or grant CAP_SYS_NICE "
                 "(`AmbientCapabilities=CAP_SYS_NICE` in the systemd unit); in a container, "
                 "also `--cap-add SYS_NICE` and an RT cgroup budget")
