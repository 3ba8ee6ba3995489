"""A run of the controller over a CAN bus (the emulator's or a real one), in lock-step or in
real time, through the whole life cycle (rt_controller.lifecycle): the composition of the
CAN hardware, the controller and the loop, and the checks before anything moves."""

from __future__ import annotations

import os
import time
from dataclasses import dataclass, field
from typing import Callable

from drivers.bus_budget import BitTiming, CycleConfig, check_cycle_fits, plan_cycle
from drivers.cia402.bus import open_bus
from edcal.runs import RunRequest, result_record
from host.checks import SystemReader, can_interfaces
from host.process_usage import UsageMark, usage_between, usage_of_pid
from host.rt_process import enter_realtime, leave_realtime
from rt_controller.hardware.base import JointScaling
from rt_controller.hardware.can import CanHardware, CanOptions
from rt_controller.lifecycle import LifecycleOptions, RunLifecycle
from rt_controller.telemetry.record import empty_records
from user_errors import UserError

#: Rows of the telemetry ring the loop writes into when nothing publishes them.
RING_ROWS = 4096


#: python-can interfaces without physical bit timing (nothing to budget).
VIRTUAL_INTERFACES = {"uvcan", "virtual", "udp_multicast"}


def check_bus_budget(interface: str | None, channel: str | None, rate_hz: float, bitrate: int | None = None,
                     data_bitrate: int | None = None, fd: bool = False, force: bool = False) -> dict | None:
    """Refuse a rate the physical bus cannot carry (``edcal bus-budget``), unless forced.

    The bit timing comes from the arguments, or for SocketCAN from the kernel's link settings
    (``ip -details link``). Returns the budget's summary, or None for a virtual bus.
    """
    if interface in VIRTUAL_INTERFACES:
        return None
    if bitrate is None and interface == "socketcan" and channel:
        for link in can_interfaces(SystemReader()):
            if link.name == split_channels(channel)[0]:
                if link.kind in ("vcan", "vxcan"):
                    return None  # a virtual SocketCAN interface has no bit timing either
                bitrate = link.bitrate or None
                data_bitrate = data_bitrate or link.data_bitrate or None
                fd = fd or bool(link.fd)
    if bitrate is None:
        if force:
            return {"checked": False, "reason": "no bit rate known; --force given"}
        raise UserError(
            f"cannot check that {interface}/{channel} carries {rate_hz:g} Hz: its bit rate is unknown. "
            "Give --bitrate (and --data-bitrate/--fd for CAN FD), or --force to run unchecked"
        )
    n_buses = len(split_channels(channel))
    budget = plan_cycle(CycleConfig(rate_hz=rate_hz, timing=BitTiming(bitrate=int(bitrate), data_bitrate=int(data_bitrate) if data_bitrate else None),
                                    fd=bool(fd), brs=bool(fd and data_bitrate), n_buses=n_buses))
    check_cycle_fits(budget, force=force)
    return {"checked": True, "fits": budget.fits, "max_rate_hz": budget.max_rate_hz, "cycle_time_us": budget.cycle_time_s * 1e6,
            "bitrate": bitrate, "data_bitrate": data_bitrate, "fd": fd, "forced": force and not budget.fits}


def split_channels(channel: str | None) -> list:
    """``can0`` -> [can0]; ``can0,can1`` -> one bus per drive group; None -> python-can's
    configured channel."""
    if channel is None:
        return [None]
    parts = [c.strip() for c in str(channel).split(",")]
    if not all(parts) or len(parts) > 4:
        raise UserError(f"--channel {channel!r}: one channel, or up to four comma-separated channels (one per drive group)")
    return parts


def parse_groups(text: str | None, n_buses: int) -> list | None:
    """``1,2/3,4`` -> [(1, 2), (3, 4)] (node ids per bus, in the order of the channels)."""
    if text is None:
        return None
    try:
        groups = [tuple(int(x) for x in g.split(",")) for g in text.split("/")]
    except ValueError:
        raise UserError(f"--groups {text!r}: node ids per bus, e.g. 1,2/3,4") from None
    if len(groups) != n_buses:
        raise UserError(f"--groups {text!r}: {len(groups)} groups for {n_buses} channel(s)")
    if sorted(n for g in groups for n in g) != [1, 2, 3, 4]:
        raise UserError(f"--groups {text!r}: every drive 1..4 exactly once")
    return groups


def pdo_format_of(bus_kwargs: dict | None) -> str:
    """The frames of the cyclic exchange for these python-can options: CAN FD when the bus is
    opened with ``fd``, with bit-rate switching when a data bit rate is given, alone or in a CAN FD
    ``timing`` (what the bus budget assumes, :func:`check_bus_budget`)."""
    kw = bus_kwargs or {}
    if not kw.get("fd"):
        return "classic"
    return "fd-brs" if kw.get("data_bitrate") or getattr(kw.get("timing"), "data_bitrate", None) else "fd"


def default_bus_kwargs(interface: str) -> dict:
    """python-can options the cyclic path wants by default on this interface."""
    # On the user-space bus, spin before sleeping in recv: a wake-up costs a large part of a
    # 100 us period (docs/realtime-host.md).
    if interface == "uvcan":
        return {"busy_poll_us": 200.0}
    return {}


@dataclass(frozen=True)
class BusConnection:
    """Where the drives are: the python-can interface, one channel or one per drive group."""

    interface: str
    channel: str | None
    bus_kwargs: dict = field(default_factory=dict)  # python-can options over the defaults
    groups: list | None = None  # node ids per channel (default: split evenly in order)
    discover_timeout_s: float = 10.0
    sdo_timeout_s: float = 0.5  # each SDO answer during configuration
    sync_watchdog_ms: float | None = None  # the drives' SYNC watchdog (default 10 periods)
    #: what the drives exchange (:class:`drivers.cia402.profile.DriveProfile`; None: the EDCAL drive's)
    profile: object | None = None

    def options(self) -> dict:
        kwargs = default_bus_kwargs(self.interface)
        kwargs.update(self.bus_kwargs)
        return kwargs

    def open(self) -> list:
        """One python-can bus per channel."""
        kwargs = self.options()
        return [open_bus(self.interface, c, **kwargs) for c in split_channels(self.channel)]

    def watchdog_periods(self, rate_hz: float) -> int:
        if self.sync_watchdog_ms is None:
            return 10
        return max(1, int(round(self.sync_watchdog_ms * 1e-3 * rate_hz)))

    def hardware(self, buses: list, scaling: JointScaling, rate_hz: float, lockstep: bool, torque_off: bool = False) -> CanHardware:
        options = CanOptions(lockstep=lockstep, sync_watchdog_periods=self.watchdog_periods(rate_hz), discover_timeout_s=self.discover_timeout_s,
                             sdo_timeout_s=self.sdo_timeout_s, groups=self.groups, torque_off=torque_off, pdo_format=pdo_format_of(self.options()),
                             profile=self.profile)
        return CanHardware(buses if len(buses) > 1 else buses[0], scaling, rate_hz, options)


@dataclass(frozen=True)
class RealtimeHost:
    """How the controller process holds its rate: the CPU it is pinned to, its priority."""

    cpu: int | None = None
    rt_priority: int | None = None


def _run_life(run, connection: BusConnection, buses: list, opts: LifecycleOptions, host: RealtimeHost, telemetry, progress, stop_holder):
    """The life cycle of ``run`` on ``buses``: (report, lifecycle, hardware, real-time set-up, wall time,
    process usage)."""
    hw = connection.hardware(buses, JointScaling.from_description(run.desc, connection.profile), run.config.rate_hz, not opts.realtime)
    n_total = run.trajectory.n_samples
    every = max(1, int(run.config.rate_hz // 2)) if opts.realtime else 500
    commit = telemetry.commit if telemetry is not None else None

    def on_cycle(due: int, ri: int) -> None:
        if commit is not None:
            commit(due, ri)
        if progress is not None and due % every == 0:
            # the count runs over the idle warm-up and the approach as well, so the total does
            total = life.cycles_planned or n_total
            progress(min(due, total), total)

    life = RunLifecycle(hw, run.controller, opts, on_cycle=on_cycle)
    if stop_holder is not None:
        stop_holder.append(life)
    # lock-step has no deadlines, but pinning still keeps the two processes off each other's CPU
    rt = enter_realtime(cpu=host.cpu, rt_priority=host.rt_priority) if (opts.realtime or host.cpu is not None) else None
    t0 = time.perf_counter()
    marks = _usage_marks(telemetry)
    try:
        report = life.run()
        usage = _usage_since(marks)
    finally:
        if rt is not None:
            leave_realtime(rt)
        hw.close()
    return report, life, hw, rt, time.perf_counter() - t0, usage


def _usage_marks(telemetry) -> tuple:
    """Readings of the loop's thread, this process and the telemetry publisher's process (with
    its pid, read once)."""
    pid = getattr(getattr(telemetry, "publisher", None), "pid", None)
    return UsageMark.thread(), UsageMark.read(), pid, usage_of_pid(pid) if pid else None


def _usage_since(marks: tuple) -> dict:
    """What the loop's thread, the controller's process and the publisher took during the run
    (involuntary switches of the loop's thread: how often something else ran on its CPU)."""
    thread0, process0, pid, publisher0 = marks
    out = {"loop_thread": usage_between(thread0, UsageMark.thread()),
           "controller_process": usage_between(process0, UsageMark.read())}
    publisher1 = usage_of_pid(pid) if publisher0 is not None else None
    if publisher1 is not None:
        out["telemetry_publisher"] = usage_between(publisher0, publisher1)
    return out


def run_over_bus(
    request: RunRequest,
    connection: BusConnection,
    lockstep: bool = True,
    options: LifecycleOptions | None = None,
    host: RealtimeHost = RealtimeHost(),
    telemetry=None,
    progress: Callable[[int, int], None] | None = None,
    stop_holder: list | None = None,
    budget: dict | None = None,
) -> dict:
    """Run one scenario over the bus. ``telemetry`` (optional) has ``records`` (the ring the
    loop writes into) and ``commit(cycle, row)``; ``stop_holder`` receives the lifecycle so a
    caller can request a stop; ``budget`` (the bus budget checked) goes into the result."""
    run = request.prepare(keep_records=False)
    records = telemetry.records if telemetry is not None else empty_records(RING_ROWS)
    run.controller.records = records
    opts = options or LifecycleOptions()
    opts.realtime = not lockstep
    buses = connection.open()
    try:
        # a signal may come at any moment of the set-up, also before the life cycle handles it:
        # the buses are shut down whatever happens (no half-open channel left behind)
        report, life, hw, rt, wall, usage = _run_life(run, connection, buses, opts, host, telemetry, progress, stop_holder)
    finally:
        for b in buses:
            b.shutdown()
    extra = {
        "mode": "realtime" if opts.realtime else "lockstep",
        "interface": connection.interface,
        "channel": connection.channel,
        "phases": report.phases,
        "approach_s": report.approach_s,
        "idle_feedback_missing": report.idle_feedback_missing,
        "idle_timing": report.idle_timing,
        # the idle warm-up did not hold the rate: the drives were never enabled
        "rate_not_held": report.rate_not_held,
        "startup_feedback_retries": report.startup_feedback_retries,
        "errors": report.errors,
        "stop_requested": report.stop_requested,
        # the start-up found the hardware not as configured (no drives, a wrong profile): nothing ran
        "setup_error": str(report.setup_error) if report.setup_error is not None else None,
        "drives_disabled": report.deactivated,
        "sync_watchdog_periods": connection.watchdog_periods(run.config.rate_hz),
        "drive_profile": connection.profile.name if connection.profile is not None else "edcal-vendor",
        "bus_budget": budget,
        "total_wall_s": wall,
        "pid": os.getpid(),
        "process_usage": usage,
    }
    if opts.realtime:
        timing = life.loop.stats.summary(run.config.rate_hz, report.loop_wall_s)
        extra.update(timing)
        extra["rt_setup"] = rt.to_dict() if rt is not None else {}
        extra["master_counters"] = hw.counters()
    tracked = report.phases.get("track", 0)
    result = result_record(run, tracked, report.track_wall_s, report.stop_reason, extra)
    if opts.realtime:
        result["rate_hz"] = extra["rate_hz"]  # achieved; target in target_rate_hz
    return result
