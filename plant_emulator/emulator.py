"""The emulator's bus loop: four emulated CiA 402 drives and one shared plant.

The :class:`Emulator` owns a python-can bus, the :class:`~plant_emulator.drive.DriveNode`
objects (node ids 1..4 = joints 1..4) and the plant, and composes the parts that do the work:

* :class:`~plant_emulator.routing.Router`: where a received frame goes (NMT to all nodes, SYNC
  to the cycle, SDO/RPDO to the node whose COB-ID it is); the receive loop (:meth:`Emulator.run`)
  takes the cyclic cases from its table itself;
* :class:`~plant_emulator.sync_cycle.SyncCycle`: one SYNC, feedback first (docs/bus-protocol.md,
  section 3, "One cycle"): ``plant.sample``, the feedback TPDOs in one ``send_many``, then the
  drives' bookkeeping, ``plant.apply`` and the rest of the SYNC's frames;
* the plant clock (:mod:`plant_emulator.plant_clock`): lock-step (plant time moves one cycle
  period per SYNC; the wall clock ``clock`` drives heartbeats and the SYNC watchdog 0x2100:03 ms
  only) or real time (plant time follows ``clock``; between SYNCs the loop integrates on its
  own, so the robot keeps moving, and coasting, whatever the controller does; the drives'
  watchdogs run in real time: 10 SYNC periods without RPDO (0x2100:01), 10 nominal periods
  0x1006 without SYNC (0x2100:02));
* :class:`~plant_emulator.transmit.Transmitter`: the one send path, in the raw form of
  :class:`drivers.frame.RawBus` (any python-can bus through :func:`drivers.frame.raw_bus`);
* :class:`~plant_emulator.fault_hooks.FaultHooks`: fault injection (:mod:`plant_emulator.faults`)
  on the receive path, the SYNC and the send path, only when a plan asks for it;
* :class:`~plant_emulator.report.EndReport`: the end report and the SYNC timing histograms.

The physics is that of ``plant.sync`` (sample + apply is bit-identical to it): a sample does
not depend on the command applied at the same instant. On the bus only the order within a
SYNC changes: the feedback TPDOs come before the EMCY/TPDO1 this SYNC causes. A plant with
``sync`` only is served in the combined order (commands, ``plant.sync``, feedback, all frames
at the end).

The plant interface: ``plant.sync(target_torque_unm: int64[n], enabled: bool[n]) -> feedback``
and, optionally, its halves ``plant.sample([elapsed_s]) -> feedback`` and
``plant.apply(target_torque_unm, enabled) -> torque_limited`` (real time: ``elapsed_s`` and
``plant.advance(elapsed_s)``), with ``feedback.position_counts`` (int64),
``velocity_counts_per_s`` (int64), ``torque_actual_nm`` (float64), ``torque_limited`` (bool),
plus ``plant.time_s``; ``plant.desc`` (optional) gives the drive ratings the object dictionary
reports (:mod:`plant_emulator.drive.ratings`).

The receive loop polls the bus without sleeping for ``busy_poll_s`` after each frame
(``busy_poll_s < 0``: always), so a SYNC is answered microseconds after it arrives: waking a
sleeping process costs more than the whole answer. The nodes' timers run right after a
SYNC's work when they would fall due within the next period, so they do not delay the next
SYNC's answer. Where a period is long enough that a spin buys nothing (:data:`WAKE_LEAD_S` +
:data:`MIN_QUIET_S` or more: a few kHz and below), the loop waits in the kernel after a SYNC
until :data:`WAKE_LEAD_S` before the next one is due (a frame still wakes it at once), and
spins from there: the CPU is free for whatever shares it (the controller, when the two are not
pinned apart; the telemetry), and the SYNC is still answered microseconds after it arrives.
Frames held for their wire time (``--bus-timing``) are always released by the spin.
"""

from __future__ import annotations

import math
import os
import time
from typing import Callable, Iterable

import can

from drivers.cia402.nmt import NmtCommand
from drivers.cia402.od import DriveDictionary
from drivers.frame import NOT_CANOPEN, message_to_raw, raw_bus
from drivers.units import nm_to_micro_nm
from plant_emulator.drive import DriveNode
from plant_emulator.drive.ratings import rated_dictionary, ratings_of_plant
from plant_emulator.fault_hooks import FaultHooks
from plant_emulator.faults import FaultPlan

#: Real time: spin from this long before the next SYNC is due (a wake-up of a sleeping process
#: on a stock kernel takes tens of microseconds, on a loaded host more).
WAKE_LEAD_S = 200e-6
#: ... and wait in the kernel before that only when the wait would be at least this long.
MIN_QUIET_S = 200e-6
from plant_emulator.plant_clock import LockstepClock, RealTimeClock
from plant_emulator.report import EmulatorReport, EndReport, LatencyHistogram
from plant_emulator.routing import FD_BITS, R_RPDO, R_SYNC, Router
from plant_emulator.sync_cycle import SyncCycle
from plant_emulator.transmit import Transmitter

__all__ = ["Emulator", "EmulatorReport", "LatencyHistogram"]


class Emulator:
    """Emulated drives on a python-can bus, around one shared plant (see the module docstring).

    :param lockstep: plant time per SYNC (True) or wall-clock plant time (False).
    :param cycle_period_s: nominal SYNC period; default ``plant.cycle_period_s``, else 0x1006.
    :param busy_poll_s: after each frame, poll the bus without sleeping this long (< 0: always).
    :param faults: a :class:`~plant_emulator.faults.FaultPlan` (None: no injection).
    :param exit: what an injected power loss calls with the exit status (``os._exit``).
    :param advance_step_s: real time: the plant's fixed sub-step (it integrates wall time in
        steps of this length and carries the rest, like the robot plant); the loop then
        integrates each sub-step between SYNCs (see
        :meth:`~plant_emulator.plant_clock.RealTimeClock.advance_due`). None: only when a SYNC
        is late.
    """

    def __init__(self, bus: can.BusABC, plant, *, node_ids: Iterable[int] = (1, 2, 3, 4),
                 eds_path: str | None = None, lockstep: bool = True,
                 clock: Callable[[], float] = time.monotonic, poll_interval_s: float = 1e-3,
                 recv_timeout_s: float = 0.02, busy_poll_s: float = 0.0,
                 cycle_period_s: float | None = None, faults: FaultPlan | None = None,
                 exit: Callable[[int], None] = os._exit, advance_step_s: float | None = None,
                 allow_remote_faults: bool = False):
        self.bus = bus
        self.plant = plant
        self.clock = clock
        self.lockstep = lockstep
        self.recv_timeout_s = recv_timeout_s
        self.busy_poll_s = busy_poll_s
        self.faults = faults if faults else None
        self.report_data = EmulatorReport(mode="lock-step" if lockstep else "real time")
        self.transmitter = Transmitter(raw_bus(bus), self.report_data)
        ratings = ratings_of_plant(plant)
        self.sync: SyncCycle | None = None  # built once the nodes are (they report plan changes)
        # A drive whose EDS lacks the manufacturer objects (a standard CiA 402 drive) keeps
        # them internally with the EDCAL drive's rated values (DriveNode, ``internal``).
        self.nodes = [DriveNode(nid, self.transmitter.send, lockstep=lockstep,
                                dictionary=rated_dictionary(DriveDictionary.from_eds(eds_path, nid), ratings),
                                internal=(rated_dictionary(DriveDictionary.from_eds(None, nid), ratings)
                                          if eds_path is not None else None),
                                on_sample_plan_change=self._invalidate_sample_plan,
                                allow_remote_faults=allow_remote_faults)
                      for nid in node_ids]
        period = cycle_period_s or getattr(plant, "cycle_period_s", None)
        if not period:
            period = int(self.nodes[0].read(0x1006)) * 1e-6 or 1e-4
        self.cycle_period_s = float(period)
        self.report_data.cycle_period_s = self.cycle_period_s
        self.poll_interval_s = poll_interval_s if lockstep else min(poll_interval_s, self.cycle_period_s)
        if advance_step_s is not None and not 0.0 < advance_step_s <= self.cycle_period_s:
            raise ValueError(f"advance_step_s must be in (0, cycle period {self.cycle_period_s * 1e6:g} us], "
                             f"got {advance_step_s * 1e6:g} us")
        self.plant_clock = (LockstepClock(plant) if lockstep
                            else RealTimeClock(plant, self.cycle_period_s, float(advance_step_s or 0.0)))
        self.hooks = FaultHooks(self.faults, nodes=self.nodes, report=self.report_data, clock=self.plant_clock,
                                wall=clock, transmitter=self.transmitter, exit=exit, stop=self.request_stop,
                                wake=self._wake)
        self.sync = SyncCycle(self.nodes, plant, clock=self.plant_clock, wall=clock,
                              transmitter=self.transmitter, hooks=self.hooks, report=self.report_data)
        self._run_sync = self.sync.run
        self.router = Router(self.nodes, self.report_data, self.hooks, self.transmitter, on_sync_format=self._sync_format,
                             on_sync=self._on_sync, on_change=self._after_frame, on_nmt=self._on_nmt)
        self.end_report = EndReport(self.report_data, plant=plant, bus=bus, nodes=self.nodes,
                                    faults=self.faults, clock=self.plant_clock, lockstep=lockstep)
        self.timing = self.end_report.timing
        self._stop_requested = False
        self._stop_reason = ""
        self._next_poll = -math.inf
        self._period_checked = False
        # run() parameters (service() checks them)
        self._deadline = math.inf
        self._max_syncs = math.inf
        self._stop_condition: Callable[[], bool] | None = None
        self._progress: Callable[[EmulatorReport], None] | None = None
        self._progress_interval_s = 5.0
        self._next_progress = math.inf
        self._next_service = -math.inf  # when service() is next due (run() loop)
        #: Lock-step: every frame ready in one call, where the bus offers it (_serve_lockstep).
        self._receive_many = getattr(self.transmitter.bus, "recv_raw_many", None)
        self._backlog: list = []  # frames taken but not handled when a stop came
        # The unit kernels compile (or load from numba's cache) on first call; do it now
        # rather than inside the first SYNC, where it would stall the heartbeats.
        nm_to_micro_nm(0.0)

    # ------------------------------------------------------------------ control

    def start(self) -> None:
        """Power the drives on: each sends its boot-up message."""
        now = self.clock()
        self.plant_clock.start(now)
        for node in self.nodes:
            node.boot(now)
        self.router.refresh()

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
        if not self.plant_clock.powered:
            self.start()
        clock = self.clock
        self._deadline = self.plant_clock.t0 + duration_s if duration_s is not None else math.inf
        self._max_syncs = max_syncs if max_syncs is not None else math.inf
        self._stop_condition = stop
        self._progress = progress
        self._progress_interval_s = progress_interval_s
        self._next_progress = clock() + progress_interval_s
        if self.report_data.syncs >= self._max_syncs:
            self.request_stop(f"{max_syncs} SYNC served")
        receive = self.transmitter.bus.recv_raw
        dispatch = self.router.dispatch
        route = self.router.route  # changed in place by the router
        rx_plain = self.hooks.rx_plain
        tx = self.transmitter
        on_sync = self._on_sync
        report = self.report_data
        busy = self.busy_poll_s
        spin_always = busy < 0
        spin_until = -math.inf
        cap = self.recv_timeout_s
        # after a SYNC, wait in the kernel until WAKE_LEAD_S before the next one (module docstring)
        quiet_s = self.cycle_period_s - WAKE_LEAD_S if spin_always and self.cycle_period_s - WAKE_LEAD_S >= MIN_QUIET_S else 0.0
        quiet_until = -math.inf
        hooks = self.hooks
        now = clock()
        self._next_service = self.service(now)
        try:
            if self.lockstep and self._receive_many is not None and not quiet_s:
                self._serve_lockstep(now)  # returns once a stop is requested
            while not self._stop_requested:
                if now < quiet_until and not hooks.held:
                    frame = receive(min(cap, max(0.0, min(self._next_service, quiet_until) - now)))
                elif spin_always or now < spin_until:
                    frame = receive(0.0)
                else:
                    frame = receive(min(cap, max(0.0, self._next_service - now)))
                now = clock()
                if frame is not None:
                    cob_id, flags, data = frame
                    target = route.get(cob_id)
                    if target is not None and not flags & NOT_CANOPEN and rx_plain:
                        # the cyclic cases of Router.dispatch, inlined
                        kind = target[0]
                        if kind == R_RPDO:
                            report.frames_received += 1
                            target[1].on_rpdo(target[2], data, now)
                        elif kind == R_SYNC and not data:
                            report.frames_received += 1
                            if flags & FD_BITS != tx.pdo_flags:
                                self._sync_format(flags)
                            on_sync(target[1], now)
                            if quiet_s:
                                quiet_until = now + quiet_s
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

    def _serve_lockstep(self, now: float) -> None:
        """The receive loop of :meth:`run` in lock-step, on a bus that hands over every frame
        ready in one call (uvcan's ``recv_raw_many``): what the master wrote at once (a cycle's
        RPDOs and its SYNC) is taken in one call and handled in order, each frame as the loop
        of :meth:`run` handles it, the SYNC's arrival being the time the frames were taken.
        Frames taken but not handled when a stop is requested wait for the next :meth:`run`.

        When the frames end with a SYNC whose feedback was packed ahead (sampled after the last
        SYNC's bookkeeping, :meth:`SyncCycle.send_ahead`) and all before it are RPDOs of
        synchronous channels (which only latch a command for that SYNC and send nothing), the
        feedback goes out first, then the frames are handled in order: the frames on the bus
        and what each SYNC applies are those of handling them first."""
        receive = self._receive_many
        send_ahead = self.sync.send_ahead
        dispatch = self.router.dispatch
        route = self.router.route  # changed in place by the router
        sync_rpdos = self.router.sync_rpdo_ids  # so is this
        rx_plain = self.hooks.rx_plain
        tx = self.transmitter
        on_sync = self._on_sync
        report = self.report_data
        clock = self.clock
        busy = self.busy_poll_s
        spin_always = busy < 0
        spin_until = -math.inf
        cap = self.recv_timeout_s
        while not self._stop_requested:
            frames = self._backlog
            if frames:
                self._backlog = []
            elif spin_always or now < spin_until:
                frames = receive(0.0)
            else:
                frames = receive(min(cap, max(0.0, self._next_service - now)))
            now = clock()
            if frames:
                last = len(frames) - 1
                if last and rx_plain:
                    cob_id, flags, data = frames[last]
                    target = route.get(cob_id)
                    if (target is not None and target[0] == R_SYNC and not data and not flags & NOT_CANOPEN
                            and flags & FD_BITS == tx.pdo_flags):
                        for i in range(last):
                            f = frames[i]
                            if f[0] not in sync_rpdos or f[1] & NOT_CANOPEN:
                                break
                        else:
                            send_ahead(target[1])
                for n, (cob_id, flags, data) in enumerate(frames, 1):
                    target = route.get(cob_id)
                    if target is not None and not flags & NOT_CANOPEN and rx_plain:
                        kind = target[0]
                        if kind == R_RPDO:
                            report.frames_received += 1
                            target[1].on_rpdo(target[2], data, now)
                        elif kind == R_SYNC and not data:
                            report.frames_received += 1
                            if flags & FD_BITS != tx.pdo_flags:
                                self._sync_format(flags)
                            on_sync(target[1], now)
                            now = clock()
                        else:
                            dispatch(cob_id, flags, data, now)
                    else:
                        dispatch(cob_id, flags, data, now)
                    if self._stop_requested:
                        self._backlog = list(frames[n:])
                        return
                if busy > 0:
                    spin_until = now + busy
            if now >= self._next_service:
                self._next_service = self.service(now)

    def service(self, now: float) -> float:
        """Work between frames: held frames due, the real-time plant clock, the nodes' timers,
        time-triggered injections, progress and stop conditions. Returns when it is next due."""
        hooks = self.hooks
        if hooks.held:
            hooks.release_due(now)
        next_due = self._next_poll
        plant_clock = self.plant_clock
        if not self.lockstep and plant_clock.started:
            due = plant_clock.advance_due()
            if now >= due:
                plant_clock.advance(now)
                self.report_data.plant_advances += 1
                due = plant_clock.advance_due()
            next_due = min(next_due, due)
        if now >= self._next_poll:
            self.poll(now)
            if not self.lockstep:
                if hooks.between_syncs_active:
                    hooks.between_syncs(now)
                self.sync.torque_off_between_syncs(now)
            if now >= self._deadline:
                self.request_stop("duration reached")
            elif self._stop_condition is not None and self._stop_condition():
                self.request_stop("stop condition")
            if self._progress is not None and now >= self._next_progress:
                self._next_progress = now + self._progress_interval_s
                self._progress(self.end_report.progress(now))
            next_due = min(self._next_poll, next_due)
        if hooks.held:
            next_due = min(next_due, hooks.held[0][0])
        return next_due

    def poll(self, now: float) -> None:
        """The nodes' timers (heartbeat, SDO timeout, SYNC watchdog, event TPDOs)."""
        self._next_poll = now + self.poll_interval_s
        for node in self.nodes:
            node.poll(now)
        self.router.refresh()

    def handle(self, msg: can.Message, now: float | None = None) -> None:
        """Route one received frame. Bad frames are counted, never raised."""
        cob_id, flags, data = message_to_raw(msg)
        self.router.dispatch(cob_id, flags, data, self.clock() if now is None else now)

    def report(self) -> EmulatorReport:
        return self.end_report.final(self.clock(), self._stop_reason)

    # ------------------------------------------------------------------ the parts' callbacks

    def _on_nmt(self, data: bytes, now: float) -> None:
        """Lock-step: a reset of every node (NMT 0x81 to node 0, what a master sends before a
        lock-step run) also returns the robot to its start state (pose at rest, encoders,
        drive pipeline, the profile's noise seed): a second run against this emulator starts
        where the first did (docs/bus-protocol.md)."""
        if self.lockstep and data == bytes((NmtCommand.RESET_NODE, 0)) and hasattr(self.plant, "reset"):
            self.plant.reset()
            self.sync.discard_sample()
            self.report_data.robot_resets += 1
            self._invalidate_sample_plan()

    def _wake(self, t: float) -> None:
        """The loop must run :meth:`service` by ``t``."""
        if t < self._next_service:
            self._next_service = t

    def _after_frame(self, now: float) -> None:
        """After an NMT or SDO frame: what the nodes consume, and whether they apply torque."""
        self.router.refresh()
        if not self.lockstep:
            self.sync.torque_off_between_syncs(now)

    def _sync_format(self, sync_flags: int) -> None:
        """The drives answer in the format of the SYNC: CAN FD (with bit-rate switching) when the
        master sends its SYNC so, as drives on a CAN FD bus are configured to. Only the TPDOs
        change; EMCY, SDO and heartbeats stay classic."""
        self.transmitter.pdo_flags = sync_flags & FD_BITS
        self.sync.invalidate_plan()

    def _invalidate_sample_plan(self) -> None:
        """A node's early TPDOs changed (PDO mapping, NMT state): rebuild the fused plan."""
        if self.sync is not None:
            self.sync.invalidate_plan()

    def _on_sync(self, node_indices: list[int], now: float) -> None:
        """One SYNC (:class:`~plant_emulator.sync_cycle.SyncCycle`); ``now`` is its arrival."""
        r = self.report_data
        r.syncs += 1
        k = r.syncs
        t_fed, plant_s = self._run_sync(node_indices, now, k)
        done = self.clock()
        # Statistics and checks after the frames are out: none of this is on the SYNC's path.
        if not self._period_checked:
            self._period_checked = True
            self.end_report.check_period(int(self.nodes[0].read(0x1006)), self.cycle_period_s)
        self.timing.note(now, t_fed, done, plant_s)
        if k >= self._max_syncs:
            self.request_stop(f"{k} SYNC served")
        # The nodes' timers fall due at any phase of the cycle; while the next SYNC is a
        # period away, run them now rather than when they would delay that SYNC's answer.
        if self._next_poll < done + self.cycle_period_s:
            self._next_poll = done
            if done < self._next_service:
                self._next_service = done
