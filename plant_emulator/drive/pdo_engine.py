"""The PDO engine of one emulated drive: its channels compiled for the SYNC path, and the TPDOs
it sends.

:mod:`plant_emulator.drive.pdo` describes one channel (parameters, codec, mapping checks);
:class:`PdoEngine` holds all of a drive's channels and derives, whenever a PDO changes, what
the SYNC path needs: the synchronous RPDOs with the plan of what receiving each mapped object
does (the default mapping, controlword then 0x2071, is applied inline by the node), the
synchronous TPDOs split into the early ones (position and velocity actual only: they can go
out before the SYNC's bookkeeping) and the late ones, and the event-driven TPDOs with the
objects they watch. It sends the TPDOs: the early ones from the encoder sample, the others
from the node's object values, event-driven ones when their data changed (inhibit time, event
timer).
"""

from __future__ import annotations

from typing import Callable

from drivers.cia402.objects import (
    CONTROLWORD, POSITION_ACTUAL, TARGET_TORQUE_PERMILLE, TARGET_TORQUE_UNM, TORQUE_ACTUAL_PERMILLE,
    TORQUE_ACTUAL_UNM, VELOCITY_ACTUAL,
)
from drivers.cia402.od import DriveDictionary, ObjectAccessError, ObjectEntry, Value
from plant_emulator.drive import pdo

#: Objects the node derives on demand from its cyclic state (a TPDO that maps one packs them
#: fresh).
DERIVED = frozenset((TORQUE_ACTUAL_UNM, TORQUE_ACTUAL_PERMILLE, TARGET_TORQUE_PERMILLE))
#: Objects the SYNC path rewrites without marking the node dirty.
CYCLIC_FEEDBACK = frozenset((POSITION_ACTUAL, VELOCITY_ACTUAL, TORQUE_ACTUAL_UNM, TORQUE_ACTUAL_PERMILLE))
#: The objects a synchronous TPDO may map to go out before the SYNC's bookkeeping: the values
#: latched from the encoders at the SYNC, which no command, state or protection changes.
SAMPLED = (POSITION_ACTUAL, VELOCITY_ACTUAL)
POS_VEL = (0, 1)  # sample order of the default TPDO2 mapping
# Kinds of RPDO entries in a compiled plan.
GENERIC, CONTROLWORD_ENTRY, TARGET_UNM_ENTRY = 0, 1, 2
#: Marks the plan of an RPDO that maps exactly (controlword, 0x2071): the node applies it inline.
FAST_PLAN = ("controlword", "target torque")
_I32_MIN, _I32_MAX = -(2**31), 2**31 - 1


class PdoEngine:
    """The PDO channels of one drive.

    :param values: the node's object values (PDO parameters are read, mapped objects packed).
    :param send: ``send(cob_id, data)``: how the node transmits.
    :param materialize: computes the derived objects (:data:`DERIVED`) before a TPDO maps them.
    """

    def __init__(self, od: DriveDictionary, values: dict, send: Callable[[int, bytes], None],
                 materialize: Callable[[], None]):
        self.od = od
        self._values = values
        self._send = send
        self._materialize = materialize
        self.channels = pdo.discover_channels(od)
        self.rpdos = [c for c in self.channels if not c.transmit]
        self.tpdos = [c for c in self.channels if c.transmit]
        #: channel by its communication or mapping index
        self.by_index: dict[int, pdo.PdoChannel] = {}
        for c in self.channels:
            self.by_index[c.comm_index] = c
            self.by_index[c.map_index] = c
        self.sync_tpdos: list[pdo.PdoChannel] = []
        self.sync_rpdos: list[pdo.PdoChannel] = []
        self.event_tpdos: list[pdo.PdoChannel] = []
        self.early_tpdos: list[pdo.PdoChannel] = []
        self.late_tpdos: list[pdo.PdoChannel] = []
        self.event_keys: frozenset = frozenset()
        self.event_cyclic = False  # an event TPDO maps a cyclic feedback object
        self.event_pending = False
        self.sampled = False  # sample() ran for this SYNC
        self.tpdos_sent = 0

    # ------------------------------------------------------------------ configuration

    def value_of(self, index: int, subindex: int) -> Value:
        return self._values[(index, subindex)]

    def refresh(self, channel: pdo.PdoChannel | None = None) -> None:
        """Re-derive ``channel`` (None: every channel) from its objects, then recompile."""
        for c in (self.channels if channel is None else (channel,)):
            c.refresh(self.od, self.value_of)
        self.compile()

    def compile(self) -> None:
        """Derive what the SYNC path needs from the channels (after any PDO change)."""
        tpdos = self.tpdos
        self.sync_tpdos = [c for c in tpdos if c.valid and c.synchronous]
        self.event_tpdos = [c for c in tpdos if c.valid and not c.synchronous]
        self.event_keys = frozenset(k for c in self.event_tpdos for k in c.keys)
        self.event_cyclic = not self.event_keys.isdisjoint(CYCLIC_FEEDBACK)
        self.event_pending = any(c.event_pending for c in self.event_tpdos)
        for c in tpdos:
            c.derived = not DERIVED.isdisjoint(c.keys)
        # Receiving an object an event TPDO maps must be able to trigger that TPDO: such
        # objects take the generic path, which marks the node dirty.
        watched = self.event_keys
        for c in self.rpdos:
            plan = []
            for e in c.entries:
                key = (e.index, e.subindex)
                if key == CONTROLWORD:
                    kind = CONTROLWORD_ENTRY
                elif key == TARGET_TORQUE_UNM and not {TARGET_TORQUE_UNM, TARGET_TORQUE_PERMILLE} & watched:
                    kind = TARGET_UNM_ENTRY
                else:
                    kind = GENERIC
                plan.append((kind, key, e, e.low, e.high))
            kinds = [p[0] for p in plan]
            c.slow_plan = tuple(plan)
            if kinds == [CONTROLWORD_ENTRY, TARGET_UNM_ENTRY] and plan[0][3] is None and plan[0][4] is None:
                c.plan = FAST_PLAN
                c.torque_range = (plan[1][3] if plan[1][3] is not None else _I32_MIN,
                                  plan[1][4] if plan[1][4] is not None else _I32_MAX)
            else:
                c.plan = tuple(plan)
        self.sync_rpdos = [c for c in self.rpdos if c.valid and c.synchronous]
        for c in self.sync_tpdos:
            c.sample_order = (tuple(SAMPLED.index(k) for k in c.keys)
                              if all(k in SAMPLED for k in c.keys) else None)
        self.early_tpdos = [c for c in self.sync_tpdos if c.sample_order is not None]
        self.late_tpdos = [c for c in self.sync_tpdos if c.sample_order is None]

    def fast_sample(self, guard: float) -> tuple[int, object, float] | None:
        """``(cob_id, codec, guard)`` when the early TPDOs are exactly one frame
        ``codec.pack(position, velocity)`` at every SYNC (one early TPDO, transmission type 1,
        mapping 0x6064 then 0x606C); else None."""
        if len(self.early_tpdos) != 1:
            return None
        c = self.early_tpdos[0]
        if c.transmission_type == 1 and c.sample_order == POS_VEL and c.codec.format == "<ii":
            return (c.cob_id, c.codec, guard)
        return None

    def apply(self, channel: pdo.PdoChannel, data: bytes, state_machine,
              write_controlword: Callable[[int], None], write_value: Callable[[ObjectEntry, Value], None],
              mark_target: Callable[[], None]) -> None:
        """What receiving ``data`` on the RPDO ``channel`` does, entry by entry (its compiled
        plan): a controlword through the state machine (unless it repeats a fixed point), the
        target torque 0x2071 stored (``mark_target``: 0x6071 follows when read), any other
        object written with its behaviour."""
        plan = channel.plan
        if plan is FAST_PLAN:
            plan = channel.slow_plan
        for (kind, key, entry, low, high), value in zip(plan, channel.codec.unpack(data)):
            if high is not None and value > high:
                value = high  # a PDO cannot be refused: saturate to the EDS limits
            elif low is not None and value < low:
                value = low
            if kind == CONTROLWORD_ENTRY:
                fixed = state_machine.cw_fixed
                if fixed is not None and fixed[0] == value and fixed[1] is state_machine.state:
                    continue  # the same command in the state it led to: a fixed point
                write_controlword(value)
            elif kind == TARGET_UNM_ENTRY:
                self._values[key] = value
                mark_target()
            else:
                try:
                    write_value(entry, value)
                except ObjectAccessError:
                    # A state-dependent refusal (e.g. the mode while enabled) has no answer
                    # channel in a PDO: the value is ignored, as a real drive does.
                    pass

    # ------------------------------------------------------------------ identifiers

    def routes(self) -> list[tuple[int, pdo.PdoChannel]]:
        """``(cob_id, channel)`` of the valid RPDOs."""
        return [(c.cob_id, c) for c in self.rpdos if c.valid]

    def channel_of(self, cob_id: int) -> pdo.PdoChannel | None:
        """The valid channel (RPDO or TPDO) on ``cob_id``."""
        return next((c for c in self.channels if c.valid and c.cob_id == cob_id), None)

    def sync_tpdo_ids(self) -> list[int]:
        return [c.cob_id for c in self.sync_tpdos]

    # ------------------------------------------------------------------ NMT

    def start(self) -> None:
        """NMT start: the synchronous TPDOs count from the first SYNC, the event-driven ones
        report their data once."""
        for c in self.tpdos:
            c.sync_counter = 0
            c.last_data = None

    def forget_received(self) -> None:
        """NMT left OPERATIONAL: an RPDO received before must not act after a restart."""
        for c in self.rpdos:
            c.received = None

    # ------------------------------------------------------------------ sending

    def sample(self, p: int, w: int, now: float, out: list[tuple[int, bytes]]) -> None:
        """Append to ``out`` the early TPDOs of this SYNC, packed from position ``p`` and
        velocity ``w`` (saturated to i32, as 0x6064/0x606C hold them)."""
        if not _I32_MIN <= p <= _I32_MAX:
            p = saturate_i32(p)
        if not _I32_MIN <= w <= _I32_MAX:
            w = saturate_i32(w)
        for c in self.early_tpdos:
            t = c.transmission_type
            if t > 1:
                n = c.sync_counter + 1
                if n < t:
                    c.sync_counter = n
                    continue
                c.sync_counter = 0
            order = c.sample_order
            if order == POS_VEL:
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

    def send_sync(self, now: float, fused: bool, operational: bool) -> None:
        """The synchronous TPDOs of a SYNC that :meth:`sample` did not send (all of them when it
        did not run); ``fused``: the caller sent the one early TPDO itself (counted here)."""
        if self.sampled:
            self.sampled = False
            tpdos = self.late_tpdos
        elif fused:
            c = self.early_tpdos[0]  # the fast_sample channel: type 1, sent at every SYNC
            c.last_tx_s = now
            c.event_pending = False
            self.tpdos_sent += 1
            tpdos = self.late_tpdos
        else:
            tpdos = self.sync_tpdos
        if not operational or not tpdos:
            return
        v = self._values
        send = self._send
        for c in tpdos:
            if c.transmission_type == 0:
                data = self.pack(c)
                if data != c.last_data:
                    self.transmit(c, data, now)
                continue
            n = c.sync_counter + 1
            if n >= c.transmission_type:
                c.sync_counter = 0
                # transmit(c, pack(c)), inlined: this runs for every drive at every SYNC
                if c.derived:
                    self._materialize()
                data = c.codec.pack(*c.getter(v))
                c.last_tx_s = now
                c.event_pending = False
                self.tpdos_sent += 1
                send(c.cob_id, data)
            else:
                c.sync_counter = n

    def check_events(self, now: float) -> None:
        """Send the event-driven TPDOs whose data changed (OPERATIONAL)."""
        for c in self.event_tpdos:
            if self.pack(c) != c.last_data:
                c.event_pending = True
                self.event_pending = True
        if self.event_pending:
            self.send_events(now)

    def send_events(self, now: float) -> None:
        pending = False
        for c in self.event_tpdos:
            if c.event_pending:
                if now - c.last_tx_s < c.inhibit_time_s:
                    pending = True
                    continue  # sent by poll() or the next SYNC once the inhibit time has passed
                self.transmit(c, self.pack(c), now)
        self.event_pending = pending

    def poll(self, now: float) -> None:
        """Event timers (OPERATIONAL): due TPDOs are sent, inhibit times permitting."""
        for c in self.event_tpdos:
            if c.event_timer_s and now - c.last_tx_s >= c.event_timer_s:
                c.event_pending = True
                self.event_pending = True
        if self.event_pending:
            self.send_events(now)

    def pack(self, c: pdo.PdoChannel) -> bytes:
        if c.derived:
            self._materialize()
        return c.codec.pack(*c.getter(self._values))

    def transmit(self, c: pdo.PdoChannel, data: bytes, now: float) -> None:
        c.last_data = data
        c.last_tx_s = now
        c.event_pending = False
        self.tpdos_sent += 1
        self._send(c.cob_id, data)


def saturate_i32(x: int) -> int:
    return _I32_MIN if x < _I32_MIN else (_I32_MAX if x > _I32_MAX else x)
