"""The cyclic exchange of a master: SYNC, the feedback TPDOs, the command RPDOs.

One cycle (``docs/bus-protocol.md``, section 3, one period of delay)::

    send_sync()   # drain what came before, SYNC k, arm the feedback deadline
    collect()     # the feedback TPDO of every node of SYNC k -> position_counts, ...
    write(tau)    # the command RPDO of every node (controlword + torque), applied at SYNC k+1

``read()`` is ``send_sync()`` then ``collect()``. This is the hot path of a 10 kHz loop: it
is written once, against the raw calls of :class:`drivers.frame.RawBus`, on preallocated
numpy arrays, ``struct`` codecs derived from the EDS and preallocated ``can.Message`` objects
for the RPDOs; per cycle it allocates only what the bus's ``recv_raw`` returns and the tuples
``struct.unpack_from`` makes. Frames that are not this cycle's feedback go to the
:class:`~drivers.cia402.dispatch.Dispatcher`.
"""

from __future__ import annotations

import struct
from typing import Callable, Iterable

import can
import numpy as np

from drivers import frame
from drivers.cia402 import cob
from drivers.cia402.dispatch import FEEDBACK, ID_SPACE, Dispatcher
from drivers.cia402.errors import BusError, FeedbackTimeout
from drivers.cia402.nmt_master import NmtMaster
from drivers.cia402.objects import RATED_TORQUE_MNM, TARGET_TORQUE_PERMILLE
from drivers.cia402.od import DriveDictionary
from drivers.cia402.setup import DriveSetup
from drivers.cia402.watch import DriveWatch
from drivers.units import nm_to_micro_nm

#: Raw-frame flag bits that make a frame something other than a plain data frame (FD and BRS
#: do not: a CAN FD data frame is one).
_NOT_PLAIN = frame.NOT_CANOPEN


class CyclicExchange:
    """SYNC, feedback and command of ``node_ids`` (in joint order).

    ``od`` is the dictionary the frame layouts are derived from (the mapped objects' types);
    ``pdo_format`` is a key of :data:`drivers.frame.PDO_FORMATS`: the SYNC and the RPDOs go
    out in it, feedback is accepted in any format.
    """

    def __init__(self, dispatcher: Dispatcher, watch: DriveWatch, nmt: NmtMaster, setup: DriveSetup,
                 od: DriveDictionary, node_ids: Iterable[int], *, feedback_timeout_s: float,
                 clock: Callable[[], float], pdo_format: str = "classic"):
        self._dispatcher = dispatcher
        self._watch = watch
        self._nmt = nmt
        self.node_ids = tuple(node_ids)
        self.feedback_timeout_s = feedback_timeout_s
        self.clock = clock
        self._counters = dispatcher.counters
        n = len(self.node_ids)
        self.position_counts = np.zeros(n, np.int64)
        self.velocity_counts_per_s = np.zeros(n, np.int64)
        self.controlword = np.zeros(n, np.int64)
        self.torque_unm = np.zeros(n, np.int64)
        self.sync_count = 0
        self._deadline = 0.0
        self._all_mask = (1 << n) - 1
        # The feedback slot of every identifier: the node's index for its feedback TPDO, else -1
        # (one list lookup tells feedback from anything else).
        self._slot = [dispatcher.node[c] if dispatcher.kind[c] == FEEDBACK else -1 for c in range(ID_SPACE)]
        bus = dispatcher.bus
        # Bound once: the hot path makes no attribute lookups on the bus.
        self._recv_raw = bus.recv_raw
        self._send_raw = bus.send_raw
        self._send_many = bus.send_many
        self._pdo_flags = frame.PDO_FORMATS[pdo_format]
        # ------------------------------------------------------------- codecs from the EDS
        self._feedback = od.pdo_codec(setup.tpdos[setup.feedback_tpdo].mapping)
        command = setup.rpdos[setup.command_rpdo].mapping
        self._command = od.pdo_codec(command)
        # The torque object is micro N m (0x2071 of the EDCAL drive) or, on a drive without
        # it, the standard 0x6071 in per mille of the rated torque 0x6076 [mN m]:
        # per mille = micro N m / rated mN m. The divisor is read from the drive at configure.
        self.torque_per_mille = command[1] == TARGET_TORQUE_PERMILLE
        rated = int(od.entry(*RATED_TORQUE_MNM).default) if od.get(*RATED_TORQUE_MNM) else 1
        self.rated_mnm = np.full(n, rated, np.int64)
        self._torque_range = od.entry(*command[1]).natural_range()
        fd, brs = bool(self._pdo_flags & frame.FLAG_FD), bool(self._pdo_flags & frame.FLAG_BRS)
        self._rpdo_msgs = [
            can.Message(arbitration_id=cob.rpdo(setup.command_rpdo, nid), data=bytes(self._command.size),
                        is_extended_id=False, is_fd=fd, bitrate_switch=brs)
            for nid in self.node_ids]
        nm_to_micro_nm(0.0)  # compile/load the unit kernel now, not in the first cycle

    def read(self) -> None:
        """Send SYNC and collect this SYNC's feedback TPDO of every node.

        Fills :attr:`position_counts` and :attr:`velocity_counts_per_s`. Raises
        :class:`FeedbackTimeout` if a TPDO is missing at the deadline,
        :class:`DriveFault` / :class:`NmtStateChanged` / :class:`HeartbeatLost` when a
        drive reports one. With several buses, call :meth:`send_sync` on every master
        first and then :meth:`collect` on each, so the drives of all buses sample together.
        """
        self.send_sync()
        self.collect()

    def send_sync(self) -> None:
        """Start a cycle: drain what arrived before it, send SYNC, arm the feedback deadline.

        Whatever is queued before the SYNC leaves arrived before it: feedback among it is
        late (of an earlier SYNC) and must not pass for this one's, or the loop would run a
        period behind from then on. It is counted as stale; other frames are handled."""
        slot = self._slot
        size = self._feedback.size
        counters = self._counters
        recv_raw = self._recv_raw
        dispatch = self._dispatcher.dispatch
        try:
            got = recv_raw(0.0)
            while got is not None:
                cob_id, flags, data = got
                if not flags & _NOT_PLAIN and cob_id < ID_SPACE and slot[cob_id] >= 0:
                    if len(data) != size:
                        counters.wrong_length += 1
                    else:
                        counters.stale_feedback += 1
                else:
                    dispatch(cob_id, flags, data)
                got = recv_raw(0.0)
            self._send_raw(cob.SYNC, b"", self._pdo_flags)
        except can.CanError as exc:
            raise BusError(f"CAN bus failure: {exc}") from exc
        self.sync_count += 1
        self._deadline = self.clock() + self.feedback_timeout_s

    def collect(self) -> None:
        """Wait (until the deadline :meth:`send_sync` armed) for this SYNC's feedback."""
        clock = self.clock
        deadline = self._deadline
        missing = self._all_mask
        slot = self._slot
        unpack = self._feedback.unpack_from
        size = self._feedback.size
        pos, vel = self.position_counts, self.velocity_counts_per_s
        recv_raw = self._recv_raw
        watch = self._watch
        while missing:
            remaining = deadline - clock()
            if remaining <= 0:
                raise FeedbackTimeout([self.node_ids[i] for i in range(len(self.node_ids)) if missing >> i & 1],
                                      self.sync_count, self.feedback_timeout_s)
            try:
                got = recv_raw(remaining)
            except can.CanError as exc:
                raise BusError(f"cannot receive from the CAN bus: {exc}") from exc
            if got is None:
                continue
            cob_id, flags, data = got
            i = slot[cob_id] if not flags & _NOT_PLAIN and cob_id < ID_SPACE else -1
            if i >= 0:
                bit = 1 << i
                if len(data) != size:
                    self._counters.wrong_length += 1
                elif missing & bit:
                    pos[i], vel[i] = unpack(data)
                    missing &= ~bit
                else:
                    self._counters.stale_feedback += 1
            else:
                self._dispatcher.dispatch(cob_id, flags, data)
                if watch.pending is not None:
                    watch.raise_pending()
        nmt = self._nmt
        if nmt.watching and clock() - nmt.oldest_heartbeat_s > nmt.heartbeat_timeout_s:
            nmt.check_heartbeats()
        if watch.pending is not None:
            watch.raise_pending()

    def write(self, torque_unm: np.ndarray | None = None) -> None:
        """Send every node its command RPDO: controlword + target torque [micro N m].

        ``torque_unm`` (int, per joint) is copied into :attr:`torque_unm` first; the
        drives apply it at the next SYNC. The controlword is :attr:`controlword`, which
        the enable/disable sequences set. The RPDOs go out as one batch (one write per peer
        on uvcan).
        """
        if torque_unm is not None:
            self.torque_unm[:] = torque_unm
        pack_into = self._command.pack_into
        cw, tq = self.controlword, self.torque_unm
        msgs = self._rpdo_msgs
        try:
            if self.torque_per_mille:
                lo, hi = self._torque_range
                rated = self.rated_mnm
                for i, msg in enumerate(msgs):
                    v = round(int(tq[i]) / int(rated[i]))
                    pack_into(msg.data, 0, int(cw[i]), lo if v < lo else hi if v > hi else v)
            else:
                for i, msg in enumerate(msgs):
                    pack_into(msg.data, 0, int(cw[i]), int(tq[i]))
            self._send_many(msgs)
        except can.CanError as exc:
            raise BusError(f"cannot send on the CAN bus: {exc}") from exc
        except struct.error as exc:
            raise ValueError(f"torque command out of the wire range (i32 micro N m): {tq}") from exc

    def write_nm(self, torque_nm: np.ndarray) -> None:
        """:meth:`write` with torques in N m (converted by :func:`drivers.units.nm_to_micro_nm`)."""
        tq = self.torque_unm
        for i in range(len(tq)):
            tq[i] = nm_to_micro_nm(float(torque_nm[i]))
        self.write()

    def cycle(self, torque_unm: np.ndarray | None = None) -> None:
        """One exchange while idle or enabling: :meth:`write` then :meth:`read`."""
        self.write(torque_unm)
        self.read()
