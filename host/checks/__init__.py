"""Is this host ready to hold a 10 kHz control loop over SocketCAN, and what to change.

Every check is a pure function of what a :class:`HostReader` returns (file contents,
directory listings, command output, resource limits, the outcome of a trial), so tests
inject a fake host and the live host is read only by :class:`SystemReader`, the
imperative shell. A check yields a :class:`Check`: its name, a status

- ``ok``: as a real-time deployment wants it,
- ``warn``: works, but costs latency or robustness; the fix says what to change,
- ``fail``: the controller cannot run on real drives from this host as it is,
- ``n/a``: the host does not have the feature (no cpufreq, no SMT, ...),

what was found, and the fix as commands. The host is *ready* when no check fails.

Why these checks (docs/realtime-host.md): a busy loop pinned to a core of a stock kernel
still loses time to stalls; SCHED_FIFO under the kernel's RT throttling stops a busy-polling
loop for the rest of every period, which is worse than not using it. Isolated CPUs,
nohz_full, the performance governor and a PREEMPT_RT kernel are what remove the stalls on
a real target.

The modules, by concept: :mod:`~host.checks.model` (Check, HostReport, Options, the
reader's protocol), :mod:`~host.checks.kernel` (preemption, RT throttling, clocksource),
:mod:`~host.checks.limits` (RLIMIT_RTPRIO/MEMLOCK, SCHED_FIFO and mlockall trials),
:mod:`~host.checks.cpus` (isolation, nohz_full, governor, SMT), :mod:`~host.checks.can_links`
(the CAN interfaces as SocketCAN reports them), :mod:`~host.checks.can` (their checks),
:mod:`~host.checks.report` (all of them as one report), :mod:`~host.checks.system` (the live
host).
"""

from host.checks.can import check_can_interfaces, check_can_kernel, check_vcan, link_setup_command
from host.checks.can_links import CanInterface, can_interfaces
from host.checks.cpus import (
    check_cpus,
    check_governor,
    check_isolated_cpus,
    check_nohz_full,
    check_smt,
    format_cpu_list,
    parse_cpu_list,
)
from host.checks.kernel import check_clocksource, check_preemption, check_rt_throttling
from host.checks.limits import check_memlock_limit, check_mlockall, check_rtprio_limit, check_sched_fifo
from host.checks.model import (
    DEFAULT_RT_PRIORITY,
    FAIL,
    NA,
    OK,
    STATUSES,
    UNLIMITED,
    WARN,
    Check,
    CommandResult,
    HostReader,
    HostReport,
    Options,
    Trial,
)
from host.checks.report import HOST_CHECKS, run_checks
from host.checks.system import SystemReader

__all__ = [
    "OK", "WARN", "FAIL", "NA", "STATUSES", "UNLIMITED", "DEFAULT_RT_PRIORITY",
    "Check", "HostReport", "CommandResult", "Trial", "HostReader", "Options",
    "HOST_CHECKS", "run_checks", "SystemReader",
    "CanInterface", "can_interfaces", "link_setup_command",
    "parse_cpu_list", "format_cpu_list",
    "check_preemption", "check_rt_throttling", "check_clocksource",
    "check_rtprio_limit", "check_memlock_limit", "check_mlockall", "check_sched_fifo",
    "check_isolated_cpus", "check_nohz_full", "check_cpus", "check_governor", "check_smt",
    "check_can_kernel", "check_vcan", "check_can_interfaces",
]
