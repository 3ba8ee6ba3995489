"""Worst-case CAN bus time of one control cycle, and whether a control rate fits.

A SYNC-driven CiA 402 cycle (``docs/bus-protocol.md``, section 3) puts on each bus, once
per period: one SYNC (0 bytes, 0x080), one TPDO2 per drive (position i32 + velocity i32, 8 bytes,
0x280 + id) and one RPDO1 per drive (controlword u16 + torque i32, 6 bytes, 0x200 + id).
A bus is a physical segment with its own controller (a SocketCAN channel); several buses
run in parallel, each with its own SYNC and its share of the drives.

The frame lengths are worst-case bit-stuffed lengths as the Linux kernel computes them
(:mod:`drivers.can_frames`). Everything here is pure: functions take frame descriptions
and bit timing and return frozen dataclasses, so ``edcal bus-budget``, ``edcal run``
(refuse a rate that does not fit, :func:`check_cycle_fits`) and an emulator (hold the bus
for a frame's wire time, :func:`drivers.can_frames.frame_time_s`) share one computation.

A bus fits a rate when

1. the cyclic frames of one cycle plus the reserved idle time (the controller's compute
   and turnaround between the last TPDO and the first RPDO) end within one period, and
2. the average load, cyclic frames at the control rate plus periodic frames such as
   heartbeats at their own period, stays at or below ``max_load``.

The highest rate a bus carries is the larger rate both conditions allow.
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field

from drivers.can_frames import (
    CAN_EFF_MASK,
    CAN_SFF_MASK,
    BitTiming,
    FrameBits,
    dlc_code,
    frame_phase_bits,
    phase_time_s,
    wire_length,
)
from user_errors import UserError

__all__ = [
    "BitTiming",
    "BusBudget",
    "BusBudgetError",
    "CycleBudget",
    "CycleConfig",
    "FrameCost",
    "FrameSpec",
    "PeriodicFrame",
    "budget_bus",
    "budget_buses",
    "check_cycle_fits",
    "cia402_async_frames",
    "cia402_cycle_frames",
    "cost_frame",
    "plan_cycle",
    "split_nodes",
]

# CiA 301 / CiA 402 predefined connection set (docs/bus-protocol.md, section 1).
COB_SYNC = 0x080
COB_TPDO1 = 0x180
COB_RPDO1 = 0x200
COB_TPDO2 = 0x280
COB_HEARTBEAT = 0x700
RPDO1_LEN = 6  # controlword 0x6040 u16 + target torque i32 (micro N m)
TPDO2_LEN = 8  # position actual 0x6064 i32 + velocity actual 0x606C i32
TPDO1_LEN = 2  # statusword 0x6041 u16, on change
HEARTBEAT_LEN = 1  # NMT state
DEFAULT_NODE_IDS = (1, 2, 3, 4)


class BusBudgetError(UserError):
    """The CAN configuration cannot carry the requested control rate."""


@dataclass(frozen=True)
class FrameSpec:
    """One data frame as it goes on the bus: what it is, its id, payload and format."""

    name: str
    can_id: int
    length: int
    fd: bool = False
    brs: bool = False
    extended: bool = False

    def __post_init__(self) -> None:
        mask = CAN_EFF_MASK if self.extended else CAN_SFF_MASK
        if not 0 <= self.can_id <= mask:
            kind = "29-bit extended" if self.extended else "11-bit standard"
            raise ValueError(f"{self.name}: CAN id {self.can_id:#x} does not fit an {kind} id")
        if self.brs and not self.fd:
            raise ValueError(f"{self.name}: bit-rate switching (BRS) needs a CAN FD frame")
        try:
            wire_length(self.length, fd=self.fd)
        except ValueError as exc:
            raise ValueError(f"{self.name}: {exc}") from None


@dataclass(frozen=True)
class FrameCost:
    """A frame with its worst-case bits and its time on a given bus."""

    spec: FrameSpec
    wire_length: int  # payload bytes sent (CAN FD pads to a DLC length)
    dlc: int  # the DLC code sent
    bits: FrameBits
    time_s: float


@dataclass(frozen=True)
class PeriodicFrame:
    """A frame sent on its own period, independent of the control cycle (heartbeat)."""

    spec: FrameSpec
    period_s: float

    def __post_init__(self) -> None:
        if not self.period_s > 0:
            raise ValueError(f"{self.spec.name}: the period must be positive, got {self.period_s} s")


@dataclass(frozen=True)
class PeriodicCost:
    frame: FrameCost
    period_s: float

    @property
    def load(self) -> float:
        """Average fraction of the bus this frame takes."""
        return self.frame.time_s / self.period_s


@dataclass(frozen=True)
class BusBudget:
    """The budget of one bus at one control rate."""

    name: str
    timing: BitTiming
    nodes: tuple[int, ...]
    frames: tuple[FrameCost, ...]
    periodic: tuple[PeriodicCost, ...]
    rate_hz: float
    idle_s: float
    max_load: float
    cycle_time_s: float  # worst-case wire time of one cycle's frames
    periodic_load: float  # average fraction taken by periodic frames
    load: float  # average fraction at rate_hz, cyclic + periodic
    max_rate_hz: float  # highest rate satisfying both conditions of the module docstring
    fits: bool
    reasons: tuple[str, ...]  # why it does not fit (empty when it fits)

    @property
    def cycle_bits(self) -> int:
        return sum(f.bits.total for f in self.frames)


@dataclass(frozen=True)
class CycleBudget:
    """The budget of every bus of a configuration; ``fits`` when all buses fit."""

    rate_hz: float
    buses: tuple[BusBudget, ...]
    notes: tuple[str, ...] = ()

    @property
    def fits(self) -> bool:
        return all(b.fits for b in self.buses)

    @property
    def cycle_time_s(self) -> float:
        """The slowest bus's cycle time (the buses run in parallel)."""
        return max(b.cycle_time_s for b in self.buses)

    @property
    def max_rate_hz(self) -> float:
        """The highest rate every bus carries."""
        return min(b.max_rate_hz for b in self.buses)


def cost_frame(spec: FrameSpec, timing: BitTiming, *, stuffing: bool = True) -> FrameCost:
    """Bits and wire time of one frame on a bus with ``timing``.

    ``stuffing=True`` is the worst case of bit stuffing (the budget); ``False`` is the
    best case, no stuff bit at all, for showing the range.
    """
    bits = frame_phase_bits(
        spec.length, fd=spec.fd, brs=spec.brs, extended=spec.extended, stuffing=stuffing
    )
    return FrameCost(
        spec=spec,
        wire_length=wire_length(spec.length, fd=spec.fd),
        dlc=dlc_code(spec.length, fd=spec.fd),
        bits=bits,
        time_s=phase_time_s(bits, timing),
    )


def budget_bus(
    frames: Iterable[FrameSpec],
    timing: BitTiming,
    rate_hz: float,
    *,
    periodic: Iterable[PeriodicFrame] = (),
    idle_s: float = 0.0,
    max_load: float = 1.0,
    name: str = "can0",
    nodes: Sequence[int] = (),
    stuffing: bool = True,
) -> BusBudget:
    """The budget of one bus carrying ``frames`` once per cycle at ``rate_hz``."""
    if not rate_hz > 0 or not math.isfinite(rate_hz):
        raise ValueError(f"the control rate must be a positive number of Hz, got {rate_hz}")
    if idle_s < 0:
        raise ValueError(f"the idle reserve must not be negative, got {idle_s} s")
    if not 0 < max_load <= 1:
        raise ValueError(f"the load limit is a fraction in (0, 1], got {max_load}")
    frames = tuple(frames)
    for spec in frames:
        if spec.brs and timing.data_bitrate is None:
            raise ValueError(f"{spec.name}: a BRS frame needs a data bit rate in the bit timing")
    costs = tuple(cost_frame(f, timing, stuffing=stuffing) for f in frames)
    if not costs:
        raise ValueError(f"{name}: a bus budget needs at least one cyclic frame")
    periodic_costs = tuple(
        PeriodicCost(cost_frame(p.spec, timing, stuffing=stuffing), p.period_s) for p in periodic
    )
    cycle_time = sum(c.time_s for c in costs)
    periodic_load = sum(p.load for p in periodic_costs)
    period = 1.0 / rate_hz
    load = rate_hz * cycle_time + periodic_load

    rate_by_period = 1.0 / (cycle_time + idle_s)
    rate_by_load = max(0.0, (max_load - periodic_load) / cycle_time)
    max_rate = min(rate_by_period, rate_by_load)

    reasons: list[str] = []
    if cycle_time + idle_s > period:
        reserve = f" plus {idle_s * 1e6:.1f} us reserved idle time" if idle_s else ""
        reasons.append(
            f"{name}: one cycle takes {cycle_time * 1e6:.1f} us on the wire{reserve}, "
            f"longer than the {period * 1e6:.1f} us period at {rate_hz:g} Hz"
        )
    if load > max_load:
        reasons.append(
            f"{name}: bus load {load * 100:.1f} % exceeds the {max_load * 100:.0f} % limit"
        )
    return BusBudget(
        name=name,
        timing=timing,
        nodes=tuple(nodes),
        frames=costs,
        periodic=periodic_costs,
        rate_hz=float(rate_hz),
        idle_s=float(idle_s),
        max_load=float(max_load),
        cycle_time_s=cycle_time,
        periodic_load=periodic_load,
        load=load,
        max_rate_hz=max_rate,
        fits=not reasons,
        reasons=tuple(reasons),
    )


def budget_buses(
    bus_frames: Sequence[Sequence[FrameSpec]],
    timing: BitTiming,
    rate_hz: float,
    *,
    bus_periodic: Sequence[Sequence[PeriodicFrame]] | None = None,
    idle_s: float = 0.0,
    max_load: float = 1.0,
    names: Sequence[str] | None = None,
    bus_nodes: Sequence[Sequence[int]] | None = None,
    notes: Sequence[str] = (),
    stuffing: bool = True,
) -> CycleBudget:
    """The budget of several buses, each with its own list of cyclic frames."""
    n = len(bus_frames)
    if n == 0:
        raise ValueError("a cycle budget needs at least one bus")
    names = list(names) if names is not None else [f"can{i}" for i in range(n)]
    periodic = list(bus_periodic) if bus_periodic is not None else [()] * n
    nodes = list(bus_nodes) if bus_nodes is not None else [()] * n
    if not len(names) == len(periodic) == len(nodes) == n:
        raise ValueError("names, periodic frames and nodes need one entry per bus")
    buses = tuple(
        budget_bus(
            frames, timing, rate_hz, periodic=periodic[i], idle_s=idle_s, max_load=max_load,
            name=names[i], nodes=nodes[i], stuffing=stuffing,
        )
        for i, frames in enumerate(bus_frames)
    )
    return CycleBudget(rate_hz=float(rate_hz), buses=buses, notes=tuple(notes))


def split_nodes(node_ids: Sequence[int], n_buses: int) -> list[tuple[int, ...]]:
    """Split drives over ``n_buses`` buses in contiguous groups as even as possible.

    ``split_nodes((1, 2, 3, 4), 3) == [(1, 2), (3,), (4,)]``.
    """
    if n_buses < 1:
        raise ValueError(f"need at least one bus, got {n_buses}")
    if n_buses > len(node_ids):
        raise ValueError(
            f"{n_buses} buses for {len(node_ids)} drives would leave a bus without a drive; "
            f"use at most one bus per drive"
        )
    base, extra = divmod(len(node_ids), n_buses)
    groups, start = [], 0
    for i in range(n_buses):
        size = base + (1 if i < extra else 0)
        groups.append(tuple(node_ids[start : start + size]))
        start += size
    return groups


def cia402_cycle_frames(
    node_ids: Sequence[int],
    *,
    fd: bool = False,
    brs: bool = False,
    rpdo_len: int = RPDO1_LEN,
    tpdo_len: int = TPDO2_LEN,
    sync: bool = True,
    extended: bool = False,
) -> list[FrameSpec]:
    """The cyclic frames of one bus in bus order: SYNC, the drives' TPDO2, the RPDO1.

    ``rpdo_len`` and ``tpdo_len`` are the mapped PDO lengths in bytes (pass the actual
    mapping's lengths); ``sync=False`` describes a cycle without SYNC in which the
    drives act on their RPDO.
    """
    def spec(name: str, can_id: int, length: int) -> FrameSpec:
        return FrameSpec(name, can_id, length, fd=fd, brs=brs, extended=extended)

    frames = [spec("SYNC", COB_SYNC, 0)] if sync else []
    frames += [spec(f"TPDO2 node {n}", COB_TPDO2 + n, tpdo_len) for n in node_ids]
    frames += [spec(f"RPDO1 node {n}", COB_RPDO1 + n, rpdo_len) for n in node_ids]
    return frames


def cia402_async_frames(
    node_ids: Sequence[int], *, heartbeat_period_s: float | None, extended: bool = False
) -> list[PeriodicFrame]:
    """The periodic non-cyclic frames of a bus: each drive's heartbeat at the 0x1017 period.

    Heartbeats are classic frames (CiA 301 NMT error control) whatever the PDOs use.
    """
    if heartbeat_period_s is None:
        return []
    return [
        PeriodicFrame(FrameSpec(f"heartbeat node {n}", COB_HEARTBEAT + n, HEARTBEAT_LEN, extended=extended),
                      heartbeat_period_s)
        for n in node_ids
    ]


@dataclass(frozen=True)
class CycleConfig:
    """A CiA 402 bus configuration to budget (the inputs of ``edcal bus-budget``)."""

    rate_hz: float = 10_000.0
    timing: BitTiming = field(default_factory=BitTiming)
    fd: bool = False
    brs: bool = False
    node_ids: tuple[int, ...] = DEFAULT_NODE_IDS
    n_buses: int = 1
    rpdo_len: int = RPDO1_LEN
    tpdo_len: int = TPDO2_LEN
    sync: bool = True
    extended: bool = False
    heartbeat_period_s: float | None = None
    idle_s: float = 0.0
    max_load: float = 1.0
    channels: tuple[str, ...] | None = None  # bus names, default can0, can1, ...
    stuffing: bool = True  # worst-case bit stuffing; False for the no-stuffing best case


def plan_cycle(config: CycleConfig) -> CycleBudget:
    """The budget of the CiA 402 cycle of :class:`CycleConfig` over its buses.

    Raises :class:`BusBudgetError` for a configuration that cannot exist (BRS without CAN
    FD or without a data bit rate, more buses than drives, a payload too long).
    """
    try:
        if config.brs and not config.fd:
            raise ValueError("bit-rate switching (BRS) needs CAN FD")
        if config.brs and config.timing.data_bitrate is None:
            raise ValueError("CAN FD with BRS needs a data bit rate")
        groups = split_nodes(config.node_ids, config.n_buses)
        names = list(config.channels) if config.channels else [f"can{i}" for i in range(config.n_buses)]
        if len(names) != config.n_buses:
            raise ValueError(f"{len(names)} channel names given for {config.n_buses} buses")
        bus_frames = [
            cia402_cycle_frames(
                g, fd=config.fd, brs=config.brs, rpdo_len=config.rpdo_len, tpdo_len=config.tpdo_len,
                sync=config.sync, extended=config.extended,
            )
            for g in groups
        ]
        bus_periodic = [
            cia402_async_frames(g, heartbeat_period_s=config.heartbeat_period_s, extended=config.extended)
            for g in groups
        ]
        notes = _cycle_notes(config)
        return budget_buses(
            bus_frames, config.timing, config.rate_hz, bus_periodic=bus_periodic,
            idle_s=config.idle_s, max_load=config.max_load, names=names, bus_nodes=groups, notes=notes,
            stuffing=config.stuffing,
        )
    except ValueError as exc:
        raise BusBudgetError(str(exc)) from None


def _cycle_notes(config: CycleConfig) -> list[str]:
    notes = []
    tpdo1 = cost_frame(
        FrameSpec("TPDO1", COB_TPDO1 + 1, TPDO1_LEN, fd=config.fd, brs=config.brs, extended=config.extended),
        config.timing,
    )
    notes.append(
        f"TPDO1 (statusword, sent on change) takes {tpdo1.time_s * 1e6:.1f} us per drive when sent; "
        "it is not in the cyclic budget: state changes happen while enabling or on a fault, and a "
        "cycle carrying one may overrun."
    )
    if config.heartbeat_period_s is None:
        notes.append("heartbeats not counted (pass a 0x1017 period to include their average load)")
    if config.timing.bitrate > 1_000_000:
        notes.append(
            f"a nominal rate of {config.timing.bitrate / 1e6:g} Mbit/s is above the 1 Mbit/s that "
            "ISO 11898-2 transceivers and arbitration over a real cable length are specified for"
        )
    if config.fd and config.brs and config.timing.effective_data_bitrate > 8_000_000:
        notes.append("a data rate above 8 Mbit/s is beyond what common CAN FD transceivers specify")
    if not config.stuffing:
        notes.append("no stuff bits counted: this is the best case, not a budget a real bus guarantees")
    if not config.sync:
        notes.append("no SYNC: this is not the SYNC-driven cycle of the design; drives must act on their RPDO")
    return notes


def check_cycle_fits(budget: CycleBudget, *, force: bool = False) -> CycleBudget:
    """Refuse a configuration whose buses cannot carry the rate, unless ``force``.

    Returns ``budget`` when it fits (or when forced); otherwise raises
    :class:`BusBudgetError` naming each bus that does not fit, the highest rate the
    configuration carries, and what to change. ``edcal run`` on a real interface calls
    ``check_cycle_fits(plan_cycle(CycleConfig(...)), force=args.force)``.
    """
    if budget.fits or force:
        return budget
    lines = [f"the CAN configuration cannot carry {budget.rate_hz:g} Hz:"]
    lines += [f"  {reason}" for bus in budget.buses for reason in bus.reasons]
    lines.append(
        f"  it carries at most {budget.max_rate_hz:.0f} Hz. Lower the rate, use CAN FD with bit-rate "
        "switching, or spread the drives over more buses (see `edcal bus-budget`); "
        "force to run anyway and count overruns."
    )
    raise BusBudgetError("\n".join(lines))
