"""One emulated CiA 402 servo drive on the bus (CiA 301 node + CiA 402 drive).

The node is a functional core: it owns no bus and no clock. The emulator hands it the
frames addressed to it and the current wall time, and the node answers through the
``send(cob_id, data)`` callable it was built with. The SYNC cycle is split in two calls
around the shared plant (docs/bus-protocol.md, section 3, "One cycle")::

    torque_unm, enabled = node.sync_command(now)   # apply RPDOs received since the last SYNC
    feedback = plant.sync(torques, enables)        # integrate, apply new torque, sample encoders
    node.sync_feedback(position, velocity, torque_nm, limited, now)  # update OD, protect, TPDOs

or, so that the feedback is on the bus before any of the bookkeeping is done, in three::

    feedback = plant.sample()                      # integrate up to the SYNC, latch the encoders
    node.sync_sample(position, velocity, now, out) # the TPDOs that map only position/velocity
    torque_unm, enabled = node.sync_command(now)
    limited = plant.apply(torques, enables)
    node.sync_feedback(position, velocity, torque_nm, limited, now)  # the other TPDOs

The frames are the same either way; only their order within the SYNC differs (the early
TPDOs first). A caller that finds :attr:`DriveNode.fast_sample` set may pack the one early
TPDO itself instead of calling :meth:`DriveNode.sync_sample` (see there).

Everything the node knows about its objects (type, access, default, limits) comes from
the EDS through :class:`~drivers.cia402.od.DriveDictionary`; the node only adds the
behaviour of the objects that have one (controlword, mode, PDO parameters, ...).

The SYNC path is lean (it runs 10,000 times a second for each drive): PDO mappings are
compiled into a ``struct`` codec and a value getter when they change, not per frame; the
statusword, the event-driven TPDOs and the state machine are only re-evaluated when
something they depend on changed (``_dirty``); a controlword equal to the last one, in the
state it led to, is not run through the state machine again; and the objects derived from
cyclic values (0x2077 and 0x6077 from the torque actual, 0x6071 from 0x2071) are computed
when something reads them (SDO upload, a TPDO that maps them), not every SYNC. What the
node answers is exactly what it would answer if all of this were recomputed every time.
"""

from __future__ import annotations

import math
from typing import Callable

from drivers.cia402 import cob
from drivers.cia402.abort import AbortCode
from drivers.cia402.emcy import EmcyCode, emcy_frame, emcy_meaning, register_bits_for
from drivers.cia402.nmt import NmtCommand, NmtState
from drivers.cia402.objects import (
    ERROR_REGISTER, ERROR_HISTORY, COB_ID_SYNC, CYCLE_PERIOD_US, COB_ID_EMCY, HEARTBEAT_MS,
    TARGET_TORQUE_UNM, TORQUE_ACTUAL_UNM, PROTECTION, FAULT_INJECTION, TRAFFIC_COUNTERS,
    ERROR_CODE, CONTROLWORD, STATUSWORD, QUICK_STOP_OPTION, MODE, MODE_DISPLAY,
    POSITION_ACTUAL, VELOCITY_ACTUAL, TARGET_TORQUE_PERMILLE, RATED_TORQUE_MNM,
    TORQUE_ACTUAL_PERMILLE, ENCODER_INCREMENTS, MOTOR_REVOLUTIONS,
)
from drivers.cia402.od import DriveDictionary, ObjectAccessError, ObjectEntry, Value
from drivers.cia402.statemachine import Mode, State, Status, next_state, power_stage_on
from drivers.units import nm_to_micro_nm
from plant_emulator.drive import pdo
from plant_emulator.drive.report import FaultRecord, NodeReport, TrafficCounters
from plant_emulator.drive.sdo_server import SdoServer

Send = Callable[[int, bytes], None]

ACCEPTED_MODES = frozenset((Mode.NONE, Mode.CYCLIC_SYNC_TORQUE))

#: Objects the node derives on demand from its cyclic state (see the module docstring).
DERIVED = frozenset((TORQUE_ACTUAL_UNM, TORQUE_ACTUAL_PERMILLE, TARGET_TORQUE_PERMILLE))
#: Objects the SYNC path rewrites without marking the node dirty.
CYCLIC_FEEDBACK = frozenset((POSITION_ACTUAL, VELOCITY_ACTUAL, TORQUE_ACTUAL_UNM, TORQUE_ACTUAL_PERMILLE))
#: States the drive leaves by itself (CiA 402-2 transitions 1, 13/14, quick stop completed).
AUTOMATIC = frozenset((State.NOT_READY_TO_SWITCH_ON, State.FAULT_REACTION_ACTIVE, State.QUICK_STOP_ACTIVE))
_OPERATIONAL = NmtState.OPERATIONAL
_STOPPED = NmtState.STOPPED
_ENABLED = State.OPERATION_ENABLED
_CSTq = int(Mode.CYCLIC_SYNC_TORQUE)
_I32_MIN, _I32_MAX = -(2**31), 2**31 - 1
# Kinds of RPDO entries in a compiled plan.
_GENERIC, _CONTROLWORD, _TARGET_UNM = 0, 1, 2
#: Marks the plan of an RPDO that maps exactly (controlword, 0x2071): sync_command applies it inline.
_FAST_PLAN = ("controlword", "target torque")
#: The objects a synchronous TPDO may map to go out before the SYNC's bookkeeping: the values
#: latched from the encoders at the SYNC, which no command, state or protection changes.
SAMPLED = (POSITION_ACTUAL, VELOCITY_ACTUAL)
_POS_VEL = (0, 1)  # sample order of the default TPDO2 mapping


class DriveNode:
    """A CiA 402 drive in cyclic synchronous torque mode, node id ``node_id``.

    ``lockstep`` selects how the SYNC-loss watchdog measures time: in lock-step the
    plant's time moves only on SYNC, so the watchdog is a wall-time timeout
    (0x2100:03, ms); otherwise it is 0x2100:02 nominal periods of 0x1006.
    """

    def __init__(self, node_id: int, send: Send, *, dictionary: DriveDictionary | None = None,
                 lockstep: bool = True, sdo_timeout_s: float = 1.0,
                 on_sample_plan_change: Callable[[], None] | None = None):
        self.node_id = cob.check_node_id(node_id)
        self._send_raw = send
        #: Called whenever :attr:`fast_sample` or the set of early TPDOs may have changed.
        self._on_sample_plan_change = on_sample_plan_change
        #: ``(cob_id, codec, guard)`` when this SYNC's early TPDOs are exactly one frame
        #: ``codec.pack(position, velocity)`` on ``cob_id`` at every SYNC (OPERATIONAL, one early
        #: TPDO, transmission type 1, mapping 0x6064 then 0x606C) while ``|velocity| < guard``
        #: [counts/s] (at and above it the overspeed protection may trip); else None.
        self.fast_sample: tuple[int, object, float] | None = None
        self._early_tpdos: list[pdo.PdoChannel] = []
        self._late_tpdos: list[pdo.PdoChannel] = []
        self._sampled = False  # sync_sample() ran for this SYNC
        self.od = dictionary or DriveDictionary.from_eds(node_id=node_id)
        self.lockstep = lockstep
        self.traffic = TrafficCounters()
        self.faults: list[FaultRecord] = []
        self._values: dict[tuple[int, int], Value] = self.od.defaults()
        self._channels = pdo.discover_channels(self.od)
        self._rpdos = [c for c in self._channels if not c.transmit]
        self._tpdos = [c for c in self._channels if c.transmit]
        self._channel_by_index = {}
        for c in self._channels:
            self._channel_by_index[c.comm_index] = c
            self._channel_by_index[c.map_index] = c
        self.sdo = SdoServer(self.od, self._sdo_read, self._sdo_write, self._send_sdo, sdo_timeout_s)
        self.nmt_state = NmtState.INITIALISING
        self.state = State.NOT_READY_TO_SWITCH_ON
        self._previous_controlword = 0
        self._now = 0.0
        self._next_heartbeat = math.inf
        self._limited = False
        self._rpdo_since_sync = False
        self._syncs_without_rpdo = 0
        self._sync_armed = False
        self._last_sync_s = -math.inf
        self.syncs = 0
        self.tpdos_sent = 0
        self.emcy_sent = 0
        self.boots = 0
        #: Incremented when a COB-ID the emulator routes on changes.
        self.routing_version = 0
        # -- lean SYNC path (see the module docstring)
        self._dirty = True  # statusword / event TPDOs / automatic transitions need a look
        self._power_on = False  # power_stage_on(self.state)
        self._torque_actual_nm = 0.0
        self._feedback_stale = False  # 0x2077/0x6077 lag behind _torque_actual_nm
        self._target_stale = False  # 0x6071 lags behind 0x2071
        self._cw_fixed: tuple[int, State] | None = None  # (controlword, the state it keeps)
        self._sync_tpdos: list[pdo.PdoChannel] = []
        self._sync_rpdos: list[pdo.PdoChannel] = []
        self._event_tpdos: list[pdo.PdoChannel] = []
        self._event_keys: frozenset = frozenset()
        self._event_cyclic = False  # an event TPDO maps a cyclic feedback object
        self._event_pending = False
        self._overspeed_counts_per_s = 0.0  # below this |velocity| the overspeed check cannot fire
        self._refresh_channels()

    # ================================================================== lifecycle / NMT

    def boot(self, now: float) -> None:
        """Power-on: initialise, send the boot-up message, enter PRE-OPERATIONAL."""
        self._now = now
        self.boots += 1
        self.sdo.cancel()
        self.nmt_state = NmtState.INITIALISING
        self._send_raw(cob.heartbeat(self.node_id), bytes((NmtState.INITIALISING,)))
        self.nmt_state = NmtState.PRE_OPERATIONAL
        # Transition 1: self-test done, the drive waits for the master.
        self._set_state(State.SWITCH_ON_DISABLED)
        self._restart_heartbeat()
        self._after_change()
        self._update_sample_plan()

    def on_nmt(self, data: bytes | bytearray, now: float) -> None:
        """An NMT node-control frame (COB-ID 0x000), addressed or broadcast."""
        self._now = now
        if len(data) != 2:
            self.traffic.nmt_wrong_length += 1
            return
        command, target = data[0], data[1]
        if target not in (0, self.node_id):
            return
        self._dirty = True
        if command == NmtCommand.START:
            if self.nmt_state != NmtState.OPERATIONAL:
                for c in self._tpdos:
                    c.sync_counter = 0
                    c.last_data = None  # event-driven TPDOs report their data once on start
                self.nmt_state = NmtState.OPERATIONAL
                self._after_change()
        elif command == NmtCommand.STOP:
            self._leave_operational(NmtState.STOPPED)
            self.sdo.cancel()
        elif command == NmtCommand.ENTER_PRE_OPERATIONAL:
            self._leave_operational(NmtState.PRE_OPERATIONAL)
        elif command == NmtCommand.RESET_NODE:
            self._leave_operational(NmtState.INITIALISING)
            self._values = self.od.defaults()
            self.state = State.NOT_READY_TO_SWITCH_ON
            self._power_on = False
            self._previous_controlword = 0
            self._cw_fixed = None
            self._limited = False
            self._feedback_stale = self._target_stale = False
            self._refresh_channels()
            self.boot(now)
        elif command == NmtCommand.RESET_COMMUNICATION:
            self._leave_operational(NmtState.INITIALISING)
            for key, default in self.od.defaults().items():
                if 0x1000 <= key[0] < 0x2000:
                    self._values[key] = default
            self._refresh_channels()
            self.boots += 1
            self.sdo.cancel()
            self._send_raw(cob.heartbeat(self.node_id), bytes((NmtState.INITIALISING,)))
            self.nmt_state = NmtState.PRE_OPERATIONAL
            self._restart_heartbeat()
        else:
            self.traffic.nmt_wrong_length += 1
            return
        self._update_sample_plan()  # the early TPDOs are sent in OPERATIONAL only

    def _leave_operational(self, new_state: NmtState) -> None:
        was = self.nmt_state
        self.nmt_state = new_state
        for c in self._rpdos:
            c.received = None  # a PDO received before the state change must not act after a restart
        if was == NmtState.OPERATIONAL and new_state != NmtState.OPERATIONAL and power_stage_on(self.state):
            # CiA 402 "abort connection option": what to do when the master's link is lost.
            action = int(self._values[(PROTECTION, 5)])
            if action == 1:
                self._fault(EmcyCode.COMMUNICATION, "NMT left OPERATIONAL while the drive was enabled")
            elif action == 2:
                self._set_state(State.SWITCH_ON_DISABLED)
            elif action == 3:
                self._set_state(State.QUICK_STOP_ACTIVE)

    # ================================================================== frames

    def receive_routes(self) -> list[tuple[int, pdo.PdoChannel | None]]:
        """``(cob_id, channel)`` of what this node consumes: its SDO request (channel None) and
        its valid RPDOs, so a router can hand an RPDO straight to :meth:`on_rpdo`."""
        return [(cob.sdo_request(self.node_id), None)] + [(c.cob_id, c) for c in self._rpdos if c.valid]

    def on_frame(self, cob_id: int, data: bytes | bytearray, now: float, *, is_remote: bool = False) -> bool:
        """A frame for this node; returns False if the identifier is not one of its own.

        A data frame on one of this node's TPDO identifiers is not for it (returns False);
        a remote request for it is counted, since this drive answers no RTR.
        """
        if cob_id == cob.sdo_request(self.node_id):
            channel = None
        else:
            channel = next((c for c in self._channels if c.valid and c.cob_id == cob_id), None)
            if channel is None or channel.transmit and not is_remote:
                return False
        self._now = now
        if is_remote:
            self.traffic.rtr += 1
            return True
        if self.nmt_state == NmtState.STOPPED:
            self.traffic.ignored_in_stopped += 1
            return True
        if channel is None:
            self.sdo.handle(data, now)
            self._mirror_sdo_counters()
        else:
            self._on_rpdo(channel, data)
        return True

    def on_rpdo(self, channel: pdo.PdoChannel, data: bytes | bytearray, now: float) -> None:
        """A data frame on the identifier of ``channel``, one of this node's valid RPDOs
        (:meth:`receive_routes`): :meth:`on_frame` without looking the channel up."""
        self._now = now
        size = channel.size
        if (self.nmt_state is _OPERATIONAL and channel.transmission_type <= 240 and len(data) == size
                and size):
            # the cyclic case, as _on_rpdo does it
            traffic = self.traffic
            traffic.rpdo_received += 1
            if channel.received is not None:
                traffic.rpdo_overwritten += 1
            channel.received = bytes(data)
            return
        if self.nmt_state is _STOPPED:
            self.traffic.ignored_in_stopped += 1
            return
        self._on_rpdo(channel, data)

    def _on_rpdo(self, channel: pdo.PdoChannel, data: bytes | bytearray) -> None:
        if self.nmt_state is not _OPERATIONAL:
            self.traffic.pdo_not_operational += 1
            return
        if len(data) != channel.size or not channel.size:
            self.traffic.rpdo_wrong_length += 1
            return
        traffic = self.traffic
        traffic.rpdo_received += 1
        if channel.transmission_type <= 240:
            if channel.received is not None:
                traffic.rpdo_overwritten += 1  # the previous one came late or twice in a period
            channel.received = bytes(data)  # takes effect at the next SYNC
        else:
            self._apply_rpdo(channel, bytes(data))
            self._rpdo_since_sync = True
            self._after_change()

    def _apply_rpdo(self, channel: pdo.PdoChannel, data: bytes) -> None:
        plan = channel.plan
        if plan is _FAST_PLAN:
            plan = channel.slow_plan
        for (kind, key, entry, low, high), value in zip(plan, channel.codec.unpack(data)):
            if high is not None and value > high:
                value = high  # a PDO cannot be refused: saturate to the EDS limits
            elif low is not None and value < low:
                value = low
            if kind == _CONTROLWORD:
                fixed = self._cw_fixed
                if fixed is not None and fixed[0] == value and fixed[1] is self.state:
                    continue  # the same command in the state it led to: a fixed point
                self._write_controlword(value)
            elif kind == _TARGET_UNM:
                self._values[key] = value
                self._target_stale = True
            else:
                try:
                    self._write_value(entry, value)
                except ObjectAccessError:
                    # A state-dependent refusal (e.g. the mode while enabled) has no answer
                    # channel in a PDO: the value is ignored, as a real drive does.
                    pass

    # ================================================================== SYNC

    def sync_tpdo_ids(self) -> list[int]:
        """COB-IDs of the TPDOs this node sends on SYNC (valid, transmission type 0..240)."""
        return [c.cob_id for c in self._sync_tpdos]

    @property
    def sync_cob_id(self) -> int:
        return int(self._values[COB_ID_SYNC]) & cob.COB_ID_MASK_11

    def sync_command(self, now: float) -> tuple[int, bool]:
        """First half of a SYNC: apply the synchronous RPDOs, run the RPDO watchdog.

        Returns the target torque [micro N m] the plant applies from this SYNC on, and
        whether torque is enabled (operation enabled in cyclic synchronous torque mode).
        Without a new RPDO the previous target stays (a late master's cost is physical).
        """
        self._now = now
        self.syncs += 1
        self._last_sync_s = now
        received = self._rpdo_since_sync
        v = self._values
        if self.nmt_state is _OPERATIONAL:
            for c in self._sync_rpdos:
                data = c.received
                if data is None:
                    continue
                c.received = None
                received = True
                if c.plan is _FAST_PLAN:
                    # The default mapping (controlword, 0x2071), as _apply_rpdo does it.
                    cw, torque = c.codec.unpack(data)
                    fixed = self._cw_fixed
                    if fixed is None or fixed[0] != cw or fixed[1] is not self.state:
                        self._write_controlword(cw)
                    low, high = c.torque_range
                    v[TARGET_TORQUE_UNM] = high if torque > high else (low if torque < low else torque)
                    self._target_stale = True
                else:
                    self._apply_rpdo(c, data)
        if self.state in AUTOMATIC:
            self._advance_automatic()
        if self.state is _ENABLED:
            self._sync_armed = True
            if received:
                self._syncs_without_rpdo = 0
            else:
                self._syncs_without_rpdo += 1
                self.traffic.rpdo_held += 1
                limit = v[(PROTECTION, 1)]
                if limit and self._syncs_without_rpdo >= limit:
                    self._fault(EmcyCode.RPDO_TIMEOUT,
                                f"no valid RPDO for {self._syncs_without_rpdo} SYNC periods")
        self._rpdo_since_sync = False
        if self._dirty or self._event_cyclic or self._event_pending:
            self._after_change()
        if self.state is _ENABLED and v[MODE_DISPLAY] == _CSTq:
            return v[TARGET_TORQUE_UNM], True
        return 0, False

    @property
    def torque_enabled(self) -> bool:
        return self.state is _ENABLED and self._values[MODE_DISPLAY] == _CSTq

    def sync_sample(self, position_counts: int, velocity_counts_per_s: int, now: float,
                    out: list[tuple[int, bytes]]) -> None:
        """The part of a SYNC that can go before :meth:`sync_command`: append to ``out`` the
        ``(cob_id, data)`` of this SYNC's synchronous TPDOs that map nothing but position
        actual 0x6064 and velocity actual 0x606C, packed from the encoder values just latched.

        Nothing that the bookkeeping reads changes, so what :meth:`sync_command` and
        :meth:`sync_feedback` do afterwards is what they did without it; :meth:`sync_feedback`
        then sends only the other synchronous TPDOs. Except at a velocity that may trip the
        overspeed protection: then nothing is sent here and :meth:`sync_feedback` sends all of
        them, after the fault's EMCY, as without this call.
        """
        p = int(position_counts)
        w = int(velocity_counts_per_s)
        if abs(w) >= self._overspeed_counts_per_s:
            return  # the fault this velocity may cause goes out before the feedback showing it
        self._sampled = True
        if self.nmt_state is not _OPERATIONAL or not self._early_tpdos:
            return
        if not _I32_MIN <= p <= _I32_MAX:
            p = _saturate_i32(p)
        if not _I32_MIN <= w <= _I32_MAX:
            w = _saturate_i32(w)
        for c in self._early_tpdos:
            t = c.transmission_type
            if t > 1:
                n = c.sync_counter + 1
                if n < t:
                    c.sync_counter = n
                    continue
                c.sync_counter = 0
            order = c.sample_order
            if order == _POS_VEL:
                data = c.codec.pack(p, w)
            else:
                pw = (p, w)
                data = c.codec.pack(*[pw[j] for j in order])
            if t == 0:
                if data == c.last_data:
                    continue
                c.last_data = data
            c.last_tx_s = now
            c.event_pending = False
            self.tpdos_sent += 1
            out.append((c.cob_id, data))

    def sync_feedback(self, position_counts: int, velocity_counts_per_s: int, torque_actual_nm: float,
                      torque_limited: bool, now: float | None = None, *, sampled: bool = False) -> None:
        """Second half of a SYNC: latch the encoder, protect, send the synchronous TPDOs.

        After :meth:`sync_sample` only the TPDOs it did not send. ``sampled=True`` tells the
        node that the caller sent this SYNC's early TPDO itself, packed with
        :attr:`fast_sample` (valid only while that is set): it is counted here.
        """
        if now is not None:
            self._now = now
        v = self._values
        p = int(position_counts)
        w = int(velocity_counts_per_s)
        v[POSITION_ACTUAL] = p if _I32_MIN <= p <= _I32_MAX else _saturate_i32(p)
        v[VELOCITY_ACTUAL] = w if _I32_MIN <= w <= _I32_MAX else _saturate_i32(w)
        self._torque_actual_nm = float(torque_actual_nm)
        self._feedback_stale = True
        limited = bool(torque_limited)
        if limited is not self._limited:
            self._limited = limited
            self._dirty = True
        if self._power_on and abs(w) >= self._overspeed_counts_per_s:
            rpm = abs(w) * 60.0 * int(v[MOTOR_REVOLUTIONS]) / int(v[ENCODER_INCREMENTS])
            limit_rpm = int(v[(PROTECTION, 4)])
            if rpm > limit_rpm:
                self._fault(EmcyCode.VELOCITY_CONTROLLER, f"overspeed {rpm:.0f} rpm > {limit_rpm} rpm")
        if self._dirty or self._event_cyclic or self._event_pending:
            self._after_change()
        if self._sampled:
            self._sampled = False
            tpdos = self._late_tpdos
        elif sampled:
            c = self._early_tpdos[0]  # the fast_sample channel: type 1, sent at every SYNC
            c.last_tx_s = self._now
            c.event_pending = False
            self.tpdos_sent += 1
            tpdos = self._late_tpdos
        else:
            tpdos = self._sync_tpdos
        if self.nmt_state is _OPERATIONAL:
            send = self._send_raw
            for c in tpdos:
                if c.transmission_type == 0:
                    data = self._pack(c)
                    if data != c.last_data:
                        self._transmit(c, data)
                    continue
                n = c.sync_counter + 1
                if n >= c.transmission_type:
                    c.sync_counter = 0
                    # _transmit(c, _pack(c)), inlined: this runs for every drive at every SYNC
                    if c.derived:
                        self._materialize()
                    data = c.codec.pack(*c.getter(v))
                    c.last_tx_s = self._now
                    c.event_pending = False
                    self.tpdos_sent += 1
                    send(c.cob_id, data)
                else:
                    c.sync_counter = n

    # ================================================================== time

    def poll(self, now: float) -> None:
        """Timers: heartbeat, event timers and inhibit times, SDO timeout, SYNC watchdog."""
        self._now = now
        if self.sdo.busy:
            self.sdo.poll(now)
        if now >= self._next_heartbeat and self.nmt_state != NmtState.INITIALISING:
            self._send_raw(cob.heartbeat(self.node_id), bytes((int(self.nmt_state),)))
            period = int(self._values[HEARTBEAT_MS]) * 1e-3
            self._next_heartbeat += period
            if self._next_heartbeat <= now:
                self._next_heartbeat = now + period
        if self._sync_armed and self.state is _ENABLED:
            timeout = self.sync_timeout_s()
            if timeout and now - self._last_sync_s > timeout:
                self._fault(EmcyCode.SYNC_CONTROLLER,
                            f"no SYNC for {(now - self._last_sync_s) * 1e3:.0f} ms")
        if self.state in AUTOMATIC:
            self._advance_automatic()
        if self._dirty or self._event_cyclic:
            self._after_change()
        if self.nmt_state is _OPERATIONAL and self._event_tpdos:
            for c in self._event_tpdos:
                if c.event_timer_s and now - c.last_tx_s >= c.event_timer_s:
                    c.event_pending = True
                    self._event_pending = True
            if self._event_pending:
                self._send_event_tpdos()

    def sync_timeout_s(self) -> float:
        """The SYNC-loss watchdog time (0 = off)."""
        if self.lockstep:
            return int(self._values[(PROTECTION, 3)]) * 1e-3
        periods = int(self._values[(PROTECTION, 2)])
        return periods * int(self._values[CYCLE_PERIOD_US]) * 1e-6

    # ================================================================== faults

    def inject_fault(self, code: int, text: str = "") -> None:
        """Raise a drive fault from outside (fault injection, plant-side failures)."""
        self._fault(code, text or "injected fault")
        self._after_change()

    def _fault(self, code: int, text: str) -> None:
        code = int(code)
        self.faults.append(FaultRecord(self._now, code, text))
        v = self._values
        v[ERROR_CODE] = code
        v[ERROR_REGISTER] = int(v[ERROR_REGISTER]) | register_bits_for(code)
        self._push_error_history(code)
        self._send_emcy(code)
        self._dirty = True
        if self.state not in (State.FAULT, State.FAULT_REACTION_ACTIVE):
            self._set_state(State.FAULT_REACTION_ACTIVE)

    def _push_error_history(self, code: int) -> None:
        subs = [s for s in self.od.subindices(ERROR_HISTORY) if s > 0]
        for s in reversed(subs[1:]):
            self._values[(ERROR_HISTORY, s)] = self._values[(ERROR_HISTORY, s - 1)]
        self._values[(ERROR_HISTORY, subs[0])] = code & 0xFFFF
        self._values[(ERROR_HISTORY, 0)] = min(len(subs), int(self._values[(ERROR_HISTORY, 0)]) + 1)

    def _send_emcy(self, code: int) -> None:
        raw = int(self._values[COB_ID_EMCY])
        if raw & cob.COB_INVALID or self.nmt_state not in (NmtState.PRE_OPERATIONAL, NmtState.OPERATIONAL):
            return
        self.emcy_sent += 1
        self._send_raw(raw & cob.COB_ID_MASK_11, emcy_frame(code, int(self._values[ERROR_REGISTER])))

    def _clear_fault(self) -> None:
        self._values[ERROR_CODE] = 0
        self._values[ERROR_REGISTER] = 0
        self._send_emcy(EmcyCode.NO_ERROR)

    # ================================================================== state machine

    def _set_state(self, new: State) -> None:
        old = self.state
        if new == old:
            return
        self.state = new
        self._dirty = True
        self._power_on = power_stage_on(new)
        if new == State.OPERATION_ENABLED:
            self._syncs_without_rpdo = 0
            self._sync_armed = False
        if old == State.FAULT and new == State.SWITCH_ON_DISABLED:
            self._clear_fault()
        if new != State.OPERATION_ENABLED:
            self._sync_armed = False

    def _advance_automatic(self) -> None:
        """Transitions the drive makes by itself (CiA 402-2 transitions 1, 12, 14)."""
        if self.state == State.NOT_READY_TO_SWITCH_ON and self.nmt_state != NmtState.INITIALISING:
            self._set_state(State.SWITCH_ON_DISABLED)
        elif self.state == State.FAULT_REACTION_ACTIVE:
            # Torque is already off (torque mode): the reaction is complete.
            self._set_state(State.FAULT)
        elif self.state == State.QUICK_STOP_ACTIVE and int(self._values[QUICK_STOP_OPTION]) < 5:
            self._set_state(State.SWITCH_ON_DISABLED)

    def _write_controlword(self, value: int) -> None:
        v = self._values
        v[CONTROLWORD] = value
        qs = int(v[QUICK_STOP_OPTION])
        new = next_state(self.state, int(value), self._previous_controlword, qs)
        self._set_state(new)
        self._previous_controlword = int(value)
        self._dirty = True
        # The same controlword again from the state it led to changes nothing when that
        # state is a fixed point: remember it so the SYNC path can skip the evaluation.
        self._cw_fixed = (int(value), new) if next_state(new, int(value), int(value), qs) is new else None

    def _statusword(self) -> int:
        s = int(self.state)
        if self.state in (State.READY_TO_SWITCH_ON, State.SWITCHED_ON, State.OPERATION_ENABLED,
                          State.QUICK_STOP_ACTIVE, State.FAULT_REACTION_ACTIVE):
            s |= Status.VOLTAGE_ENABLED
        s |= Status.REMOTE
        if self._limited:
            s |= Status.INTERNAL_LIMIT_ACTIVE | Status.WARNING
        if self.torque_enabled:
            s |= Status.DRIVE_FOLLOWS_COMMAND
            if not self._limited:
                s |= Status.TARGET_REACHED
        return s

    @property
    def statusword(self) -> int:
        return int(self._values[STATUSWORD])

    # ================================================================== object access

    def read(self, index: int, subindex: int = 0) -> Value:
        """Local read of an object's value (no access check): for the emulator and tests."""
        entry = self.od.entry(index, subindex)
        if index == TRAFFIC_COUNTERS and subindex > 0:
            return self._counter(subindex)
        self._materialize()
        return self._values[(entry.index, entry.subindex)]

    def write(self, index: int, subindex: int, value: Value) -> None:
        """Local write with the drive's behaviour (no access check): e.g. the plant's limits."""
        self._write_value(self.od.entry(index, subindex), value, local=True)
        self._after_change()

    def _counter(self, subindex: int) -> int:
        self._mirror_sdo_counters()
        t = self.traffic
        return {1: t.sdo_malformed, 2: t.sdo_aborts_sent, 3: t.rpdo_wrong_length,
                4: t.pdo_not_operational, 5: t.nmt_wrong_length + t.sync_wrong_length,
                6: t.rtr, 7: t.ignored_in_stopped}[subindex]

    def _sdo_read(self, entry: ObjectEntry) -> bytes:
        if entry.index == TRAFFIC_COUNTERS and entry.subindex > 0:
            return entry.encode(self._counter(entry.subindex))
        self._materialize()
        return entry.encode(self._values[(entry.index, entry.subindex)])

    def _sdo_write(self, entry: ObjectEntry, data: bytes) -> None:
        value = entry.decode(data)
        entry.check_range(value)
        self._write_value(entry, value)
        self._after_change()

    def _write_value(self, entry: ObjectEntry, value: Value, local: bool = False) -> None:
        """Store a value, with the behaviour of the object (may refuse with ObjectAccessError)."""
        key = (entry.index, entry.subindex)
        index, sub = key
        v = self._values
        self._dirty = True
        self._cw_fixed = None  # e.g. 0x605A changes what a controlword does
        channel = self._channel_by_index.get(index)
        if channel is not None:
            if pdo.is_pdo_comm(index):
                pdo.check_comm_write(channel, sub, int(value))
            else:
                pdo.check_mapping_write(self.od, channel, sub, int(value), self._value_of)
            v[key] = value
            channel.refresh(self.od, self._value_of)
            self._compile_channels()
            self.routing_version += 1
            return
        if key == CONTROLWORD:
            self._write_controlword(value)
            return
        if key == MODE:
            if int(value) not in ACCEPTED_MODES:
                raise ObjectAccessError(AbortCode.INVALID_VALUE, index, sub,
                                        f"mode {value} not supported: 10 (cyclic synchronous torque) or 0")
            if self.state == State.OPERATION_ENABLED and int(value) != int(v[MODE_DISPLAY]):
                raise ObjectAccessError(AbortCode.CANNOT_STORE_DEVICE_STATE, index, sub,
                                        "the mode cannot change while operation is enabled")
            v[key] = value
            v[MODE_DISPLAY] = value
            return
        if index == ERROR_HISTORY and sub == 0:
            if int(value) != 0:
                raise ObjectAccessError(AbortCode.INVALID_VALUE, index, sub, "write 0 to clear the history")
            for s in self.od.subindices(ERROR_HISTORY):
                v[(ERROR_HISTORY, s)] = 0
            return
        if key == COB_ID_SYNC:
            if int(value) & (cob.COB_SYNC_GENERATOR | cob.COB_EXTENDED) or int(value) & 0x1FFF_F800:
                raise ObjectAccessError(AbortCode.INVALID_VALUE, index, sub,
                                        "this drive consumes SYNC only, with an 11-bit identifier")
            v[key] = value
            self.routing_version += 1
            return
        if key == COB_ID_EMCY:
            if int(value) & cob.COB_EXTENDED or int(value) & 0x1FFF_F800:
                raise ObjectAccessError(AbortCode.INVALID_VALUE, index, sub, "11-bit identifiers only")
            v[key] = value
            return
        if key == HEARTBEAT_MS:
            v[key] = value
            self._restart_heartbeat()
            return
        if key == FAULT_INJECTION:
            v[key] = value
            if int(value):
                self._fault(int(value), f"injected over SDO: {emcy_meaning(int(value))}")
            return
        if key == TARGET_TORQUE_PERMILLE:
            v[key] = value
            v[TARGET_TORQUE_UNM] = int(value) * int(v[RATED_TORQUE_MNM])  # per mille x mN m = micro N m
            self._target_stale = False
            return
        if key == TARGET_TORQUE_UNM:
            v[key] = value
            rated = int(v[RATED_TORQUE_MNM]) or 1
            v[TARGET_TORQUE_PERMILLE] = max(-32768, min(32767, round(int(value) / rated)))
            self._target_stale = False
            return
        if key in CYCLIC_FEEDBACK:
            self._materialize()  # a local write of one must not be overwritten by a stale derivation
            self._feedback_stale = False
        v[key] = value
        self._refresh_limits()

    def _value_of(self, index: int, subindex: int) -> Value:
        return self._values[(index, subindex)]

    def _materialize(self) -> None:
        """Compute the derived objects (:data:`DERIVED`) from the cyclic state, if stale."""
        v = self._values
        if self._feedback_stale:
            self._feedback_stale = False
            tq = self._torque_actual_nm
            v[TORQUE_ACTUAL_UNM] = nm_to_micro_nm(tq)
            rated_mnm = int(v[RATED_TORQUE_MNM]) or 1
            permille = round(tq * 1e6 / rated_mnm)
            v[TORQUE_ACTUAL_PERMILLE] = max(-32768, min(32767, permille))
        if self._target_stale:
            self._target_stale = False
            rated = int(v[RATED_TORQUE_MNM]) or 1
            v[TARGET_TORQUE_PERMILLE] = max(-32768, min(32767, round(int(v[TARGET_TORQUE_UNM]) / rated)))

    # ================================================================== internals

    def _refresh_channels(self) -> None:
        for c in self._channels:
            c.refresh(self.od, self._value_of)
        self._compile_channels()
        self.routing_version += 1
        self._refresh_limits()
        self._values[STATUSWORD] = self._statusword()

    def _compile_channels(self) -> None:
        """Derive what the SYNC path needs from the channels (after any PDO change)."""
        self._sync_tpdos = [c for c in self._tpdos if c.valid and c.synchronous]
        self._event_tpdos = [c for c in self._tpdos if c.valid and not c.synchronous]
        self._event_keys = frozenset(k for c in self._event_tpdos for k in c.keys)
        self._event_cyclic = not self._event_keys.isdisjoint(CYCLIC_FEEDBACK)
        self._event_pending = any(c.event_pending for c in self._event_tpdos)
        for c in self._tpdos:
            c.derived = not DERIVED.isdisjoint(c.keys)
        # Receiving an object an event TPDO maps must be able to trigger that TPDO: such
        # objects take the generic path, which marks the node dirty.
        watched = self._event_keys
        for c in self._rpdos:
            plan = []
            for e in c.entries:
                key = (e.index, e.subindex)
                if key == CONTROLWORD:
                    kind = _CONTROLWORD
                elif key == TARGET_TORQUE_UNM and not {TARGET_TORQUE_UNM, TARGET_TORQUE_PERMILLE} & watched:
                    kind = _TARGET_UNM
                else:
                    kind = _GENERIC
                plan.append((kind, key, e, e.low, e.high))
            kinds = [p[0] for p in plan]
            c.slow_plan = tuple(plan)
            if kinds == [_CONTROLWORD, _TARGET_UNM] and plan[0][3] is None and plan[0][4] is None:
                c.plan = _FAST_PLAN
                c.torque_range = (plan[1][3] if plan[1][3] is not None else -(2**31),
                                  plan[1][4] if plan[1][4] is not None else 2**31 - 1)
            else:
                c.plan = tuple(plan)
        self._sync_rpdos = [c for c in self._rpdos if c.valid and c.synchronous]
        for c in self._sync_tpdos:
            c.sample_order = (tuple(SAMPLED.index(k) for k in c.keys)
                              if all(k in SAMPLED for k in c.keys) else None)
        self._early_tpdos = [c for c in self._sync_tpdos if c.sample_order is not None]
        self._late_tpdos = [c for c in self._sync_tpdos if c.sample_order is None]
        self._update_sample_plan()

    def _update_sample_plan(self) -> None:
        """:attr:`fast_sample` from the early TPDOs and the NMT state; tells the owner."""
        fast = None
        if self.nmt_state is _OPERATIONAL and len(self._early_tpdos) == 1:
            c = self._early_tpdos[0]
            if c.transmission_type == 1 and c.sample_order == _POS_VEL and c.codec.format == "<ii":
                fast = (c.cob_id, c.codec, self._overspeed_counts_per_s)
        self.fast_sample = fast
        if self._on_sample_plan_change is not None:
            self._on_sample_plan_change()

    def _refresh_limits(self) -> None:
        """Cached thresholds of the SYNC path, from the objects they come from."""
        v = self._values
        try:
            limit_rpm = int(v[(PROTECTION, 4)])
            counts_per_rev = int(v[ENCODER_INCREMENTS]) / (int(v[MOTOR_REVOLUTIONS]) or 1)
            # The exact check (in rpm) runs only above 99.9 % of the limit in counts/s: the
            # margin covers the rounding of this conversion.
            threshold = 0.999 * limit_rpm * counts_per_rev / 60.0
        except (KeyError, ZeroDivisionError):
            threshold = 0.0  # always run the exact check
        if threshold != self._overspeed_counts_per_s:
            self._overspeed_counts_per_s = threshold
            self._update_sample_plan()  # fast_sample carries it

    def _restart_heartbeat(self) -> None:
        period = int(self._values[HEARTBEAT_MS]) * 1e-3
        self._next_heartbeat = self._now + period if period > 0 else math.inf

    def _after_change(self) -> None:
        """Recompute the statusword and send the event-driven TPDOs whose data changed."""
        self._dirty = False
        self._values[STATUSWORD] = self._statusword()
        if self.nmt_state is not _OPERATIONAL:
            return
        for c in self._event_tpdos:
            if self._pack(c) != c.last_data:
                c.event_pending = True
                self._event_pending = True
        if self._event_pending:
            self._send_event_tpdos()

    def _send_event_tpdos(self) -> None:
        pending = False
        for c in self._event_tpdos:
            if c.event_pending:
                if self._now - c.last_tx_s < c.inhibit_time_s:
                    pending = True
                    continue  # sent by poll() or the next SYNC once the inhibit time has passed
                self._transmit(c, self._pack(c))
        self._event_pending = pending

    def _pack(self, c: pdo.PdoChannel) -> bytes:
        if c.derived:
            self._materialize()
        return c.codec.pack(*c.getter(self._values))

    def _transmit(self, c: pdo.PdoChannel, data: bytes) -> None:
        c.last_data = data
        c.last_tx_s = self._now
        c.event_pending = False
        self.tpdos_sent += 1
        self._send_raw(c.cob_id, data)

    def _send_sdo(self, data: bytes) -> None:
        self._send_raw(cob.sdo_response(self.node_id), data)

    def _mirror_sdo_counters(self) -> None:
        self.traffic.sdo_requests = self.sdo.requests
        self.traffic.sdo_malformed = self.sdo.malformed
        self.traffic.sdo_aborts_sent = self.sdo.aborts_sent

    def report(self) -> NodeReport:
        from drivers.cia402.statemachine import state_name

        self._mirror_sdo_counters()
        return NodeReport(
            node_id=self.node_id, nmt_state=self.nmt_state.name, cia402_state=state_name(self.statusword),
            statusword=self.statusword, mode_display=int(self._values[MODE_DISPLAY]), syncs=self.syncs,
            tpdos_sent=self.tpdos_sent, emcy_sent=self.emcy_sent, boots=self.boots,
            faults=list(self.faults), traffic=TrafficCounters(**vars(self.traffic)))


def _saturate_i32(x: int) -> int:
    return -(2**31) if x < -(2**31) else (2**31 - 1 if x > 2**31 - 1 else x)
