"""The emulator's bus loop: four emulated CiA 402 drives and one shared plant.

The :class:`Emulator` owns a python-can bus, the :class:`~plant_emulator.drive.DriveNode`
objects (node ids 1..4 = joints 1..4) and the plant. It routes every received frame
(NMT to all nodes, SYNC to the cycle orchestration, SDO/RPDO to the node whose COB-ID
it is), runs the nodes' timers (heartbeat, SDO timeout, SYNC watchdog) and, on each
SYNC, does the lock-step cycle of DESIGN section 4:

1. ``cmd, enabled = node.sync_command(now)`` for every node (RPDO1 received since the
   last SYNC takes effect now),
2. ``feedback = plant.sync(cmd, enabled)``: the plant integrates from the previous SYNC
   with the torque that was active, applies the new torque, samples the encoders,
3. ``node.sync_feedback(...)`` for every node: OD update, protections, TPDOs.

The plant interface is ``plant.sync(target_torque_unm: int64[n], enabled: bool[n]) ->
feedback`` with ``feedback.position_counts`` (int64), ``velocity_counts_per_s``
(int64), ``torque_actual_nm`` (float64), ``torque_limited`` (bool), plus
``plant.time_s``. Time in lock-step moves only on SYNC; the wall clock (``clock``) is
used for heartbeats and the watchdogs only. A real-time plant clock can replace the
SYNC-driven one in :meth:`Emulator._on_sync` without touching the routing.
"""

from __future__ import annotations

import time
from dataclasses import asdict, dataclass, field
from typing import Callable, Iterable

import can
import numpy as np

from drivers.cia402 import cob
from drivers.cia402.od import DriveDictionary
from drivers.units import nm_to_micro_nm
from plant_emulator.drive import DriveNode, NodeReport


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

    def to_dict(self) -> dict:
        return asdict(self)

    def bad_traffic_total(self) -> int:
        return (self.unknown_id + self.extended_id + self.error_frames + self.remote_unknown
                + sum(n.traffic.bad_total() for n in self.nodes))

    def format_text(self) -> str:
        lines = [
            f"emulator stopped ({self.stop_reason}) after {self.wall_time_s:.1f} s wall time, "
            f"{self.plant_time_s:.4f} s plant time, {self.syncs} SYNC",
            f"frames: {self.frames_received} received, {self.frames_sent} sent, "
            f"{self.send_failures} send failures",
            f"bus-level bad traffic: unknown id {self.unknown_id}, extended id {self.extended_id}, "
            f"error frames {self.error_frames}, RTR to unknown id {self.remote_unknown}",
        ]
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
                lines.append(f"  fault at {f.time_s:.3f} s: EMCY 0x{f.emcy_code:04X} {f.text}")
        lines.extend(f"warning: {w}" for w in self.warnings)
        return "\n".join(lines)


class Emulator:
    """Emulated drives on a python-can bus, around one shared plant (lock-step mode)."""

    def __init__(self, bus: can.BusABC, plant, *, node_ids: Iterable[int] = (1, 2, 3, 4),
                 eds_path: str | None = None, lockstep: bool = True,
                 clock: Callable[[], float] = time.monotonic, poll_interval_s: float = 1e-3,
                 recv_timeout_s: float = 0.02):
        if not lockstep:
            raise NotImplementedError(
                "the real-time plant clock is not part of this emulator yet; run in lock-step mode")
        self.bus = bus
        self.plant = plant
        self.clock = clock
        self.lockstep = lockstep
        self.poll_interval_s = poll_interval_s
        self.recv_timeout_s = recv_timeout_s
        self.report_data = EmulatorReport()
        self.nodes = [DriveNode(nid, self._send, lockstep=lockstep,
                                dictionary=DriveDictionary.from_eds(eds_path, nid))
                      for nid in node_ids]
        n = len(self.nodes)
        self._cmd = np.zeros(n, np.int64)
        self._enabled = np.zeros(n, bool)
        self._stop_requested = False
        self._stop_reason = ""
        self._next_poll = -float("inf")
        self._routing_key: tuple[int, ...] = ()
        self._sync_ids: dict[int, list[int]] = {}
        self._owner: dict[int, DriveNode] = {}
        self._started = False
        self._t0 = 0.0
        self._period_checked = False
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
        ``duration_s`` of wall time, after ``max_syncs`` SYNC, or when ``stop()`` is true.
        """
        if not self._started:
            self.start()
        deadline = self._t0 + duration_s if duration_s is not None else float("inf")
        next_progress = self.clock() + progress_interval_s
        while not self._stop_requested:
            msg = self.bus.recv(timeout=self.recv_timeout_s)
            now = self.clock()
            if msg is not None:
                self.handle(msg, now)
            if now >= self._next_poll:
                self.poll(now)
                if progress is not None and now >= next_progress:
                    next_progress = now + progress_interval_s
                    r = self.report_data
                    r.plant_time_s = float(getattr(self.plant, "time_s", 0.0))
                    progress(r)
            if now >= deadline:
                self.request_stop("duration reached")
            elif max_syncs is not None and self.report_data.syncs >= max_syncs:
                self.request_stop(f"{max_syncs} SYNC served")
            elif stop is not None and stop():
                self.request_stop("stop condition")
        return self.report()

    def poll(self, now: float) -> None:
        self._next_poll = now + self.poll_interval_s
        for node in self.nodes:
            node.poll(now)
        self._refresh_routing()

    # ------------------------------------------------------------------ frames

    def handle(self, msg: can.Message, now: float | None = None) -> None:
        """Route one received frame. Bad frames are counted, never raised."""
        now = self.clock() if now is None else now
        r = self.report_data
        r.frames_received += 1
        if msg.is_error_frame:
            r.error_frames += 1
            return
        if msg.is_extended_id:
            r.extended_id += 1
            return
        cob_id = msg.arbitration_id
        data = msg.data if not msg.is_remote_frame else b""
        if cob_id == cob.NMT:
            for node in self.nodes:
                node.on_nmt(data, now)
            self._refresh_routing()
            return
        if cob_id in self._sync_ids:
            if msg.is_remote_frame or len(data) != 0:
                # CiA 301: SYNC is empty unless a SYNC counter (0x1019) is configured; this
                # drive has none.
                for i in self._sync_ids[cob_id]:
                    self.nodes[i].traffic.sync_wrong_length += 1
                return
            self._on_sync(self._sync_ids[cob_id], now)
            return
        owner = self._owner.get(cob_id)
        if owner is None:
            # Remote requests for a node's TPDO identifier are the node's to count.
            if msg.is_remote_frame:
                for node in self.nodes:
                    if node.on_frame(cob_id, data, now, is_remote=True):
                        break
                else:
                    r.remote_unknown += 1
            else:
                r.unknown_id += 1
            return
        owner.on_frame(cob_id, data, now, is_remote=msg.is_remote_frame)
        self._refresh_routing()

    def _on_sync(self, node_indices: list[int], now: float) -> None:
        r = self.report_data
        r.syncs += 1
        if not self._period_checked:
            self._check_period()
        nodes = self.nodes
        cmd, enabled = self._cmd, self._enabled
        for i in node_indices:
            cmd[i], enabled[i] = nodes[i].sync_command(now)
        fb = self.plant.sync(cmd, enabled)
        pos, vel = fb.position_counts, fb.velocity_counts_per_s
        tq, lim = fb.torque_actual_nm, fb.torque_limited
        for i in node_indices:
            nodes[i].sync_feedback(int(pos[i]), int(vel[i]), float(tq[i]), bool(lim[i]), now)

    def _check_period(self) -> None:
        self._period_checked = True
        plant_period = getattr(self.plant, "cycle_period_s", None)
        if plant_period is None:
            return
        od_period_us = int(self.nodes[0].read(0x1006))
        if od_period_us and abs(od_period_us * 1e-6 - plant_period) > 1e-9:
            self.report_data.warnings.append(
                f"the master set the cycle period 0x1006 to {od_period_us} us but the plant integrates "
                f"{plant_period * 1e6:.0f} us per SYNC: plant time is not bus time")

    def _refresh_routing(self) -> None:
        key = tuple(n.routing_version for n in self.nodes)
        if key == self._routing_key:
            return
        self._routing_key = key
        sync_ids: dict[int, list[int]] = {}
        owner: dict[int, DriveNode] = {}
        for i, node in enumerate(self.nodes):
            sync_ids.setdefault(node.sync_cob_id, []).append(i)
            for cob_id in node.receive_ids():
                owner[cob_id] = node
        self._sync_ids = sync_ids
        self._owner = owner

    def _send(self, cob_id: int, data: bytes) -> None:
        try:
            self.bus.send(can.Message(arbitration_id=cob_id, data=data, is_extended_id=False))
            self.report_data.frames_sent += 1
        except can.CanError:
            self.report_data.send_failures += 1

    # ------------------------------------------------------------------ report

    def report(self) -> EmulatorReport:
        r = self.report_data
        r.wall_time_s = self.clock() - self._t0 if self._started else 0.0
        r.plant_time_s = float(getattr(self.plant, "time_s", 0.0))
        r.stop_reason = self._stop_reason or r.stop_reason
        r.nodes = [n.report() for n in self.nodes]
        return r
