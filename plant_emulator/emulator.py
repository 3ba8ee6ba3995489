"""The emulator's bus loop: four emulated CiA 402 drives and one shared plant.

The :class:`Emulator` owns a python-can bus, the :class:`~plant_emulator.drive.DriveNode`
objects (node ids 1..4 = joints 1..4) and the plant. It routes every received frame
(NMT to all nodes, SYNC to the cycle orchestration, SDO/RPDO to the node whose COB-ID
it is), runs the nodes' timers (heartbeat, SDO timeout, SYNC watchdog) and, on each
SYNC, does the cycle of docs/bus-protocol.md, section 3 ("One cycle"), feedback first:

1. ``feedback = plant.sample([elapsed_s])``: the plant integrates up to this SYNC under the
   torque that was active and latches the encoders;
2. the synchronous TPDOs that map only position and velocity actual (the default TPDO2) go
   out at once, in one ``send_many`` on uvcan (packed straight into their frames when every
   node has the default mapping, :attr:`DriveNode.fast_sample`), else ``node.sync_sample``;
3. the bookkeeping: ``cmd, enabled = node.sync_command(now)`` for every node (RPDO1 received
   since the last SYNC takes effect now; without one the previous command stays; state
   machine, RPDO watchdog), ``plant.apply(cmd, enabled)``, then ``node.sync_feedback(...)``:
   protections (overspeed on the sampled velocity, the torque limit flag of the apply:
   statusword bit 11), the other synchronous TPDOs, TPDO1 on change, EMCY; these frames go
   out together after the feedback.

The physics is that of ``plant.sync`` (sample + apply is bit-identical to it): a sample does
not depend on the command applied at the same instant. On the bus only the order within a
SYNC changes: the feedback TPDOs come before the EMCY/TPDO1 this SYNC causes (docs/bus-protocol.md,
section 3). A plant with ``sync`` only is served in the combined order (commands, ``plant.sync``,
feedback, all frames at the end).

Two clocks for the plant:

* **lock-step** (``lockstep=True``): plant time moves only on SYNC, one cycle period per
  SYNC, so a run is deterministic and independent of the machine's speed. The wall clock
  (``clock``) drives heartbeats and the SYNC watchdog (0x2100:03 ms) only.
* **real time** (``lockstep=False``): plant time follows ``clock``. A SYNC integrates the
  wall time since the previous plant call (``plant.sample(elapsed_s=now - last)``); when no
  SYNC came for 1.5 nominal periods the loop integrates on its own (``plant.advance(now -
  last)``), so the robot keeps moving, and coasting, whatever the controller does; a drive
  that turns its torque off between SYNCs (SYNC watchdog, injected fault, NMT) does so at
  once. With ``advance_step_s`` (a plant that integrates in fixed sub-steps of that length
  and carries the rest: the robot plant) the loop integrates each sub-step between SYNCs as
  its end passes, the sub-step boundaries lying a quarter period before the SYNCs, so a SYNC
  on time only latches the encoders (and sees exactly the lock-step plant). The drives'
  watchdogs run in real time: 10 SYNC periods without RPDO (0x2100:01), 10 nominal periods
  0x1006 without SYNC (0x2100:02).

The plant interface: ``plant.sync(target_torque_unm: int64[n], enabled: bool[n]) -> feedback``
and, optionally, its halves ``plant.sample([elapsed_s]) -> feedback`` and
``plant.apply(target_torque_unm, enabled) -> torque_limited`` (real time: ``elapsed_s`` and
``plant.advance(elapsed_s)``), with ``feedback.position_counts`` (int64),
``velocity_counts_per_s`` (int64), ``torque_actual_nm`` (float64), ``torque_limited`` (bool),
plus ``plant.time_s``; ``plant.desc`` (optional) gives the drive ratings the object dictionary
reports (:mod:`plant_emulator.drive.ratings`).

The receive loop polls the bus without sleeping for ``busy_poll_s`` after each frame
(``busy_poll_s < 0``: always), through uvcan's ``recv_raw`` when the bus is uvcan, so a SYNC
is answered microseconds after it arrives; waking a sleeping process costs tens of
microseconds on these machines. The nodes' timers run right after a SYNC's work when they
would fall due within the next period, so they do not delay the next SYNC's answer. Fault
injection (:mod:`plant_emulator.faults`) hooks into the receive path, the SYNC and the send
path only when a plan asks for it.
"""

from __future__ import annotations

import dataclasses
import math
import os
import struct
import time
from collections import deque
from dataclasses import asdict, dataclass, field
from typing import Callable, Iterable

import can
import numpy as np

from drivers.cia402 import cob
from drivers.cia402.emcy import EmcyCode
from drivers.cia402.od import DriveDictionary
from drivers.units import nm_to_micro_nm
from drivers.frame import FLAG_BRS, FLAG_ERROR, FLAG_EXTENDED, FLAG_FD, FLAG_REMOTE, flags_of
from plant_emulator.drive import DriveNode, NodeReport
from plant_emulator.drive.ratings import rated_dictionary, ratings_of_plant
from plant_emulator.faults import FaultPlan, SyncActions

#: Real time: the loop integrates the plant itself after this many nominal periods without SYNC.
ADVANCE_AFTER_PERIODS = 1.5
#: Real time with a sub-stepped plant: no integration between SYNCs from this fraction of a
#: period before the expected SYNC until it came (one sub-step takes a few microseconds).
QUIET_BEFORE_SYNC = 0.05
#: ... and the sub-step boundaries lie this fraction of a period (at most half a sub-step)
#: before the SYNCs, so the step up to a SYNC is integrated before the SYNC arrives.
STEP_LEAD = 0.25
_NOT_PLAIN = FLAG_EXTENDED | FLAG_REMOTE | FLAG_ERROR
_FD_BITS = FLAG_FD | FLAG_BRS
#: Function codes of the transmit PDOs (TPDO1..4 = 0x180/0x280/0x380/0x480 + node id).
_TPDO_FUNCTIONS = frozenset((0x180, 0x280, 0x380, 0x480))
# Kinds of routed identifiers.
_R_RPDO, _R_SYNC, _R_NMT, _R_SDO = range(4)


class LatencyHistogram:
    """Durations in bins (0.25 us up to 2 ms, 25 us up to 200 ms, then one overflow bin):
    percentiles of runs of any length at a fixed memory and ~0.2 us per sample."""

    FINE_US, FINE_BINS = 0.25, 8000
    COARSE_US, COARSE_BINS = 25.0, 7920

    def __init__(self) -> None:
        self.fine = [0] * self.FINE_BINS
        self.coarse = [0] * self.COARSE_BINS
        self.overflow = 0
        self.count = 0
        self.max_us = 0.0
        self.sum_us = 0.0

    def add(self, seconds: float) -> None:
        us = seconds * 1e6
        if us < 2000.0:
            self.fine[int(us * 4.0) if us > 0.0 else 0] += 1
        elif us < 200000.0:
            self.coarse[int((us - 2000.0) * 0.04)] += 1
        else:
            self.overflow += 1
        self.count += 1
        self.sum_us += us
        if us > self.max_us:
            self.max_us = us

    def percentile(self, p: float) -> float:
        """Upper edge of the bin holding the p-th percentile [us] (0 without samples)."""
        if not self.count:
            return 0.0
        rank = max(1, math.ceil(p / 100.0 * self.count))
        seen = 0
        for i, n in enumerate(self.fine):
            seen += n
            if seen >= rank:
                return min((i + 1) * self.FINE_US, self.max_us)
        for i, n in enumerate(self.coarse):
            seen += n
            if seen >= rank:
                return min(2000.0 + (i + 1) * self.COARSE_US, self.max_us)
        return self.max_us

    def summary(self) -> dict:
        out = {"n": self.count, "mean": self.sum_us / self.count if self.count else 0.0}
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


class Emulator:
    """Emulated drives on a python-can bus, around one shared plant (see the module docstring).

    :param lockstep: plant time per SYNC (True) or wall-clock plant time (False).
    :param cycle_period_s: nominal SYNC period; default ``plant.cycle_period_s``, else 0x1006.
    :param busy_poll_s: after each frame, poll the bus without sleeping this long (< 0: always).
    :param faults: a :class:`~plant_emulator.faults.FaultPlan` (None: no injection).
    :param exit: what an injected power loss calls with the exit status (``os._exit``).
    :param advance_step_s: real time: the plant's fixed sub-step (it integrates wall time in
        steps of this length and carries the rest, like the robot plant); the loop then
        integrates each sub-step between SYNCs (see :meth:`_advance_due`). None: only when a
        SYNC is late.
    """

    def __init__(self, bus: can.BusABC, plant, *, node_ids: Iterable[int] = (1, 2, 3, 4),
                 eds_path: str | None = None, lockstep: bool = True,
                 clock: Callable[[], float] = time.monotonic, poll_interval_s: float = 1e-3,
                 recv_timeout_s: float = 0.02, busy_poll_s: float = 0.0,
                 cycle_period_s: float | None = None, faults: FaultPlan | None = None,
                 exit: Callable[[int], None] = os._exit, advance_step_s: float | None = None):
        if not lockstep and not callable(getattr(plant, "advance", None)):
            raise ValueError(
                f"real-time mode needs a plant with advance(elapsed_s) and sync(..., elapsed_s); "
                f"{type(plant).__name__} has no advance(): run it in lock-step mode")
        self.bus = bus
        self.plant = plant
        self.clock = clock
        self.lockstep = lockstep
        self._limit_reported = False
        # a plant that can integrate the coming period ahead (lock-step only)
        self._prepare = getattr(plant, "prepare", None) if lockstep else None
        self.recv_timeout_s = recv_timeout_s
        self.busy_poll_s = busy_poll_s
        self.faults = faults if faults else None
        self._exit = exit
        self.report_data = EmulatorReport(mode="lock-step" if lockstep else "real time")
        ratings = ratings_of_plant(plant)
        #: The fused feedback of a SYNC (see _build_sample_plan); None: to be built.
        self._sample_plan = None
        self.nodes = [DriveNode(nid, self._send, lockstep=lockstep,
                                dictionary=rated_dictionary(DriveDictionary.from_eds(eds_path, nid), ratings),
                                on_sample_plan_change=self._invalidate_sample_plan)
                      for nid in node_ids]
        # A plant that offers the two halves of a SYNC lets the feedback go out first.
        self._split = callable(getattr(plant, "sample", None)) and callable(getattr(plant, "apply", None))
        n = len(self.nodes)
        self._index_of = {node.node_id: i for i, node in enumerate(self.nodes)}
        period = cycle_period_s or getattr(plant, "cycle_period_s", None)
        if not period:
            period = int(self.nodes[0].read(0x1006)) * 1e-6 or 1e-4
        self.cycle_period_s = float(period)
        self.report_data.cycle_period_s = self.cycle_period_s
        self.poll_interval_s = poll_interval_s if lockstep else min(poll_interval_s, self.cycle_period_s)
        self._cmd = np.zeros(n, np.int64)
        #: FD/BRS flags of the TPDOs: those of the last SYNC (see _set_pdo_format)
        self._pdo_flags = 0
        self._enabled = np.zeros(n, bool)
        self._stop_requested = False
        self._stop_reason = ""
        self._dead = False
        self._next_poll = -math.inf
        self._routing_key: tuple[int, ...] = ()
        self._route: dict[int, tuple] = {}
        self._sync_ids: dict[int, list[int]] = {}
        self._started = False
        self._t0 = 0.0
        self._period_checked = False
        # sending: frames of a SYNC are collected and go out together
        self._batch: list[tuple[int, bytes]] | None = None
        self._held: deque[tuple[float, list[tuple[int, bytes]]]] = deque()
        # The raw fast path (uvcan, or a bus in front of it such as plant_emulator.bus_timing.timed_bus.TimedBus):
        # frames as (id, flags, data), a cycle's frames in one send_many.
        self._raw = all(callable(getattr(bus, name, None)) for name in ("recv_raw", "send_raw", "send_many"))
        self._msg_pool: list[can.Message] = []
        # real-time plant clock
        self._plant_started = False
        self._lead_pending = False
        self._plant_last = 0.0
        self._first_sync = 0.0
        self._advance_after_s = ADVANCE_AFTER_PERIODS * self.cycle_period_s
        if advance_step_s is not None and not 0.0 < advance_step_s <= self.cycle_period_s:
            raise ValueError(f"advance_step_s must be in (0, cycle period {self.cycle_period_s * 1e6:g} us], "
                             f"got {advance_step_s * 1e6:g} us")
        # Real time, a plant that integrates in fixed sub-steps: step between SYNCs (see _advance_due).
        self._advance_step_s = float(advance_step_s) if advance_step_s and not lockstep else 0.0
        self._step_lead_s = min(STEP_LEAD * self.cycle_period_s, 0.5 * self._advance_step_s)
        self._advance_guard_s = QUIET_BEFORE_SYNC * self.cycle_period_s
        self._grid_origin = 0.0  # wall time of the plant's sub-step boundary 0
        # timing statistics
        self._last_sync_arrival = None
        self.sync_interval = LatencyHistogram()
        self.feedback_time = LatencyHistogram()
        self.processing = LatencyHistogram()
        self.bookkeeping = LatencyHistogram()
        self.plant_time = LatencyHistogram()
        self.own_time = LatencyHistogram()
        # run() parameters (service() checks them)
        self._deadline = math.inf
        self._max_syncs = math.inf
        self._stop_condition: Callable[[], bool] | None = None
        self._progress: Callable[[EmulatorReport], None] | None = None
        self._progress_interval_s = 5.0
        self._next_progress = math.inf
        self._frozen: dict[int, int] = {}  # node index -> frozen position [counts]
        self._next_service = -math.inf  # when service() is next due (run() loop)
        # Received frames need no look by the fault plan (run() may take the RPDO shortcut).
        self._rx_plain = self.faults is None or not self.faults.drops_received
        # Nor do the SYNCs and what they send (the fused feedback may be used).
        self._plain_sync = self.faults is None or not (self.faults.acts_at_sync or self.faults.acts_on_sent)
        # The unit kernels compile (or load from numba's cache) on first call; do it now
        # rather than inside the first SYNC, where it would stall the heartbeats.
        nm_to_micro_nm(0.0)

    # ------------------------------------------------------------------ control

    def start(self) -> None:
        """Power the drives on: each sends its boot-up message."""
        now = self.clock()
        self._t0 = now
        for node in self.nodes:
            node.boot(now)
        self._started = True
        self._refresh_routing()

    def request_stop(self, reason: str = "stop requested") -> None:
        """Ask :meth:`run` to return (safe from a signal handler)."""
        self._stop_reason = reason
        self._stop_requested = True

    def run(self, *, duration_s: float | None = None, max_syncs: int | None = None,
            stop: Callable[[], bool] | None = None,
            progress: Callable[[EmulatorReport], None] | None = None,
            progress_interval_s: float = 5.0) -> EmulatorReport:
        """Serve the bus until stopped; returns the end report.

        Stops on :meth:`request_stop` (SIGINT/SIGTERM in ``edcal emulate``), after
        ``duration_s`` of wall time, after ``max_syncs`` SYNC, or when ``stop()`` is true
        (checked every poll interval).
        """
        if not self._started:
            self.start()
        clock = self.clock
        self._deadline = self._t0 + duration_s if duration_s is not None else math.inf
        self._max_syncs = max_syncs if max_syncs is not None else math.inf
        self._stop_condition = stop
        self._progress = progress
        self._progress_interval_s = progress_interval_s
        self._next_progress = clock() + progress_interval_s
        if self.report_data.syncs >= self._max_syncs:
            self.request_stop(f"{max_syncs} SYNC served")
        receive = self.bus.recv_raw if self._raw else self._receive_message
        dispatch = self._dispatch
        report = self.report_data
        busy = self.busy_poll_s
        spin_always = busy < 0
        spin_until = -math.inf
        cap = self.recv_timeout_s
        now = clock()
        self._next_service = self.service(now)
        try:
            while not self._stop_requested:
                if spin_always or now < spin_until:
                    frame = receive(0.0)
                else:
                    frame = receive(min(cap, max(0.0, self._next_service - now)))
                now = clock()
                if frame is not None:
                    cob_id, flags, data = frame
                    route = self._route.get(cob_id)
                    if route is not None and not flags & _NOT_PLAIN and self._rx_plain:
                        # the cyclic cases of _dispatch, inlined
                        kind = route[0]
                        if kind == _R_RPDO:
                            report.frames_received += 1
                            route[1].on_rpdo(route[2], data, now)
                        elif kind == _R_SYNC and not data:
                            report.frames_received += 1
                            if flags & _FD_BITS != self._pdo_flags:
                                self._set_pdo_format(flags)
                            self._on_sync(route[1], now)
                        else:
                            dispatch(cob_id, flags, data, now)
                    else:
                        dispatch(cob_id, flags, data, now)
                    if busy > 0:
                        spin_until = now + busy
                    if now < self._next_service:
                        continue  # take the next frame before anything else
                if now >= self._next_service:
                    self._next_service = self.service(now)
        except can.CanError as exc:
            self.request_stop(f"bus error: {exc}")
        return self.report()

    def service(self, now: float) -> float:
        """Work between frames: held frames due, the real-time plant clock, the nodes' timers,
        time-triggered injections, progress and stop conditions. Returns when it is next due."""
        held = self._held
        while held and now >= held[0][0]:
            self._transmit(held.popleft()[1])
        next_due = self._next_poll
        if not self.lockstep and self._plant_started:
            due = self._advance_due()
            if now >= due:
                self._advance_plant(now)
                due = self._advance_due()
            next_due = min(next_due, due)
        if now >= self._next_poll:
            self.poll(now)
            if not self.lockstep:
                plan = self.faults
                if plan is not None and plan.acts_between_syncs:
                    for inj in plan.due_between_syncs(now - self._t0):
                        self._apply_injection(inj, now)
                self._torque_off_between_syncs(now)
            if now >= self._deadline:
                self.request_stop("duration reached")
            elif self._stop_condition is not None and self._stop_condition():
                self.request_stop("stop condition")
            if self._progress is not None and now >= self._next_progress:
                self._next_progress = now + self._progress_interval_s
                self._progress(self._refresh_report_numbers(now))
            next_due = min(self._next_poll, next_due)
        if held:
            next_due = min(next_due, held[0][0])
        return next_due

    def poll(self, now: float) -> None:
        """The nodes' timers (heartbeat, SDO timeout, SYNC watchdog, event TPDOs)."""
        self._next_poll = now + self.poll_interval_s
        for node in self.nodes:
            node.poll(now)
        self._refresh_routing()

    # ------------------------------------------------------------------ receiving

    def _receive_message(self, timeout: float):
        msg = self.bus.recv(timeout=timeout)
        if msg is None:
            return None
        return _frame_of(msg)

    def handle(self, msg: can.Message, now: float | None = None) -> None:
        """Route one received frame. Bad frames are counted, never raised."""
        cob_id, flags, data = _frame_of(msg)
        self._dispatch(cob_id, flags, data, self.clock() if now is None else now)

    def _dispatch(self, cob_id: int, flags: int, data, now: float) -> None:
        r = self.report_data
        r.frames_received += 1
        plan = self.faults
        if plan is not None and plan.drops_received and plan.drop_received(cob_id, r.syncs, self._fault_time(now)):
            r.frames_dropped_received += 1
            return
        if not flags & _NOT_PLAIN:
            route = self._route.get(cob_id)
            if route is not None:
                kind = route[0]
                if kind == _R_RPDO:
                    route[1].on_rpdo(route[2], data, now)
                    return
                if kind == _R_SYNC:
                    if flags & _FD_BITS != self._pdo_flags:
                        self._set_pdo_format(flags)
                    if len(data) != 0:
                        # CiA 301: SYNC is empty unless a SYNC counter (0x1019) is configured;
                        # this drive has none.
                        for i in route[1]:
                            self.nodes[i].traffic.sync_wrong_length += 1
                        return
                    self._on_sync(route[1], now)
                    return
                if kind == _R_NMT:
                    for node in self.nodes:
                        node.on_nmt(data, now)
                else:
                    route[1].on_frame(cob_id, data, now)
                self._refresh_routing()
                if not self.lockstep:
                    self._torque_off_between_syncs(now)
                return
            r.unknown_id += 1
            return
        self._dispatch_special(cob_id, flags, data, now)

    def _dispatch_special(self, cob_id: int, flags: int, data, now: float) -> None:
        """Error, extended and remote frames (rare: counted, the RTR ones by their node)."""
        r = self.report_data
        if flags & FLAG_ERROR:
            r.error_frames += 1
            return
        if flags & FLAG_EXTENDED:
            r.extended_id += 1
            return
        if cob_id == cob.NMT:
            for node in self.nodes:
                node.on_nmt(b"", now)
            self._refresh_routing()
            return
        if cob_id in self._sync_ids:
            for i in self._sync_ids[cob_id]:
                self.nodes[i].traffic.sync_wrong_length += 1
            return
        route = self._route.get(cob_id)
        if route is not None:
            node = route[1]
            node.on_frame(cob_id, b"", now, is_remote=True)
            return
        # Remote requests for a node's TPDO identifier are the node's to count.
        for node in self.nodes:
            if node.on_frame(cob_id, b"", now, is_remote=True):
                break
        else:
            r.remote_unknown += 1

    # ------------------------------------------------------------------ SYNC

    def _on_sync(self, node_indices: list[int], now: float) -> None:
        """One SYNC (the cycle of the module docstring); ``now`` is its arrival."""
        r = self.report_data
        r.syncs += 1
        k = r.syncs
        if self._split:
            t_fed, plant_s = self._sync_split(node_indices, now, k)
        else:
            t_fed, plant_s = self._sync_combined(node_indices, now, k)
        done = self.clock()
        # Statistics and checks after the frames are out: none of this is on the SYNC's path.
        if not self._period_checked:
            self._check_period()
        last = self._last_sync_arrival
        if last is not None:
            self.sync_interval.add(now - last)
        self._last_sync_arrival = now
        self.feedback_time.add(t_fed - now)
        self.processing.add(done - now)
        self.bookkeeping.add(done - t_fed)
        self.plant_time.add(plant_s)
        self.own_time.add(done - now - plant_s)
        if k >= self._max_syncs:
            self.request_stop(f"{k} SYNC served")
        # The nodes' timers fall due at any phase of the cycle; while the next SYNC is a
        # period away, run them now rather than when they would delay that SYNC's answer.
        if self._next_poll < done + self.cycle_period_s:
            self._next_poll = done
            if done < self._next_service:
                self._next_service = done

    def _sample_elapsed(self, now: float) -> float:
        """Real time: the wall time the plant integrates at this SYNC (the first starts it)."""
        if self._plant_started:
            elapsed = now - self._plant_last
        else:
            elapsed = 0.0  # plant time starts here: the first SYNC only applies and samples
            self._plant_started = True
            self._first_sync = now
            self._grid_origin = now - self._step_lead_s
            self._lead_pending = self._step_lead_s > 0.0
        self._plant_last = now
        return elapsed if elapsed > 0.0 else 1e-12

    def _place_step_grid(self) -> None:
        """After the first SYNC: carry ``STEP_LEAD`` into the plant's sub-step remainder, so its
        boundaries lie that long before the SYNCs (no integration: less than a sub-step)."""
        self._lead_pending = False
        self.plant.advance(self._step_lead_s)

    def _sync_split(self, node_indices: list[int], now: float, k: int) -> tuple[float, float]:
        """Sample, send the feedback, then the drives' bookkeeping and the new commands.

        Returns when the feedback was handed to the bus and the time spent in the plant.
        """
        clock = self.clock
        plant = self.plant
        # 1. integrate up to this SYNC under the active torque, latch the encoders
        t_plant = clock()
        if self.lockstep:
            fb = plant.sample()
        elif self._plant_started:
            elapsed = now - self._plant_last
            self._plant_last = now
            fb = plant.sample(elapsed if elapsed > 0.0 else 1e-12)
        else:
            fb = plant.sample(self._sample_elapsed(now))
        t_sampled = clock()
        pos = fb.position_counts.tolist()
        vel = fb.velocity_counts_per_s.tolist()
        # 2. the feedback TPDOs, in one write
        fast = self._sample_plan
        if (self._plain_sync and fast is not None and fast[0] is node_indices and fast[1] is not None
                and -fast[3] < min(vel) and max(vel) < fast[3] and not self._frozen and not self._dead):
            # the common case: every node's feedback packed straight into its frame
            try:
                fast[1](pos, vel)
            except struct.error:  # beyond i32: the nodes saturate (below)
                pass
            else:
                try:
                    self.bus.send_many(fast[2])
                    self.report_data.frames_sent += len(fast[2])
                except can.CanError:
                    self.report_data.send_failures += len(fast[2])
                t_fed = clock()
                return t_fed, self._sync_bookkeeping(node_indices, now, k, fb, pos, vel, True, None, None,
                                                     t_sampled - t_plant)
        nodes = self.nodes
        plan = self.faults
        acts = None
        if plan is not None and plan.acts_at_sync:
            acts = plan.at_sync(k, self._fault_time(now))
            if acts is not None:
                self._apply_sample_actions(acts, pos)
        if self._frozen:
            for i, p in self._frozen.items():
                pos[i] = p
                vel[i] = 0
        injected = acts is not None or (plan is not None and plan.acts_on_sent)
        if self._dead:
            return clock(), t_sampled - t_plant  # power loss at this SYNC: the drives say nothing
        if fast is None or fast[0] is not node_indices:
            self._build_sample_plan(node_indices)  # for the next SYNC
        early: list[tuple[int, bytes]] = []
        for i in node_indices:
            nodes[i].sync_sample(pos[i], vel[i], now, early)
        if injected:
            if acts is not None and acts.delay is not None:
                pass  # held together with the rest of the SYNC's frames, after the bookkeeping
            else:
                self._flush_injected(early, acts, k, now)
                early = []
        elif early:
            self._transmit(early)
            early = []
        t_fed = clock()
        return t_fed, self._sync_bookkeeping(node_indices, now, k, fb, pos, vel, False, acts, early,
                                             t_sampled - t_plant)

    def _sync_bookkeeping(self, node_indices: list[int], now: float, k: int, fb, pos: list[int],
                          vel: list[int], fused: bool, acts: SyncActions | None,
                          early: list[tuple[int, bytes]] | None, plant_s: float) -> float:
        """The rest of a SYNC once its feedback is out: new commands, state machines,
        watchdogs, ``plant.apply``, protections, TPDO1/EMCY. ``early``: feedback frames an
        injected delay holds with these. Returns the time spent in the plant (``plant_s``, the
        sample's, plus the apply's)."""
        clock = self.clock
        nodes = self.nodes
        plant = self.plant
        plan = self.faults
        injected = acts is not None or (plan is not None and plan.acts_on_sent)
        cmd, enabled = self._cmd, self._enabled
        self._batch = batch = []
        try:
            for i in node_indices:
                cmd[i], enabled[i] = nodes[i].sync_command(now)
            t_apply = clock()
            lim = plant.apply(cmd, enabled).tolist()
            if not self._limit_reported and getattr(plant, "failed", False):
                # The mechanism reached the end of its travel (a leg stretched out or folded):
                # on a real robot a hard stop; the drives fault with the profile's code.
                self._limit_reported = True
                for i in node_indices:
                    nodes[i].inject_fault(EmcyCode.POSITION_LIMIT, "the mechanism reached the end of its travel")
            if self._lead_pending:
                self._place_step_grid()
            plant_s += clock() - t_apply
            tq = fb.torque_actual_nm.tolist()
            if acts is not None:
                for inj in acts.faults:
                    self._apply_injection(inj, now)
            for i in node_indices:
                nodes[i].sync_feedback(pos[i], vel[i], tq[i], lim[i], now, sampled=fused)
        finally:
            self._batch = None
        if injected:
            if early:
                batch = early + batch
            self._flush_injected(batch, acts, k, now)
        elif batch:
            self._transmit(batch)
        if self._prepare is not None:
            # lock-step: integrate the coming period now, while the controller computes, so
            # the next SYNC only latches the encoders (bit-identical, see Plant.prepare)
            t_prep = clock()
            self._prepare()
            plant_s += clock() - t_prep
        return plant_s

    def _sync_combined(self, node_indices: list[int], now: float, k: int) -> tuple[float, float]:
        """A plant with ``sync`` only: commands, plant, feedback, the frames together at the end."""
        clock = self.clock
        nodes = self.nodes
        cmd, enabled = self._cmd, self._enabled
        self._batch = batch = []
        try:
            for i in node_indices:
                cmd[i], enabled[i] = nodes[i].sync_command(now)
            plant = self.plant
            t_plant = clock()
            if self.lockstep:
                fb = plant.sync(cmd, enabled)
            else:
                fb = plant.sync(cmd, enabled, self._sample_elapsed(now))
                if self._lead_pending:
                    self._place_step_grid()
            plant_s = clock() - t_plant
            pos = fb.position_counts.tolist()
            vel = fb.velocity_counts_per_s.tolist()
            tq = fb.torque_actual_nm.tolist()
            lim = fb.torque_limited.tolist()
            acts = None
            plan = self.faults
            if plan is not None and plan.acts_at_sync:
                acts = plan.at_sync(k, self._fault_time(now))
                if acts is not None:
                    self._apply_sample_actions(acts, pos)
                    if acts.die is None:
                        for inj in acts.faults:
                            self._apply_injection(inj, now)
            if self._frozen:
                for i, p in self._frozen.items():
                    pos[i] = p
                    vel[i] = 0
            for i in node_indices:
                nodes[i].sync_feedback(pos[i], vel[i], tq[i], lim[i], now)
        finally:
            self._batch = None
        if acts is not None or (plan is not None and plan.acts_on_sent):
            self._flush_injected(batch, acts, k, now)
        elif batch:
            self._transmit(batch)
        return clock(), plant_s

    def _set_pdo_format(self, sync_flags: int) -> None:
        """The drives answer in the format of the SYNC: CAN FD (with bit-rate switching) when the
        master sends its SYNC so, as drives on a CAN FD bus are configured to. Only the TPDOs
        change; EMCY, SDO and heartbeats stay classic."""
        self._pdo_flags = sync_flags & _FD_BITS
        self._sample_plan = None

    def _invalidate_sample_plan(self) -> None:
        """A node's early TPDOs changed (PDO mapping, NMT state): rebuild the fused plan."""
        self._sample_plan = None

    def _build_sample_plan(self, indices: list[int]) -> None:
        """The feedback TPDOs of the nodes ``indices`` (those of one SYNC), packed straight into
        the frames that go out (uvcan ``send_many``), when every one of them has a
        :attr:`DriveNode.fast_sample`: ``(indices, pack(positions, velocities), messages, the
        speed [counts/s] from which a node keeps its feedback for after its bookkeeping)``; else
        ``(indices, None, [], 0.0)``."""
        plan = (indices, None, [], 0.0)
        if self._raw and indices:
            fast = [self.nodes[i].fast_sample for i in indices]
            if all(f is not None for f in fast):
                packers, msgs = [], []
                for i, (cob_id, codec, _) in zip(indices, fast):
                    buf = bytearray(codec.size)
                    packers.append((codec.pack_into, buf, i))
                    msg = can.Message(arbitration_id=cob_id, data=buf, is_extended_id=False,
                                      is_fd=bool(self._pdo_flags & FLAG_FD), bitrate_switch=bool(self._pdo_flags & FLAG_BRS))
                    msg.data = buf  # the frame's data is this buffer, repacked at each SYNC
                    msgs.append(msg)
                plan = (indices, _packer(packers), msgs, min(f[2] for f in fast))
        self._sample_plan = plan

    def _advance_due(self) -> float:
        """Real time: when to integrate between SYNCs next.

        Without ``advance_step_s``: when no SYNC came for 1.5 periods (then every 1.5 periods),
        so the robot moves, and coasts, whatever the master does. With it (a plant that
        integrates in fixed sub-steps and carries the rest): at each sub-step boundary, as it
        passes, except in the quiet time just before the expected SYNC (until the SYNC is late
        by half a period); the boundaries lie ``STEP_LEAD`` of a period before the SYNCs (the
        first SYNC sets the phase), so a SYNC on schedule finds the plant integrated up to it
        and only latches the encoders, and one off schedule integrates at most about a
        sub-step.
        """
        last = self._plant_last
        h = self._advance_step_s
        if not h:
            return last + self._advance_after_s
        origin = self._grid_origin
        boundary = origin + (math.floor((last - origin) / h + 1e-6) + 1) * h + 1e-8
        last_sync = self._last_sync_arrival if self._last_sync_arrival is not None else last
        resume = last_sync + self._advance_after_s
        if last_sync + self.cycle_period_s - self._advance_guard_s <= boundary < resume:
            return resume
        return boundary

    def _advance_plant(self, now: float) -> None:
        """Real time, no SYNC for a while: integrate up to ``now`` under the active command."""
        self.plant.advance(now - self._plant_last)
        self._plant_last = now
        self.report_data.plant_advances += 1

    def _torque_off_between_syncs(self, now: float) -> None:
        """Real time: a drive that switched its power stage off since the last SYNC (watchdog,
        fault, NMT, SDO) stops applying torque now, not at the next SYNC."""
        if not self._plant_started:
            return
        cmd, enabled = self._cmd, self._enabled
        changed = False
        for i, node in enumerate(self.nodes):
            if enabled[i] and not node.torque_enabled:
                cmd[i] = 0
                enabled[i] = False
                changed = True
        if changed:
            # Integrate to now with the old command, then apply the new one (the samples
            # this takes are not sent: the next SYNC's velocity covers the time since).
            self.plant.sync(cmd, enabled, max(now - self._plant_last, 1e-12))
            self._plant_last = now

    def _check_period(self) -> None:
        self._period_checked = True
        plant_period = getattr(self.plant, "cycle_period_s", None) or self.cycle_period_s
        od_period_us = int(self.nodes[0].read(0x1006))
        if od_period_us and abs(od_period_us * 1e-6 - plant_period) > 1e-9:
            if self.lockstep:
                self.report_data.warnings.append(
                    f"the master set the cycle period 0x1006 to {od_period_us} us but the plant integrates "
                    f"{plant_period * 1e6:.0f} us per SYNC: plant time is not bus time")
            else:
                self.report_data.warnings.append(
                    f"the master set the cycle period 0x1006 to {od_period_us} us but the emulator was "
                    f"started for {plant_period * 1e6:.0f} us (its between-SYNC integration and "
                    f"timer granularity follow that)")

    def _refresh_routing(self) -> None:
        key = tuple(n.routing_version for n in self.nodes)
        if key == self._routing_key:
            return
        self._routing_key = key
        sync_ids: dict[int, list[int]] = {}
        route: dict[int, tuple] = {}
        for i, node in enumerate(self.nodes):
            sync_ids.setdefault(node.sync_cob_id, []).append(i)
            for cob_id, channel in node.receive_routes():
                route[cob_id] = (_R_SDO, node) if channel is None else (_R_RPDO, node, channel)
        for cob_id, indices in sync_ids.items():
            route[cob_id] = (_R_SYNC, indices)
        route[cob.NMT] = (_R_NMT,)  # NMT first, SYNC second, then the nodes' own (as CiA 301 ranks them)
        self._sync_ids = sync_ids
        self._route = route

    # ------------------------------------------------------------------ fault injection

    def _fault_time(self, now: float) -> float:
        """The time injections are scheduled in: plant time (lock-step), wall time since start."""
        if self.lockstep:
            return float(getattr(self.plant, "time_s", 0.0))
        return now - self._t0

    def _apply_sample_actions(self, acts: SyncActions, pos: list[int]) -> None:
        """What an injection does to a SYNC before its feedback goes out: power loss, freezing
        (the drive faults of ``acts`` come later, with the bookkeeping, as a drive's own would)."""
        if acts.die is not None:
            self._power_loss(acts.die)
            return
        for inj in acts.freeze:
            self._frozen[inj.joint] = pos[inj.joint]
        for inj in acts.thaw:
            self._frozen.pop(inj.joint, None)

    def _apply_injection(self, inj, now: float) -> None:
        """A drive fault or power loss (at a SYNC or, in real time, between SYNCs)."""
        if inj.kind == "die":
            self._power_loss(inj)
            return
        node = self.nodes[self._index_of[inj.node]]
        node.inject_fault(inj.code, f"injected fault ({inj.spec})")

    def _power_loss(self, inj) -> None:
        self._dead = True
        self._batch = None
        self._held.clear()
        try:
            os.write(2, f"emulate: injected power loss ({inj.spec}): exiting with status {inj.status}, "
                        "no goodbye frames\n".encode())
        except OSError:
            pass
        self._exit(inj.status)
        # Only reached when ``exit`` returns (tests): the drives stay silent from now on.
        self.request_stop(f"power loss injected ({inj.spec})")

    def _flush_injected(self, batch: list[tuple[int, bytes]], acts: SyncActions | None, k: int,
                        now: float) -> None:
        plan = self.faults
        corrupt = []
        if acts is not None:
            for inj in acts.corrupt:
                nodes = self.nodes if inj.node is None else [self.nodes[self._index_of[inj.node]]]
                ids = frozenset(cob_id for node in nodes for cob_id in node.sync_tpdo_ids())
                corrupt.append((inj, ids))
        t = self._fault_time(now)
        before = sum(i.frames for i, _ in corrupt)
        sent = plan.outgoing(batch, k, t, corrupt)
        r = self.report_data
        r.frames_corrupted += sum(i.frames for i, _ in corrupt) - before
        r.frames_dropped_sent += len(batch) - len(sent)
        if acts is not None and acts.delay is not None and sent:
            acts.delay.note(t, len(sent))
            r.syncs_delayed += 1
            release = now + acts.delay.delay_s
            self._held.append((release, sent))
            if release < self._next_service:
                self._next_service = release
            return
        if sent:
            self._transmit(sent)

    # ------------------------------------------------------------------ sending

    def _send(self, cob_id: int, data: bytes) -> None:
        """What the nodes send through: collected during a SYNC, else sent at once."""
        batch = self._batch
        if batch is not None:
            batch.append((cob_id, data))
            return
        frames = [(cob_id, data)]
        plan = self.faults
        if plan is not None and plan.acts_on_sent:
            frames = plan.outgoing(frames, self.report_data.syncs, self._fault_time(self.clock()))
            self.report_data.frames_dropped_sent += 1 - len(frames)
        if frames:
            self._transmit(frames)

    def _transmit(self, frames: list[tuple[int, bytes]]) -> None:
        if self._dead:
            return
        r = self.report_data
        bus = self.bus
        fd_flags = bool(self._pdo_flags)
        brs = bool(self._pdo_flags & FLAG_BRS)
        try:
            if self._raw:
                if len(frames) == 1:
                    cob_id = frames[0][0]
                    bus.send_raw(cob_id, frames[0][1], self._pdo_flags if (cob_id & 0x780) in _TPDO_FUNCTIONS else 0)
                else:
                    pool = self._msg_pool
                    while len(pool) < len(frames):
                        pool.append(can.Message(is_extended_id=False))
                    msgs = pool[:len(frames)]
                    for m, (cob_id, data) in zip(msgs, frames):
                        m.arbitration_id = cob_id
                        m.data = data
                        m.dlc = len(data)
                        fd = fd_flags and (cob_id & 0x780) in _TPDO_FUNCTIONS
                        m.is_fd = fd
                        m.bitrate_switch = fd and brs
                    bus.send_many(msgs)
                r.frames_sent += len(frames)
                return
        except can.CanError:
            r.send_failures += len(frames)
            return
        for cob_id, data in frames:
            try:
                fd = fd_flags and (cob_id & 0x780) in _TPDO_FUNCTIONS
                bus.send(can.Message(arbitration_id=cob_id, data=data, is_extended_id=False, is_fd=fd,
                                     bitrate_switch=fd and brs))
                r.frames_sent += 1
            except can.CanError:
                r.send_failures += 1

    # ------------------------------------------------------------------ report

    def _refresh_report_numbers(self, now: float) -> EmulatorReport:
        r = self.report_data
        r.plant_time_s = float(getattr(self.plant, "time_s", 0.0))
        r.wall_time_s = now - self._t0 if self._started else 0.0
        r.wall_since_first_sync_s = (now - self._first_sync) if self._plant_started else 0.0
        return r

    def report(self) -> EmulatorReport:
        r = self._refresh_report_numbers(self.clock())
        if self.lockstep:
            r.wall_since_first_sync_s = 0.0
        r.stop_reason = self._stop_reason or r.stop_reason
        r.nodes = [n.report() for n in self.nodes]
        for n in r.nodes:  # fault times: seconds since the emulator started, not clock readings
            n.faults = [dataclasses.replace(f, time_s=f.time_s - self._t0) for f in n.faults]
        r.rpdo_held = sum(n.traffic.rpdo_held for n in r.nodes)
        r.rpdo_overwritten = sum(n.traffic.rpdo_overwritten for n in r.nodes)
        r.timing = {"sync_interval": self.sync_interval.summary(), "feedback": self.feedback_time.summary(),
                    "processing": self.processing.summary(), "bookkeeping": self.bookkeeping.summary(),
                    "plant": self.plant_time.summary(), "own": self.own_time.summary()}
        r.injections = self.faults.report() if self.faults is not None else []
        warning = ("the mechanism left its reachable workspace: the plant stopped integrating and "
                   "the encoders hold their last values")
        if getattr(self.plant, "failed", False) and warning not in r.warnings:
            r.warnings.append(warning)
        stats = getattr(self.bus, "stats", None)
        if stats is not None and hasattr(stats, "rx_dropped"):
            r.bus_dropped_received, r.bus_dropped_sent = stats.rx_dropped, stats.tx_dropped
        timing = getattr(self.bus, "timing_report", None)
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


def _packer(packers: list[tuple[Callable, bytearray, int]]) -> Callable[[list[int], list[int]], None]:
    """``pack(positions, velocities)``: each ``pack_into(buffer, 0, position, velocity)``; for
    four drives without the loop (this runs at every SYNC, before the feedback goes out)."""
    if len(packers) == 4:
        (a, ba, ia), (b, bb, ib), (c, bc, ic), (d, bd, id_) = packers

        def pack4(pos: list[int], vel: list[int]) -> None:
            a(ba, 0, pos[ia], vel[ia])
            b(bb, 0, pos[ib], vel[ib])
            c(bc, 0, pos[ic], vel[ic])
            d(bd, 0, pos[id_], vel[id_])
        return pack4

    def pack(pos: list[int], vel: list[int]) -> None:
        for f, buf, i in packers:
            f(buf, 0, pos[i], vel[i])
    return pack


def _frame_of(msg: can.Message) -> tuple[int, int, bytes | bytearray]:
    """(identifier, uvcan-style flags, data) of a python-can message."""
    return msg.arbitration_id, flags_of(msg), (msg.data if not msg.is_remote_frame else b"")
