"""The fused feedback: a SYNC's feedback TPDOs packed straight into frames built ahead.

When every node of a SYNC has the default TPDO2 (:attr:`DriveNode.fast_sample`: position and
velocity actual, transmission type 1), the emulator need not ask each node for its frame: it
packs the sampled encoder values into the data buffers of prepared :class:`can.Message`
objects and hands them to the bus in one ``send_many``. This is the path of the feedback at
ten thousand SYNCs a second; the nodes count the frames afterwards
(``sync_feedback(..., sampled=True)``).
"""

from __future__ import annotations

from typing import Callable

import can

from drivers.frame import FLAG_BRS, FLAG_FD

#: ``(node indices, pack(positions, velocities) or None, messages, guard)``
Plan = tuple


def fused_plan(nodes, indices: list[int], pdo_flags: int) -> Plan:
    """The feedback TPDOs of the nodes ``indices`` (those of one SYNC), when every one of them
    has a :attr:`DriveNode.fast_sample`: ``(indices, pack(positions, velocities), messages, the
    speed [counts/s] from which a node keeps its feedback for after its bookkeeping)``; else
    ``(indices, None, [], 0.0)``. ``pdo_flags``: the FD/BRS bits of the TPDOs."""
    if not indices:
        return (indices, None, [], 0.0)
    fast = [nodes[i].fast_sample for i in indices]
    if not all(f is not None for f in fast):
        return (indices, None, [], 0.0)
    packers, msgs = [], []
    for i, (cob_id, codec, _) in zip(indices, fast):
        buf = bytearray(codec.size)
        packers.append((codec.pack_into, buf, i))
        msg = can.Message(arbitration_id=cob_id, data=buf, is_extended_id=False,
                          is_fd=bool(pdo_flags & FLAG_FD), bitrate_switch=bool(pdo_flags & FLAG_BRS))
        msg.data = buf  # the frame's data is this buffer, repacked at each SYNC
        msgs.append(msg)
    return (indices, _packer(packers), msgs, min(f[2] for f in fast))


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
