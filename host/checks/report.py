"""Every check against one host, as one report; a check that raises becomes a warning."""

from __future__ import annotations

from collections.abc import Callable

from host.checks.can import check_can_interfaces, check_can_kernel, check_vcan
from host.checks.can_links import can_interfaces
from host.checks.cpus import check_cpus, check_governor, check_isolated_cpus, check_nohz_full, check_smt
from host.checks.kernel import check_clocksource, check_preemption, check_rt_throttling
from host.checks.limits import check_memlock_limit, check_mlockall, check_rtprio_limit, check_sched_fifo
from host.checks.model import WARN, Check, HostReader, HostReport, Options

HOST_CHECKS: tuple[Callable[[HostReader, Options], Check], ...] = (
    check_preemption,
    check_rtprio_limit,
    check_memlock_limit,
    check_mlockall,
    check_sched_fifo,
    check_rt_throttling,
    check_isolated_cpus,
    check_nohz_full,
    check_cpus,
    check_governor,
    check_smt,
    check_clocksource,
    check_can_kernel,
)


def run_checks(reader: HostReader, options: Options = Options()) -> HostReport:
    """Every check against ``reader``; a check that raises becomes a ``warn`` saying so."""
    checks: list[Check] = []
    for fn in HOST_CHECKS:
        checks.append(_guarded(fn.__name__, lambda fn=fn: [fn(reader, options)]))
    try:
        interfaces = can_interfaces(reader) if options.check_can else []
    except Exception as exc:  # the shell reports, it never crashes on an odd host
        interfaces = []
        checks.append(Check("CAN interfaces", WARN, f"could not list CAN interfaces: {exc!r}"))
    checks.append(_guarded("check_vcan", lambda: [check_vcan(reader, options, interfaces)]))
    checks.extend(_guarded_many("check_can_interfaces",
                                lambda: check_can_interfaces(reader, options, interfaces)))
    return HostReport(tuple(checks))


def _guarded(label: str, fn: Callable[[], list[Check]]) -> Check:
    return _guarded_many(label, fn)[0]


def _guarded_many(label: str, fn: Callable[[], list[Check]]) -> list[Check]:
    try:
        return fn()
    except Exception as exc:
        name = label.removeprefix("check_").replace("_", " ")
        return [Check(name, WARN, f"could not check: {exc!r}")]
