"""How one CAN or CAN FD frame travels between uvcan nodes.

Frames follow each other on a byte stream (an AF_UNIX SOCK_STREAM connection); each is a
10-byte little-endian header, then the payload, so its size is known from its header:
``HEADER_SIZE + (0 if flags & FLAG_REMOTE else length)``.

====== ===== ==========================================================================
offset type  content
====== ===== ==========================================================================
0      u32   sequence number of the sender (one per ``send``, the same for every peer);
             a receiver that sees a gap knows that many frames were dropped for it
4      u32   arbitration id (11 or 29 bits, no flag bits)
8      u8    flags, the ``FLAG_*`` bits of :mod:`drivers.frame`
9      u8    payload length in bytes (for a remote frame: the requested DLC, no payload)
10     bytes payload, 0..8 bytes (classic) or one of the CAN FD lengths 0..8, 12, 16, 20,
             24, 32, 48, 64 (ISO 11898-1:2015, table of DLC to data length)
====== ===== ==========================================================================

A CAN FD payload whose length is not one of the FD lengths is padded with zeros to the
next one, as a CAN FD controller (and the Linux kernel's ``can_fd_len2dlc``) does.
"""

from __future__ import annotations

import struct

import can

from ..frame import (
    CLASSIC_MAX_LEN,
    FD_MAX_LEN,
    FD_PADDED_LEN,
    FLAG_BRS,
    FLAG_ERROR,
    FLAG_ESI,
    FLAG_EXTENDED,
    FLAG_FD,
    FLAG_REMOTE,
    KNOWN_FLAGS,
)
from .errors import UVCanFrameError

HEADER = struct.Struct("<IIBB")
HEADER_SIZE = HEADER.size
#: Largest message on the wire; receive buffers use this size.
MAX_WIRE_SIZE = HEADER_SIZE + 64

SEQ_MASK = 0xFFFFFFFF
MAX_STANDARD_ID = 0x7FF
MAX_EXTENDED_ID = 0x1FFFFFFF

def encode_message(msg, seq: int) -> bytes:
    """Validate a :class:`can.Message` and return its wire form.

    :raises UVCanFrameError: for anything a CAN controller would refuse to send.
    """
    arbitration_id = msg.arbitration_id
    data = msg.data
    if data is None:
        data = b""
    elif data.__class__ is not bytearray and data.__class__ is not bytes:
        data = _as_bytes(data)
    length = len(data)
    if arbitration_id.__class__ is not int:
        arbitration_id = _as_id(arbitration_id)
    if msg.is_extended_id:
        flags = FLAG_EXTENDED
        if not 0 <= arbitration_id <= MAX_EXTENDED_ID:
            raise UVCanFrameError(
                f"extended arbitration id {arbitration_id:#x} is out of range 0..0x1FFFFFFF"
            )
    else:
        flags = 0
        if not 0 <= arbitration_id <= MAX_STANDARD_ID:
            raise UVCanFrameError(
                f"standard arbitration id {arbitration_id:#x} is out of range 0..0x7FF "
                "(set is_extended_id=True for a 29-bit id)"
            )
    if msg.is_fd:
        if length > FD_MAX_LEN:
            raise UVCanFrameError(
                f"a CAN FD frame carries at most 64 data bytes, this one has {length}"
            )
        if msg.is_remote_frame:
            raise UVCanFrameError("CAN FD has no remote frames: clear is_fd or is_remote_frame")
        flags |= FLAG_FD
        if msg.bitrate_switch:
            flags |= FLAG_BRS
        if msg.error_state_indicator:
            flags |= FLAG_ESI
        padded = FD_PADDED_LEN[length]
        if padded != length:
            data = bytes(data) + bytes(padded - length)
            length = padded
    else:
        if msg.bitrate_switch or msg.error_state_indicator:
            raise UVCanFrameError(
                "bitrate_switch and error_state_indicator exist only in CAN FD frames: "
                "set is_fd=True or clear them"
            )
        if msg.is_remote_frame:
            if msg.is_error_frame:
                raise UVCanFrameError("a frame cannot be both a remote and an error frame")
            flags |= FLAG_REMOTE
            dlc = msg.dlc if msg.dlc is not None else 0
            if not 0 <= dlc <= CLASSIC_MAX_LEN:
                raise UVCanFrameError(f"a remote frame requests 0..8 bytes, this one asks {dlc}")
            return HEADER.pack(seq, arbitration_id, flags, dlc)
        if length > CLASSIC_MAX_LEN:
            raise UVCanFrameError(
                f"a classic CAN frame carries at most 8 data bytes, this one has {length} "
                "(set is_fd=True for up to 64)"
            )
    if msg.is_error_frame:
        flags |= FLAG_ERROR
    if length == 0:
        return HEADER.pack(seq, arbitration_id, flags, 0)
    return HEADER.pack(seq, arbitration_id, flags, length) + data


def _as_bytes(data) -> bytes:
    try:
        return bytes(data)
    except (TypeError, ValueError) as exc:
        raise UVCanFrameError(
            f"frame data must be bytes or a sequence of integers 0..255, not {data!r}"
        ) from exc


def _as_id(arbitration_id) -> int:
    if isinstance(arbitration_id, int) and not isinstance(arbitration_id, bool):
        return int(arbitration_id)
    raise UVCanFrameError(f"arbitration id must be an integer, not {arbitration_id!r}")


def encode_raw(arbitration_id: int, data: bytes, flags: int, seq: int) -> bytes:
    """Wire form of a frame given as id, payload and ``FLAG_*`` bits (the fast path).

    Checks what is cheap to check (ranges, lengths); the caller owns the rest. For a
    ``FLAG_REMOTE`` frame ``len(data)`` is the requested DLC and the bytes are not sent.
    """
    if data.__class__ is not bytes and data.__class__ is not bytearray:
        data = _as_bytes(data)
    length = len(data)
    if arbitration_id.__class__ is not int:
        arbitration_id = _as_id(arbitration_id)
    if flags & ~KNOWN_FLAGS:
        raise UVCanFrameError(f"unknown uvcan flag bits {flags & ~KNOWN_FLAGS:#x}")
    limit = MAX_EXTENDED_ID if flags & FLAG_EXTENDED else MAX_STANDARD_ID
    if not 0 <= arbitration_id <= limit:
        raise UVCanFrameError(f"arbitration id {arbitration_id:#x} is out of range 0..{limit:#x}")
    if flags & FLAG_REMOTE:
        # A remote frame carries no payload: len(data) is the DLC it requests.
        if flags & FLAG_FD or length > CLASSIC_MAX_LEN:
            raise UVCanFrameError("a remote frame is classic CAN and requests 0..8 bytes")
        return HEADER.pack(seq, arbitration_id, flags, length)
    if flags & FLAG_FD:
        if length > FD_MAX_LEN:
            raise UVCanFrameError(f"a CAN FD frame carries at most 64 data bytes, this one has {length}")
        padded = FD_PADDED_LEN[length]
        if padded != length:
            data = bytes(data) + bytes(padded - length)
            length = padded
    elif length > CLASSIC_MAX_LEN:
        raise UVCanFrameError(
            f"a classic CAN frame carries at most 8 data bytes, this one has {length} "
            "(add FLAG_FD for up to 64)"
        )
    elif flags & (FLAG_BRS | FLAG_ESI):
        raise UVCanFrameError("FLAG_BRS and FLAG_ESI need FLAG_FD")
    return HEADER.pack(seq, arbitration_id, flags, length) + data


def _message_slots_known() -> bool:
    """Whether :class:`can.Message` has exactly the attributes this module fills in.

    The receive path builds messages with ``Message.__new__`` and plain attribute stores
    (cheaper than ``Message(**kwargs)``, which parses and checks every keyword). Should a python-can release add an
    attribute, this returns False and the receive path uses the constructor instead.
    """
    expected = {
        "__weakref__", "arbitration_id", "bitrate_switch", "channel", "data", "dlc",
        "error_state_indicator", "is_error_frame", "is_extended_id", "is_fd",
        "is_remote_frame", "is_rx", "timestamp",
    }  # fmt: skip
    return set(getattr(can.Message, "__slots__", ())) == expected and "__dict__" not in dir(
        can.Message
    )


FAST_MESSAGE = _message_slots_known()
