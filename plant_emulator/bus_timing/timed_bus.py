"""A python-can bus with the timing of a physical CAN bus, in front of a virtual one.

:class:`TimedBus` wraps the bus of one node that stands for *all* the other nodes of a
physical bus (the emulator, which plays the four drives): every frame it receives from the
virtual bus and every frame it sends crosses a :class:`~plant_emulator.bus_timing.medium.CanMedium`
first,
which holds it for its wire time, one frame at a time, lowest identifier first. So the
emulator sees the controller's SYNC when its last bit would have crossed the wire, the
controller sees a drive's TPDO only after the SYNC, the TPDOs of the drives with lower node
ids and its own wire time, and a cycle that does not fit its period piles up in the queues
and is dropped there, as on a wire.

Transmitters, as on the wire: every frame that comes in from the virtual bus is the host's
(one SocketCAN queue, ``host_queue`` frames deep, first in first out); a frame the wrapped
node sends is from the CANopen node its identifier names (the low 7 bits: TPDO 0x280 + id,
EMCY 0x080 + id, ...), each with its own queue of ``node_queue`` frames. The host is not told
about a frame its full queue dropped (a SocketCAN writer gets ENOBUFS): the frame is counted
in :meth:`timing_report`.

Only this node applies the timing; the other nodes of the virtual bus (the controller, a
logger) see the frames the moment they are written, so a logger's timestamps show when the
host sent a frame, not when it crossed the wire. The wrapper keeps time by being polled:
``recv_raw``/``recv`` deliver due frames, so the wrapped node must poll often (the
emulator's real-time loop spins on ``recv_raw(0)``); how late delivery ran behind the model
is reported. Error frames bypass the model.

The bus is a :class:`drivers.frame.RawBus` (``send_raw``, ``send_many``, ``recv_raw``), so the
emulator's fast path runs through it unchanged; the wrapped bus is reached through
:func:`drivers.frame.raw_bus`, one path for uvcan and for any other python-can bus.
"""

from __future__ import annotations

import time
from collections import deque
from typing import Callable, Iterable, Optional

import numpy as np
from can import BusABC, CanProtocol, Message

from drivers.can_frames import BitTiming
from plant_emulator.bus_timing.medium import DEFAULT_HOST_QUEUE, DEFAULT_NODE_QUEUE, CanMedium, histogram_summary
from drivers.frame import FLAG_ERROR, flags_of, raw_bus, raw_to_message

HOST = "host"
#: A wait for the next event shorter than this spins instead of sleeping (epoll sleeps in
#: whole milliseconds).
_SPIN_BELOW_S = 2e-3
_LATE_BIN_S = 1e-6
_LATE_BINS = 100_000


class TimedBus(BusABC):
    """``TimedBus(inner, BitTiming(1_000_000))``: ``inner`` with the timing of a physical bus.

    :param inner: the virtual bus this node is on (uvcan, python-can's virtual, ...); the
        wrapper owns it and shuts it down.
    :param timing: bit rates of the modelled bus (a frame's FD and BRS flags choose the phases).
    :param host_queue: frames the host (every sender on ``inner``) may have waiting.
    :param node_queue: frames each CANopen node of this side may have waiting.
    :param clock: monotonic seconds (tests give a fake one).
    """

    def __init__(self, inner: BusABC, timing: BitTiming, *, host_queue: int = DEFAULT_HOST_QUEUE,
                 node_queue: int = DEFAULT_NODE_QUEUE, clock: Callable[[], float] = time.monotonic,
                 **kwargs: object):
        self.inner = inner
        #: the wrapped bus in the raw form (itself on uvcan, an adapter on any other bus)
        self._inner_raw = raw_bus(inner)
        self.timing = timing
        self.medium = CanMedium(timing, queue_limits={HOST: host_queue}, default_queue=node_queue)
        self.host_queue = host_queue
        self.node_queue = node_queue
        self._clock = clock
        #: frames from the host that crossed the wire, for the wrapped node: (id, flags, data)
        self._arrived: deque = deque()
        self._late = np.zeros(_LATE_BINS + 1, np.int64)
        self._late_max = 0.0
        self._out_pool: list[Message] = []
        self.channel_info = f"{getattr(inner, 'channel_info', 'bus')} with the timing of a " \
                            f"{_rate_text(timing)} CAN bus"
        self._can_protocol = getattr(inner, "protocol", CanProtocol.CAN_FD)
        self.channel = getattr(inner, "channel", None)
        super().__init__(channel=self.channel, **kwargs)

    # -- the model's clock -------------------------------------------------------------------

    def _pump(self, now: float) -> None:
        """Take what the virtual bus holds as the host's, decide the wire up to ``now``, deliver."""
        medium = self.medium
        while True:
            frame = self._inner_raw.recv_raw(0.0)
            if frame is None:
                break
            cob_id, flags, data = frame
            if flags & FLAG_ERROR:
                self._arrived.append(frame)
                continue
            medium.offer(now, HOST, cob_id, flags, len(data), (True, cob_id, flags, bytes(data)), group="host")
        medium.advance(now)
        done = medium.done
        if not done:
            return
        out = []
        late = self._late
        while done:
            t_end, (from_host, cob_id, flags, data) = done.popleft()
            lag = now - t_end
            late[min(int(lag / _LATE_BIN_S), _LATE_BINS) if lag > 0 else 0] += 1
            if lag > self._late_max:
                self._late_max = lag
            if from_host:
                self._arrived.append((cob_id, flags, data))
            else:
                out.append((cob_id, flags, data))
        if out:
            self._send_inner(out)

    def _send_inner(self, frames: list) -> None:
        inner = self._inner_raw
        if len(frames) > 1 and not any(f[1] for f in frames):
            pool = self._out_pool
            while len(pool) < len(frames):
                pool.append(Message(is_extended_id=False))
            msgs = pool[:len(frames)]
            for m, (cob_id, _, data) in zip(msgs, frames):
                m.arbitration_id = cob_id
                m.data = data
                m.dlc = len(data)
            inner.send_many(msgs)
            return
        for cob_id, flags, data in frames:
            inner.send_raw(cob_id, data, flags)

    def _offer_own(self, cob_id: int, flags: int, data) -> None:
        now = self._clock()
        if flags & FLAG_ERROR:
            self._send_inner([(cob_id, flags, bytes(data))])
            return
        # a copy: the emulator repacks its feedback frames' buffers at every SYNC
        self.medium.offer(now, f"node {cob_id & 0x7F}", cob_id, flags, len(data),
                          (False, cob_id, flags, bytes(data)))
        self._pump(now)

    # -- sending (this node's frames go on the modelled wire) --------------------------------

    def send(self, msg: Message, timeout: Optional[float] = None) -> None:
        """Queue ``msg`` at the CANopen node its identifier names; it reaches the virtual bus
        when it has crossed the modelled wire (a full node queue drops it, counted)."""
        self._offer_own(msg.arbitration_id, flags_of(msg), b"" if msg.is_remote_frame else msg.data)

    def send_raw(self, arbitration_id: int, data: bytes, flags: int = 0) -> None:
        self._offer_own(arbitration_id, flags, data)

    def send_many(self, msgs: Iterable[Message]) -> None:
        now = self._clock()
        offer = self.medium.offer
        for msg in msgs:
            cob_id = msg.arbitration_id
            flags = flags_of(msg)
            data = b"" if msg.is_remote_frame else bytes(msg.data)
            if flags & FLAG_ERROR:
                self._send_inner([(cob_id, flags, data)])
                continue
            offer(now, f"node {cob_id & 0x7F}", cob_id, flags, len(data), (False, cob_id, flags, data))
        self._pump(now)

    # -- receiving (the host's frames, once they crossed the wire) ---------------------------

    def recv_raw(self, timeout: Optional[float] = 0.0):
        """``(arbitration_id, flags, data)`` of the next host frame that has crossed the wire,
        or None after ``timeout`` (0: poll; None: wait for ever). Drives the model's clock."""
        clock = self._clock
        arrived = self._arrived
        now = clock()
        deadline = None if timeout is None else now + timeout
        while True:
            self._pump(now)
            if arrived:
                return arrived.popleft()
            if deadline is not None and now >= deadline:
                return None
            until = self.medium.next_event()
            if deadline is not None and deadline < until:
                until = deadline
            wait = until - now
            if wait < _SPIN_BELOW_S:
                now = clock()
                continue
            # nothing due for a while: sleep on the virtual bus (a frame wakes us), for ever
            # when nothing is on the wire and no deadline was given
            sleep = None if wait == float("inf") else wait - 1e-3
            frame = self._inner_raw.recv_raw(sleep)
            now = clock()
            if frame is not None:
                cob_id, flags, data = frame
                if flags & FLAG_ERROR:
                    arrived.append(frame)
                else:
                    self.medium.offer(now, HOST, cob_id, flags, len(data), (True, cob_id, flags, bytes(data)),
                                      group="host")

    def _recv_internal(self, timeout: Optional[float]):
        frame = self.recv_raw(timeout)
        if frame is None:
            return None, False
        cob_id, flags, data = frame
        return raw_to_message(cob_id, flags, data, timestamp=time.time(), channel=self.channel), False

    # -- reporting, plumbing ----------------------------------------------------------------

    @property
    def stats(self):
        """The wrapped bus's counters (uvcan's ``UVCanStats``), if it has any."""
        return getattr(self.inner, "stats", None)

    def timing_report(self) -> dict:
        """What the modelled wire carried: load, queueing waits, drops, how late delivery ran."""
        self._pump(self._clock())
        out = self.medium.report().to_dict()
        out["host_queue"] = self.host_queue
        out["node_queue"] = self.node_queue
        late = histogram_summary(self._late, _LATE_BIN_S, self._late_max)
        out["delivery_late_us"] = late
        return out

    def shutdown(self) -> None:
        if self._is_shutdown:
            return
        super().shutdown()
        self.inner.shutdown()


def _rate_text(timing: BitTiming) -> str:
    text = f"{timing.bitrate / 1e6:g} Mbit/s"
    if timing.data_bitrate:
        text += f" / {timing.data_bitrate / 1e6:g} Mbit/s (FD with BRS)"
    return text

