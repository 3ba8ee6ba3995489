"""A physical CAN bus in time: what a virtual bus does not have.

A virtual CAN bus delivers every frame at once. On a wire, a frame occupies the medium for its
wire time (its bit-stuffed length over the bit rate, :mod:`drivers.can_frames`), one frame at a
time; when the bus falls idle every node with a frame waiting starts it together and bitwise
arbitration lets the lowest identifier through (ISO 11898-1: a dominant 0 overwrites a
recessive 1). :class:`CanMedium` is that, as a discrete-event model with no I/O and no clock of
its own: the caller offers frames with the time they became ready and asks which frames have
finished by a time it gives.

The model, and where it is simpler than a wire:

- Each transmitter (a CAN controller: the host, each drive) queues its frames first in, first
  out, and only the head of its queue takes part in arbitration, as a SocketCAN host does (one
  qdisc queue, one frame in the controller at a time). A transmitter's queue holds at most
  ``queue_limit`` frames; a frame offered to a full queue is dropped and counted, as SocketCAN
  refuses a write with ENOBUFS when the interface queue (``txqueuelen``, 10 by default) is full.
- Arbitration compares the 11-bit base identifier, then (same base) a standard data frame beats
  a standard remote frame beats an extended frame, then the 18-bit extension, then the RTR bit:
  the bit order of the arbitration field. Among frames with the same identifier (an error in a
  CANopen network) the one ready first goes.
- A frame is never pre-empted once started. A start is only decided for a time the caller has
  reached (``advance(now)``), because a frame offered later with a lower identifier could still
  have won an arbitration that lies in the future.
- Wire times are worst-case bit stuffing with the interframe space (:func:`frame_time_table`),
  so the model errs towards a slower bus; no error frames, no retransmissions, no bus-off.
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass

import numpy as np

from drivers.can_frames import BitTiming, frame_time_table
from drivers.frame import FLAG_BRS, FLAG_EXTENDED, FLAG_FD, FLAG_REMOTE

#: SocketCAN's default interface queue (``ip link show can0``: qlen 10).
DEFAULT_HOST_QUEUE = 10
#: Transmit buffers of a drive's CAN controller (a few message objects; 8 is generous).
DEFAULT_NODE_QUEUE = 8

#: Times closer than this are the same instant (a frame's end computed as a sum of bit times is
#: not exactly the end a caller computes).
_EPS_S = 1e-12
_WAIT_BIN_S = 1e-6  # histogram of queueing waits: 1 us bins ...
_WAIT_BINS = 100_000  # ... up to 100 ms (longer waits land in the last bin)


def arbitration_key(cob_id: int, flags: int) -> int:
    """An integer that orders frames as bitwise arbitration does (lower wins).

    Layout, most significant first: base id (11 bits), RTR-or-SRR (1: recessive), IDE,
    extension (18 bits), RTR of an extended frame.
    """
    if flags & FLAG_EXTENDED:
        base = (cob_id >> 18) & 0x7FF
        return (base << 21) | (1 << 20) | (1 << 19) | ((cob_id & 0x3FFFF) << 1) | (1 if flags & FLAG_REMOTE else 0)
    return ((cob_id & 0x7FF) << 21) | ((1 if flags & FLAG_REMOTE else 0) << 20)


@dataclass(frozen=True)
class MediumReport:
    """What the bus carried (times in seconds unless the name says otherwise)."""

    bitrate: int
    data_bitrate: int | None
    #: frames that crossed the wire completely
    frames: int
    #: frames offered in CAN FD format (of which with bit-rate switching)
    fd_frames: int
    brs_frames: int
    busy_s: float
    span_s: float
    #: busy time over the time from the first frame offered to the last time reached [%]
    load_pct: float
    dropped: dict[str, int]
    #: time from ready to start on the wire, by transmitter group ("host", "nodes") [us]
    wait_us: dict[str, dict]
    max_backlog: int

    def to_dict(self) -> dict:
        return {
            "bitrate": self.bitrate,
            "data_bitrate": self.data_bitrate,
            "frames": self.frames,
            "fd_frames": self.fd_frames,
            "brs_frames": self.brs_frames,
            "busy_s": self.busy_s,
            "span_s": self.span_s,
            "load_pct": self.load_pct,
            "dropped": dict(self.dropped),
            "wait_us": {k: dict(v) for k, v in self.wait_us.items()},
            "max_backlog": self.max_backlog,
        }


class _Transmitter:
    __slots__ = ("name", "group", "fifo", "limit", "dropped")

    def __init__(self, name: str, group: str, limit: int):
        self.name = name
        self.group = group
        self.fifo: deque = deque()
        self.limit = limit
        self.dropped = 0


class CanMedium:
    """One CAN bus in time (see the module docstring).

    :param timing: bit rates of the bus.
    :param queue_limits: frames a transmitter may have waiting, by transmitter name; others get
        ``default_queue``.
    """

    def __init__(self, timing: BitTiming, *, queue_limits: dict[str, int] | None = None,
                 default_queue: int = DEFAULT_NODE_QUEUE):
        for name, limit in {**(queue_limits or {}), "(default)": default_queue}.items():
            if not isinstance(limit, int) or isinstance(limit, bool) or limit < 1:
                raise ValueError(f"the transmit queue of {name} must hold at least 1 frame, got {limit!r}")
        self.timing = timing
        self._limits = dict(queue_limits or {})
        self._default_queue = default_queue
        # wire time by payload length, for each kind of frame (classic/FD, BRS, extended)
        self._tables = {
            (fd, brs, ext): frame_time_table(timing, fd=fd, brs=brs, extended=ext)
            for fd in (False, True) for brs in ((False, True) if fd else (False,)) for ext in (False, True)
        }
        self._tx: dict[str, _Transmitter] = {}
        self._tx_list: list[_Transmitter] = []
        self._on_wire = None  # (t_end, frame tuple, transmitter) or None
        self._bus_free = -np.inf
        self._reached = -np.inf
        self._first = None
        self._busy_s = 0.0
        self._frames = 0
        self._fd_frames = 0
        self._brs_frames = 0
        self._backlog = 0
        self._max_backlog = 0
        self._waits = {"host": np.zeros(_WAIT_BINS + 1, np.int64), "nodes": np.zeros(_WAIT_BINS + 1, np.int64)}
        self._wait_max = {"host": 0.0, "nodes": 0.0}
        self.done: deque = deque()

    # -- offering ----------------------------------------------------------------------------

    def wire_time_s(self, flags: int, length: int) -> float:
        """Seconds a frame with these flags and payload length holds the bus."""
        fd = bool(flags & FLAG_FD)
        table = self._tables[(fd, bool(flags & FLAG_BRS) and fd, bool(flags & FLAG_EXTENDED))]
        if flags & FLAG_REMOTE:
            return table[0]  # a remote frame carries no data field
        return table[min(length, len(table) - 1)]

    def offer(self, t_ready: float, transmitter: str, cob_id: int, flags: int, length: int,
              payload: object = None, group: str = "nodes") -> bool:
        """Queue a frame at ``transmitter``; False when its queue is full (the frame is dropped).

        ``t_ready`` earlier than a time already reached counts as that time (the past is
        decided). ``payload`` comes back with the frame from :attr:`done`.
        """
        tx = self._tx.get(transmitter)
        if tx is None:
            tx = _Transmitter(transmitter, group, self._limits.get(transmitter, self._default_queue))
            self._tx[transmitter] = tx
            self._tx_list.append(tx)
        if len(tx.fifo) >= tx.limit:
            tx.dropped += 1
            return False
        if flags & FLAG_FD:
            self._fd_frames += 1
            if flags & FLAG_BRS:
                self._brs_frames += 1
        if t_ready < self._reached:
            t_ready = self._reached
        if self._first is None:
            self._first = t_ready
        tx.fifo.append((t_ready, arbitration_key(cob_id, flags), self.wire_time_s(flags, length), payload))
        self._backlog += 1
        if self._backlog > self._max_backlog:
            self._max_backlog = self._backlog
        return True

    # -- time ----------------------------------------------------------------------------------

    def advance(self, now: float) -> None:
        """Decide the bus up to ``now``: frames that finished by then go to :attr:`done` as
        ``(t_end, payload)``, in the order they crossed the bus."""
        if now > self._reached:
            self._reached = now
        while True:
            on_wire = self._on_wire
            if on_wire is not None:
                if on_wire[0] > now + _EPS_S:
                    return
                self._on_wire = None
                self._busy_s += on_wire[2]
                self._frames += 1
                self.done.append((on_wire[0], on_wire[1]))
            best = None
            earliest = np.inf
            for tx in self._tx_list:
                if tx.fifo:
                    head = tx.fifo[0]
                    if head[0] < earliest:
                        earliest = head[0]
            if earliest == np.inf:
                return
            t_start = earliest if earliest > self._bus_free else self._bus_free
            if t_start > now + _EPS_S:
                return
            for tx in self._tx_list:
                if tx.fifo:
                    head = tx.fifo[0]
                    if head[0] <= t_start + _EPS_S and (best is None or (head[1], head[0]) < (best[0][1], best[0][0])):
                        best = (head, tx)
            head, tx = best
            tx.fifo.popleft()
            self._backlog -= 1
            t_ready, _, wire_s, payload = head
            t_end = t_start + wire_s
            self._bus_free = t_end
            wait = t_start - t_ready
            group = tx.group
            self._waits[group][min(int(wait / _WAIT_BIN_S), _WAIT_BINS)] += 1
            if wait > self._wait_max[group]:
                self._wait_max[group] = wait
            self._on_wire = (t_end, payload, wire_s)

    def next_event(self) -> float:
        """The earliest time at which :meth:`advance` can change something (inf: idle)."""
        if self._on_wire is not None:
            return self._on_wire[0]
        earliest = np.inf
        for tx in self._tx_list:
            if tx.fifo and tx.fifo[0][0] < earliest:
                earliest = tx.fifo[0][0]
        if earliest == np.inf:
            return earliest
        return earliest if earliest > self._bus_free else self._bus_free

    @property
    def backlog(self) -> int:
        """Frames waiting in the transmitters' queues (not the one on the wire)."""
        return self._backlog

    # -- report --------------------------------------------------------------------------------

    def report(self) -> MediumReport:
        span = (self._reached - self._first) if self._first is not None and self._reached > self._first else 0.0
        dropped: dict[str, int] = {}
        for tx in self._tx_list:
            dropped[tx.group] = dropped.get(tx.group, 0) + tx.dropped
        waits = {group: histogram_summary(hist, _WAIT_BIN_S, self._wait_max[group]) for group, hist in self._waits.items()}
        return MediumReport(
            bitrate=self.timing.bitrate, data_bitrate=self.timing.data_bitrate, frames=self._frames,
            fd_frames=self._fd_frames, brs_frames=self._brs_frames,
            busy_s=self._busy_s, span_s=span, load_pct=100.0 * self._busy_s / span if span > 0 else 0.0,
            dropped=dropped, wait_us=waits, max_backlog=self._max_backlog)


def histogram_summary(hist: np.ndarray, bin_s: float, max_s: float) -> dict:
    """``n`` and p50/p99/max [us] of a histogram of durations in bins of ``bin_s`` (each
    percentile reported at its bin's upper edge, never above the true maximum ``max_s``)."""
    n = int(hist.sum())
    out: dict = {"n": n}
    if not n:
        out.update(p50=0.0, p99=0.0, max=0.0)
        return out
    cum = np.cumsum(hist)
    for key, p in (("p50", 50.0), ("p99", 99.0)):
        idx = int(np.searchsorted(cum, p / 100.0 * n))
        out[key] = min((idx + 1) * bin_s, max_s) * 1e6
    out["max"] = max_s * 1e6
    return out
