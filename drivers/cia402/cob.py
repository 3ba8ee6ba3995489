"""COB-IDs of the CANopen pre-defined connection set (CiA 301, clause 7.3.5).

An 11-bit CAN identifier is a 4-bit function code and a 7-bit node id. The helpers
here build identifiers for one node and classify a received identifier; they are
plain integer arithmetic so the cyclic path can use them without allocation.
"""

from __future__ import annotations

from enum import IntEnum

NMT = 0x000
SYNC = 0x080
MAX_NODE_ID = 127

#: Bit 31 of a PDO/SYNC/EMCY COB-ID parameter: the object does not exist / is invalid.
COB_INVALID = 0x8000_0000
#: Bit 30 of a PDO COB-ID parameter: no remote frame (RTR) allowed.
COB_NO_RTR = 0x4000_0000
#: Bit 30 of the SYNC COB-ID 0x1005: this node generates SYNC.
COB_SYNC_GENERATOR = 0x4000_0000
#: Bit 29: a 29-bit (extended) identifier.
COB_EXTENDED = 0x2000_0000
COB_ID_MASK_11 = 0x7FF


class Function(IntEnum):
    """Function code bases of the pre-defined connection set (add the node id)."""

    EMCY = 0x080
    TPDO1 = 0x180
    RPDO1 = 0x200
    TPDO2 = 0x280
    RPDO2 = 0x300
    TPDO3 = 0x380
    RPDO3 = 0x400
    TPDO4 = 0x480
    RPDO4 = 0x500
    SDO_TX = 0x580  # server -> client (response)
    SDO_RX = 0x600  # client -> server (request)
    HEARTBEAT = 0x700


def emcy(node_id: int) -> int:
    return Function.EMCY + node_id


def tpdo(n: int, node_id: int) -> int:
    """COB-ID of TPDO ``n`` (1..4) of ``node_id`` in the pre-defined set."""
    return 0x080 + 0x100 * n + node_id


def rpdo(n: int, node_id: int) -> int:
    """COB-ID of RPDO ``n`` (1..4) of ``node_id`` in the pre-defined set."""
    return 0x100 + 0x100 * n + node_id


def sdo_request(node_id: int) -> int:
    return Function.SDO_RX + node_id


def sdo_response(node_id: int) -> int:
    return Function.SDO_TX + node_id


def heartbeat(node_id: int) -> int:
    return Function.HEARTBEAT + node_id


def node_of(cob_id: int) -> int:
    """Node id part of a pre-defined-set identifier (0 for NMT and SYNC)."""
    return cob_id & 0x7F


def function_of(cob_id: int) -> int:
    """Function-code part of an identifier (``cob_id & 0x780``)."""
    return cob_id & 0x780


def check_node_id(node_id: int) -> int:
    if not 1 <= node_id <= MAX_NODE_ID:
        raise ValueError(f"CANopen node id must be 1..{MAX_NODE_ID}, got {node_id}")
    return node_id
