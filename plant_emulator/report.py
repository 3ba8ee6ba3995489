"""The emulator's end report: what happened on the bus, the timing of its SYNCs.

:class:`EmulatorReport` is what ``edcal emulate`` prints (text) and writes (``--json``), and
what :meth:`plant_emulator.emulator.Emulator.run` returns. :class:`SyncTiming` holds the
histograms of the SYNC path; :class:`EndReport` fills the report from the emulator's parts
(plant, bus, nodes, fault plan) when it is asked for one: nothing of it runs per frame.
"""

from __future__ import annotations

import dataclasses
import math
from array import array
from dataclasses import asdict, dataclass, field

import numpy as np
from numba import njit

from plant_emulator.drive import NodeReport

#: The warning of a plant that stopped integrating (``plant.failed``).
WORKSPACE_WARNING = ("the mechanism left its reachable workspace: the plant stopped integrating and "
                     "the encoders hold their last values")


@njit(cache=True)
def _bin(fine, coarse, stats, us):
    """One duration ``us`` [us] into a histogram's bins; ``stats``: count, overflow, sum, max."""
    if us < 2000.0:
        fine[int(us * 4.0) if us > 0.0 else 0] += 1  # <= 0 (clocks read out of order): first bin
    elif us < 200000.0:
        coarse[int((us - 2000.0) * 0.04)] += 1
    else:
        stats[1] += 1.0
    stats[0] += 1.0
    stats[2] += us
    if us > stats[3]:
        stats[3] = us


@njit(cache=True)
def _bin_syncs(rows, n, last, fine, coarse, stats):
    """The first ``n`` SYNCs of ``rows`` (arrival, fed, done, plant [s] each) into the six
    histograms of :class:`SyncTiming` (rows of ``fine``, ``coarse``, ``stats`` in
    :attr:`SyncTiming.NAMES` order); ``last``: the arrival before them (NaN: none). Returns
    the last arrival."""
    for i in range(n):
        arrival = rows[i, 0]
        fed = rows[i, 1]
        done = rows[i, 2]
        plant = rows[i, 3]
        if last == last:
            _bin(fine[0], coarse[0], stats[0], (arrival - last) * 1e6)
        last = arrival
        _bin(fine[1], coarse[1], stats[1], (fed - arrival) * 1e6)
        _bin(fine[2], coarse[2], stats[2], (done - arrival) * 1e6)
        _bin(fine[3], coarse[3], stats[3], (done - fed) * 1e6)
        _bin(fine[4], coarse[4], stats[4], plant * 1e6)
        _bin(fine[5], coarse[5], stats[5], (done - arrival - plant) * 1e6)
    return last


class LatencyHistogram:
    """Durations in bins (0.25 us up to 2 ms, 25 us up to 200 ms, then one overflow bin):
    percentiles of runs of any length at a fixed memory.

    The bins live in arrays, which :class:`SyncTiming` hands in as rows of its own so that
    one compiled call bins a block of SYNCs into all its histograms."""

    FINE_US, FINE_BINS = 0.25, 8000
    COARSE_US, COARSE_BINS = 25.0, 7920

    def __init__(self, fine: np.ndarray | None = None, coarse: np.ndarray | None = None,
                 stats: np.ndarray | None = None) -> None:
        self.fine = np.zeros(self.FINE_BINS, np.int64) if fine is None else fine
        self.coarse = np.zeros(self.COARSE_BINS, np.int64) if coarse is None else coarse
        #: count, overflow, sum [us], max [us]
        self.stats = np.zeros(4) if stats is None else stats

    @property
    def count(self) -> int:
        return int(self.stats[0])

    @property
    def overflow(self) -> int:
        return int(self.stats[1])

    @property
    def sum_us(self) -> float:
        return float(self.stats[2])

    @property
    def max_us(self) -> float:
        return float(self.stats[3])

    def add(self, seconds: float) -> None:
        _bin(self.fine, self.coarse, self.stats, seconds * 1e6)

    def percentile(self, p: float) -> float:
        """Upper edge of the bin holding the p-th percentile [us] (0 without samples)."""
        count = self.count
        if not count:
            return 0.0
        rank = max(1, math.ceil(p / 100.0 * count))
        seen = np.cumsum(self.fine)
        if seen[-1] >= rank:
            return min((int(np.searchsorted(seen, rank)) + 1) * self.FINE_US, self.max_us)
        seen = seen[-1] + np.cumsum(self.coarse)
        if seen[-1] >= rank:
            return min(2000.0 + (int(np.searchsorted(seen, rank)) + 1) * self.COARSE_US, self.max_us)
        return self.max_us

    def summary(self) -> dict:
        count = self.count
        out = {"n": count, "mean": self.sum_us / count if count else 0.0}
        for name, p in (("p50", 50), ("p90", 90), ("p99", 99), ("p99_9", 99.9)):
            out[name] = self.percentile(p)
        out["max"] = self.max_us
        return out


@dataclass
class EmulatorReport:
    """What happened on the bus: printed at the end of ``edcal emulate`` and returned by :meth:`Emulator.run`."""

    wall_time_s: float = 0.0
    plant_time_s: float = 0.0
    frames_received: int = 0
    frames_sent: int = 0
    syncs: int = 0
    unknown_id: int = 0
    extended_id: int = 0
    error_frames: int = 0
    remote_unknown: int = 0
    send_failures: int = 0
    stop_reason: str = ""
    warnings: list[str] = field(default_factory=list)
    nodes: list[NodeReport] = field(default_factory=list)
    mode: str = "lock-step"
    cycle_period_s: float = 0.0
    #: Real time: wall time from the first SYNC to the end (plant time should track it).
    wall_since_first_sync_s: float = 0.0
    plant_advances: int = 0  # real time: integrations between SYNCs
    rpdo_held: int = 0  # SYNCs at which an enabled drive had no new RPDO (all nodes)
    rpdo_overwritten: int = 0
    frames_dropped_received: int = 0
    frames_dropped_sent: int = 0
    frames_corrupted: int = 0
    syncs_delayed: int = 0
    robot_resets: int = 0  # lock-step: NMT resets of every node that returned the robot to its start state
    #: uvcan only: frames meant for the emulator that it never got (its queue overflowed while
    #: it stalled), and copies its peers refused (None on other interfaces).
    bus_dropped_received: int | None = None
    bus_dropped_sent: int | None = None
    #: Percentile summaries [us]: sync_interval (between SYNC arrivals), feedback (SYNC received
    #: -> its feedback TPDOs handed to the bus), processing (SYNC received -> all its work done,
    #: its frames handed to the bus), bookkeeping (processing after the feedback), plant
    #: (plant.sample + plant.apply, or plant.sync), own (processing - plant).
    timing: dict = field(default_factory=dict)
    injections: list[dict] = field(default_factory=list)
    #: With the timing of a physical bus (``edcal emulate --bus-timing``): what the modelled
    #: wire carried (:meth:`plant_emulator.bus_timing.timed_bus.TimedBus.timing_report`); None without.
    bus_timing: dict | None = None
    #: The robot plant's profile (name, hash, path; docs/plant-profiles.md); None for the bench plant.
    plant_profile: dict | None = None

    def to_dict(self) -> dict:
        return asdict(self)

    def bad_traffic_total(self) -> int:
        return (self.unknown_id + self.extended_id + self.error_frames + self.remote_unknown
                + sum(n.traffic.bad_total() for n in self.nodes))

    def format_text(self) -> str:
        lines = [
            f"emulator stopped ({self.stop_reason}) after {self.wall_time_s:.1f} s wall time, "
            f"{self.plant_time_s:.4f} s plant time, {self.syncs} SYNC ({self.mode})",
            f"frames: {self.frames_received} received, {self.frames_sent} sent, "
            f"{self.send_failures} send failures",
            f"bus-level bad traffic: unknown id {self.unknown_id}, extended id {self.extended_id}, "
            f"error frames {self.error_frames}, RTR to unknown id {self.remote_unknown}",
        ]
        if self.plant_profile:
            lines.append(f"plant profile: {self.plant_profile['name']} (hash {self.plant_profile['hash']})")
        if self.mode == "real time" and self.syncs:
            lag = self.wall_since_first_sync_s - self.plant_time_s
            lines.append(
                f"real time: plant time {self.plant_time_s:.4f} s over {self.wall_since_first_sync_s:.4f} s "
                f"of wall time since the first SYNC (behind by {lag * 1e3:.3f} ms), "
                f"{self.plant_advances} integrations between SYNCs")
        if self.bus_dropped_received:
            lines.append(f"bus: {self.bus_dropped_received} frames for the emulator lost in its receive queue "
                         f"(it stalled), {self.bus_dropped_sent} copies refused by full peer queues")
        if self.bus_timing:
            lines.extend(_bus_timing_lines(self.bus_timing))
        lines.append(f"commands: {self.rpdo_held} SYNC with no new RPDO for an enabled drive (previous "
                     f"command held), {self.rpdo_overwritten} RPDO replaced before their SYNC")
        for name, label in (("sync_interval", "SYNC interval"), ("feedback", "SYNC -> feedback handed to the bus"),
                            ("processing", "SYNC processing"), ("bookkeeping", "  after the feedback"),
                            ("plant", "  of which plant"), ("own", "  emulator's own")):
            t = self.timing.get(name)
            if t and t["n"]:
                lines.append(f"{label} [us]: p50 {t['p50']:.1f}, p90 {t['p90']:.1f}, p99 {t['p99']:.1f}, "
                             f"p99.9 {t['p99_9']:.1f}, max {t['max']:.1f} (n {t['n']})")
        for n in self.nodes:
            t = n.traffic
            lines.append(
                f"node {n.node_id}: NMT {n.nmt_state}, {n.cia402_state} (0x{n.statusword:04X}), mode {n.mode_display}, "
                f"{n.syncs} SYNC, {n.tpdos_sent} TPDO, {n.emcy_sent} EMCY, {len(n.faults)} fault(s)")
            lines.append(
                f"  traffic: {t.sdo_requests} SDO ({t.sdo_malformed} malformed, {t.sdo_aborts_sent} aborted), "
                f"{t.rpdo_received} RPDO ({t.rpdo_wrong_length} wrong length, {t.pdo_not_operational} "
                f"not operational), NMT/SYNC wrong length {t.nmt_wrong_length}/{t.sync_wrong_length}, "
                f"RTR {t.rtr}, ignored in STOPPED {t.ignored_in_stopped}")
            for f in n.faults:
                lines.append(f"  fault {f.time_s:.3f} s after start: EMCY 0x{f.emcy_code:04X} {f.text}")
        if self.injections:
            lines.append(f"fault injection: {self.frames_dropped_received} frames dropped received, "
                         f"{self.frames_dropped_sent} dropped sent, {self.frames_corrupted} corrupted, "
                         f"{self.syncs_delayed} SYNC answered late")
            for inj in self.injections:
                when = "" if inj["first_s"] is None else (
                    f", first at {inj['first_s']:.4f} s" + (f", last at {inj['last_s']:.4f} s"
                                                             if inj["fired"] > 1 else ""))
                frames = f", {inj['frames']} frames" if "frames" in inj else ""
                lines.append(f"  {inj['spec']}: fired {inj['fired']} time(s){frames}{when}")
        lines.extend(f"warning: {w}" for w in self.warnings)
        return "\n".join(lines)


class SyncTiming:
    """The histograms of the SYNC path (:attr:`EmulatorReport.timing`), noted once per SYNC after
    its frames are out.

    :meth:`note` only stores the SYNC's four times in a preallocated block; a full block (and
    :meth:`summary`) is binned by one compiled call (:func:`_bin_syncs`), so a SYNC pays four
    stores for its statistics rather than six histogram updates in Python, and no SYNC waits
    long for the binning (a block is a few microseconds of it)."""

    NAMES = ("sync_interval", "feedback", "processing", "bookkeeping", "plant", "own")
    #: SYNCs per block
    BLOCK = 256

    def __init__(self) -> None:
        k = len(self.NAMES)
        self._fine = np.zeros((k, LatencyHistogram.FINE_BINS), np.int64)
        self._coarse = np.zeros((k, LatencyHistogram.COARSE_BINS), np.int64)
        self._stats = np.zeros((k, 4))
        for i, name in enumerate(self.NAMES):
            setattr(self, name, LatencyHistogram(self._fine[i], self._coarse[i], self._stats[i]))
        self._last_arrival = math.nan
        #: (arrival, fed, done, plant_s) of the SYNCs not binned yet, one after the other
        self._block = array("d", bytes(8 * 4 * self.BLOCK))
        self._rows = np.frombuffer(self._block, np.float64).reshape(self.BLOCK, 4)
        self._used = 0  # floats of the block in use
        self._bin()  # compiled (or loaded from the cache) now, not at the first full block

    def note(self, arrival: float, fed: float, done: float, plant_s: float) -> None:
        """A SYNC that arrived at ``arrival``, its feedback handed to the bus at ``fed``, all
        its work done at ``done``, ``plant_s`` of it in the plant."""
        block = self._block
        i = self._used
        block[i] = arrival
        block[i + 1] = fed
        block[i + 2] = done
        block[i + 3] = plant_s
        i += 4
        self._used = i
        if i == 4 * self.BLOCK:
            self._bin()

    def _bin(self) -> None:
        """Bin the SYNCs noted since the last time."""
        self._last_arrival = _bin_syncs(self._rows, self._used // 4, self._last_arrival,
                                        self._fine, self._coarse, self._stats)
        self._used = 0

    def summary(self) -> dict:
        self._bin()
        return {name: getattr(self, name).summary() for name in self.NAMES}


class EndReport:
    """Fills :attr:`data` (the running :class:`EmulatorReport`, whose counters the emulator's
    parts increment) with what is only read at the end or for a progress line."""

    def __init__(self, data: EmulatorReport, *, plant, bus, nodes, faults, clock, lockstep: bool):
        self.data = data
        self.timing = SyncTiming()
        self._plant = plant
        self._bus = bus
        self._nodes = nodes
        self._faults = faults
        self._clock = clock  # the plant clock: start time, first SYNC
        self._lockstep = lockstep
        profile = getattr(plant, "profile", None)
        data.plant_profile = profile.summary() if profile is not None else None

    def progress(self, now: float) -> EmulatorReport:
        """The report with its times brought up to ``now`` (for a progress line)."""
        r = self.data
        clock = self._clock
        r.plant_time_s = float(getattr(self._plant, "time_s", 0.0))
        r.wall_time_s = now - clock.t0 if clock.powered else 0.0
        r.wall_since_first_sync_s = (now - clock.first_sync) if clock.started else 0.0
        return r

    def check_period(self, od_period_us: int, cycle_period_s: float) -> None:
        """At the first SYNC: warn when the master's cycle period 0x1006 is not the one the
        plant integrates (lock-step) or the emulator runs its clock for (real time)."""
        plant_period = getattr(self._plant, "cycle_period_s", None) or cycle_period_s
        if not od_period_us or abs(od_period_us * 1e-6 - plant_period) <= 1e-9:
            return
        if self._lockstep:
            self.data.warnings.append(
                f"the master set the cycle period 0x1006 to {od_period_us} us but the plant integrates "
                f"{plant_period * 1e6:.0f} us per SYNC: plant time is not bus time")
        else:
            self.data.warnings.append(
                f"the master set the cycle period 0x1006 to {od_period_us} us but the emulator was "
                f"started for {plant_period * 1e6:.0f} us (its between-SYNC integration and "
                f"timer granularity follow that)")

    def final(self, now: float, stop_reason: str) -> EmulatorReport:
        r = self.progress(now)
        if self._lockstep:
            r.wall_since_first_sync_s = 0.0
        r.stop_reason = stop_reason or r.stop_reason
        t0 = self._clock.t0
        r.nodes = [n.report() for n in self._nodes]
        for n in r.nodes:  # fault times: seconds since the emulator started, not clock readings
            n.faults = [dataclasses.replace(f, time_s=f.time_s - t0) for f in n.faults]
        r.rpdo_held = sum(n.traffic.rpdo_held for n in r.nodes)
        r.rpdo_overwritten = sum(n.traffic.rpdo_overwritten for n in r.nodes)
        r.timing = self.timing.summary()
        r.injections = self._faults.report() if self._faults is not None else []
        if getattr(self._plant, "failed", False) and WORKSPACE_WARNING not in r.warnings:
            r.warnings.append(WORKSPACE_WARNING)
        stats = getattr(self._bus, "stats", None)
        if stats is not None and hasattr(stats, "rx_dropped"):
            r.bus_dropped_received, r.bus_dropped_sent = stats.rx_dropped, stats.tx_dropped
        timing = getattr(self._bus, "timing_report", None)
        if callable(timing):
            r.bus_timing = timing()
        return r


def _bus_timing_lines(t: dict) -> list[str]:
    """The modelled wire of ``--bus-timing``, for a person."""
    rate = f"{t['bitrate'] / 1e6:g} Mbit/s" + (f", data phase {t['data_bitrate'] / 1e6:g} Mbit/s"
                                              if t.get("data_bitrate") else "")
    fd = f" ({t['fd_frames']} offered in CAN FD, {t['brs_frames']} with BRS)" if t.get("fd_frames") else ""
    lines = [f"bus timing ({rate}): {t['frames']} frames crossed the wire{fd}, busy {t['busy_s']:.4f} s of "
             f"{t['span_s']:.4f} s (load {t['load_pct']:.1f} %), at most {t['max_backlog']} frames waiting"]
    for group, label in (("host", "host (controller) frames"), ("nodes", "drive frames")):
        w = t["wait_us"].get(group)
        if w and w["n"]:
            lines.append(f"  {label} waited for the wire [us]: p50 {w['p50']:.0f}, p99 {w['p99']:.0f}, "
                         f"max {w['max']:.0f} (n {w['n']})")
    dropped = t.get("dropped", {})
    if any(dropped.values()):
        lines.append(f"  dropped because a transmit queue was full: {dropped.get('host', 0)} host frames "
                     f"(queue {t['host_queue']}), {dropped.get('nodes', 0)} drive frames (queue {t['node_queue']} each)")
    late = t.get("delivery_late_us", {})
    if late.get("n"):
        lines.append(f"  delivered after the modelled end of the frame by [us]: p50 {late['p50']:.0f}, "
                     f"p99 {late['p99']:.0f}, max {late['max']:.0f} (the emulator's own delay)")
    return lines
