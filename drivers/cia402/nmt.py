"""NMT commands and states (CiA 301, clauses 7.2.8.3 and 7.3.2).

The NMT master sends ``[command, node]`` on COB-ID 0x000, node 0 addressing every
node. A node reports its state in its heartbeat (COB-ID 0x700 + id, one byte); the
boot-up message is a heartbeat with state 0 (initialising).
"""

from __future__ import annotations

from enum import IntEnum

BROADCAST = 0


class NmtCommand(IntEnum):
    START = 0x01
    STOP = 0x02
    ENTER_PRE_OPERATIONAL = 0x80
    RESET_NODE = 0x81
    RESET_COMMUNICATION = 0x82


class NmtState(IntEnum):
    """State byte of the heartbeat message (bit 7, the toggle of node guarding, is 0)."""

    INITIALISING = 0x00  # the boot-up message
    STOPPED = 0x04
    OPERATIONAL = 0x05
    PRE_OPERATIONAL = 0x7F


def nmt_frame(command: NmtCommand, node_id: int = BROADCAST) -> bytes:
    """Data of an NMT node-control frame."""
    return bytes((int(command), node_id))


def state_name(state: int) -> str:
    try:
        return NmtState(state & 0x7F).name
    except ValueError:
        return f"UNKNOWN(0x{state:02X})"
