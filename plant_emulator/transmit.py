"""The emulator's one send path: what the drives send, onto the bus in the raw form.

The bus is a :class:`drivers.frame.RawBus` (uvcan and the timed bus natively, any other
python-can bus through :func:`drivers.frame.raw_bus`): one frame goes out with ``send_raw``,
several (a SYNC's) with one ``send_many``. During a SYNC the nodes' frames are collected
(:attr:`Transmitter.batch`) and go out together; outside one, at once.
"""

from __future__ import annotations

from typing import Callable

import can

from drivers.frame import FLAG_BRS, RawBus

#: Function codes of the transmit PDOs (TPDO1..4 = 0x180/0x280/0x380/0x480 + node id).
TPDO_FUNCTIONS = frozenset((0x180, 0x280, 0x380, 0x480))

Frames = list[tuple[int, bytes]]


class Transmitter:
    """Sends the nodes' frames and counts them in ``report`` (``frames_sent``, ``send_failures``).

    :attr:`pdo_flags`: the FD/BRS flags of the TPDOs (those of the last SYNC: the drives answer
    in the format of the master's SYNC); EMCY, SDO and heartbeats stay classic.
    :attr:`outgoing`: None, or what a fault plan does to a frame sent outside a SYNC.
    :attr:`dead`: an injected power loss: nothing goes out any more.
    """

    def __init__(self, bus: RawBus, report):
        self.bus = bus
        self._report = report
        self.batch: Frames | None = None
        self.dead = False
        self.pdo_flags = 0
        self.outgoing: Callable[[Frames], Frames] | None = None
        self._pool: list[can.Message] = []

    def send(self, cob_id: int, data: bytes) -> None:
        """What the nodes send through: collected during a SYNC, else sent at once."""
        batch = self.batch
        if batch is not None:
            batch.append((cob_id, data))
            return
        frames = [(cob_id, data)]
        if self.outgoing is not None:
            frames = self.outgoing(frames)
        if frames:
            self.transmit(frames)

    def transmit(self, frames: Frames) -> None:
        """``(cob_id, data)`` frames onto the bus: one ``send_raw``, or one ``send_many``."""
        if self.dead:
            return
        r = self._report
        flags = self.pdo_flags
        try:
            if len(frames) == 1:
                cob_id, data = frames[0]
                self.bus.send_raw(cob_id, data, flags if (cob_id & 0x780) in TPDO_FUNCTIONS else 0)
            else:
                pool = self._pool
                while len(pool) < len(frames):
                    pool.append(can.Message(is_extended_id=False))
                msgs = pool[:len(frames)]
                fd_flags = bool(flags)
                brs = bool(flags & FLAG_BRS)
                for m, (cob_id, data) in zip(msgs, frames):
                    m.arbitration_id = cob_id
                    m.data = data
                    m.dlc = len(data)
                    fd = fd_flags and (cob_id & 0x780) in TPDO_FUNCTIONS
                    m.is_fd = fd
                    m.bitrate_switch = fd and brs
                self.bus.send_many(msgs)
        except can.CanError:
            r.send_failures += len(frames)
            return
        r.frames_sent += len(frames)
