"""Where a received frame goes: NMT to all nodes, SYNC to the cycle, SDO/RPDO to its node.

:class:`Router` keeps the table from identifier to destination, rebuilt when a node changes an
identifier it consumes (PDO or SYNC COB-ID), and dispatches any frame; the emulator's receive
loop takes the cyclic cases (RPDO, SYNC) from :attr:`Router.route` itself, without the call.
Bad frames are counted, never raised (docs/bus-protocol.md, section 7).
"""

from __future__ import annotations

from typing import Callable

from drivers.cia402 import cob
from drivers.frame import FLAG_BRS, FLAG_ERROR, FLAG_EXTENDED, FLAG_FD, NOT_CANOPEN

# Kinds of routed identifiers: (R_RPDO, node, channel), (R_SYNC, node indices), (R_NMT,), (R_SDO, node).
R_RPDO, R_SYNC, R_NMT, R_SDO = range(4)
#: The bits of a SYNC that choose the TPDOs' format.
FD_BITS = FLAG_FD | FLAG_BRS


class Router:
    """The receive side of the emulator's ``nodes``.

    :param transmitter: the send path, whose TPDO format (:attr:`Transmitter.pdo_flags`)
        follows the SYNC's.
    :param on_sync_format: ``on_sync_format(flags)``: a SYNC frame whose FD/BRS bits differ
        from the TPDOs' format (the drives answer in its format).
    :param on_sync: ``on_sync(node_indices, now)``: an empty SYNC frame for those nodes.
    :param on_change: ``on_change(now)``: after an NMT or SDO frame (what the nodes consume, or
        whether a drive applies torque, may have changed).
    :param on_nmt: ``on_nmt(data, now)``: after the nodes took an NMT command.
    :param hooks: the fault hooks (:class:`~plant_emulator.fault_hooks.FaultHooks`): dropped
        received frames.
    """

    def __init__(self, nodes, report, hooks, transmitter, *, on_sync_format: Callable[[int], None],
                 on_sync: Callable[[list[int], float], None], on_change: Callable[[float], None],
                 on_nmt: Callable[[bytes, float], None] | None = None):
        self.nodes = nodes
        self._report = report
        self._hooks = hooks
        self._rx_plain = hooks.rx_plain  # no plan drops received frames
        self._tx = transmitter
        self._on_sync_format = on_sync_format
        self._on_sync = on_sync
        self._on_change = on_change
        self._on_nmt = on_nmt
        #: identifier -> destination; changed in place, so a loop may hold it
        self.route: dict[int, tuple] = {}
        #: the identifiers of synchronous RPDOs (transmission type 0..240: they only latch a
        #: command for the next SYNC); changed in place, as :attr:`route`
        self.sync_rpdo_ids: set[int] = set()
        self._sync_ids: dict[int, list[int]] = {}
        self._key: tuple[int, ...] = ()

    def refresh(self) -> None:
        """Rebuild the table if a node changed what it consumes (its ``routing_version``)."""
        key = tuple(n.routing_version for n in self.nodes)
        if key == self._key:
            return
        self._key = key
        sync_ids: dict[int, list[int]] = {}
        route: dict[int, tuple] = {}
        for i, node in enumerate(self.nodes):
            sync_ids.setdefault(node.sync_cob_id, []).append(i)
            for cob_id, channel in node.receive_routes():
                route[cob_id] = (R_SDO, node) if channel is None else (R_RPDO, node, channel)
        for cob_id, indices in sync_ids.items():
            route[cob_id] = (R_SYNC, indices)
        route[cob.NMT] = (R_NMT,)  # NMT first, SYNC second, then the nodes' own (as CiA 301 ranks them)
        self._sync_ids = sync_ids
        self.route.clear()
        self.route.update(route)
        self.sync_rpdo_ids.clear()
        self.sync_rpdo_ids.update(cob_id for cob_id, r in route.items() if r[0] == R_RPDO and r[2].transmission_type <= 240)

    def dispatch(self, cob_id: int, flags: int, data, now: float) -> None:
        """Route one received frame, counted in the report."""
        r = self._report
        r.frames_received += 1
        if not self._rx_plain and self._hooks.drop_received(cob_id, now):
            return
        if flags & NOT_CANOPEN:
            self._dispatch_special(cob_id, flags, now)
            return
        route = self.route.get(cob_id)
        if route is None:
            r.unknown_id += 1
            return
        kind = route[0]
        if kind == R_RPDO:
            route[1].on_rpdo(route[2], data, now)
            return
        if kind == R_SYNC:
            if flags & FD_BITS != self._tx.pdo_flags:
                self._on_sync_format(flags)
            if len(data) != 0:
                # CiA 301: SYNC is empty unless a SYNC counter (0x1019) is configured; this
                # drive has none.
                for i in route[1]:
                    self.nodes[i].traffic.sync_wrong_length += 1
                return
            self._on_sync(route[1], now)
            return
        if kind == R_NMT:
            for node in self.nodes:
                node.on_nmt(data, now)
            if self._on_nmt is not None:
                self._on_nmt(bytes(data), now)
        else:
            route[1].on_frame(cob_id, data, now)
        self._on_change(now)

    def _dispatch_special(self, cob_id: int, flags: int, now: float) -> None:
        """Error, extended and remote frames (rare: counted, the RTR ones by their node)."""
        r = self._report
        if flags & FLAG_ERROR:
            r.error_frames += 1
            return
        if flags & FLAG_EXTENDED:
            r.extended_id += 1
            return
        if cob_id == cob.NMT:
            for node in self.nodes:
                node.on_nmt(b"", now)
            self.refresh()
            return
        if cob_id in self._sync_ids:
            for i in self._sync_ids[cob_id]:
                self.nodes[i].traffic.sync_wrong_length += 1
            return
        route = self.route.get(cob_id)
        if route is not None:
            route[1].on_frame(cob_id, b"", now, is_remote=True)
            return
        # Remote requests for a node's TPDO identifier are the node's to count.
        for node in self.nodes:
            if node.on_frame(cob_id, b"", now, is_remote=True):
                break
        else:
            r.remote_unknown += 1
