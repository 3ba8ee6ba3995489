"""SDO frame layout (CiA 301, clause 7.2.4.3): command specifiers and frame builders.

Every SDO frame is 8 bytes. Byte 0 holds the command specifier in bits 7..5 (``ccs``
client to server, ``scs`` server to client) and per-service flags; an initiate frame
carries the multiplexer (index u16 little endian, sub-index u8) in bytes 1..3 and up
to 4 data bytes (expedited) or the size u32 (segmented) in bytes 4..7. A segment
carries up to 7 data bytes in bytes 1..7.

These builders are shared by the server (the emulated drive) and the lean client of
the master, so both sides agree on the layout by construction.
"""

from __future__ import annotations

import struct
from enum import IntEnum

FRAME_LENGTH = 8
_MUX = struct.Struct("<BHB")
_MUX_U32 = struct.Struct("<BHBI")


class ClientCommand(IntEnum):
    """ccs: bits 7..5 of byte 0 of a request."""

    DOWNLOAD_SEGMENT = 0
    INITIATE_DOWNLOAD = 1
    INITIATE_UPLOAD = 2
    UPLOAD_SEGMENT = 3
    ABORT = 4
    BLOCK_UPLOAD = 5
    BLOCK_DOWNLOAD = 6


class ServerCommand(IntEnum):
    """scs: bits 7..5 of byte 0 of a response."""

    UPLOAD_SEGMENT = 0
    DOWNLOAD_SEGMENT = 1
    INITIATE_UPLOAD = 2
    INITIATE_DOWNLOAD = 3
    ABORT = 4
    BLOCK_DOWNLOAD = 5
    BLOCK_UPLOAD = 6


# Flag bits of byte 0.
EXPEDITED = 0x02  # e, initiate
SIZE_INDICATED = 0x01  # s, initiate
TOGGLE = 0x10  # t, segments
NO_MORE_SEGMENTS = 0x01  # c, segments


def command_of(byte0: int) -> int:
    return byte0 >> 5


def multiplexer(data: bytes | bytearray) -> tuple[int, int]:
    """(index, subindex) of an initiate or abort frame."""
    _, index, subindex = _MUX.unpack_from(data)
    return index, subindex


# --------------------------------------------------------------------------- requests


def initiate_upload(index: int, subindex: int) -> bytes:
    return _MUX_U32.pack(ClientCommand.INITIATE_UPLOAD << 5, index, subindex, 0)


def upload_segment_request(toggle: int) -> bytes:
    return bytes((ClientCommand.UPLOAD_SEGMENT << 5 | (TOGGLE if toggle else 0),)) + bytes(7)


def initiate_download_expedited(index: int, subindex: int, payload: bytes) -> bytes:
    n = 4 - len(payload)
    if not 0 <= n <= 3:
        raise ValueError(f"expedited SDO carries 1..4 bytes, got {len(payload)}")
    byte0 = ClientCommand.INITIATE_DOWNLOAD << 5 | n << 2 | EXPEDITED | SIZE_INDICATED
    return _MUX.pack(byte0, index, subindex) + payload + bytes(n)


def initiate_download_segmented(index: int, subindex: int, size: int) -> bytes:
    return _MUX_U32.pack(ClientCommand.INITIATE_DOWNLOAD << 5 | SIZE_INDICATED, index, subindex, size)


def download_segment(toggle: int, chunk: bytes, last: bool) -> bytes:
    n = 7 - len(chunk)
    byte0 = (ClientCommand.DOWNLOAD_SEGMENT << 5 | (TOGGLE if toggle else 0) | n << 1
             | (NO_MORE_SEGMENTS if last else 0))
    return bytes((byte0,)) + chunk + bytes(n)


def abort_frame(index: int, subindex: int, code: int) -> bytes:
    """Abort transfer (same layout in both directions)."""
    return _MUX_U32.pack(ClientCommand.ABORT << 5, index, subindex, code)


def abort_code_of(data: bytes | bytearray) -> int:
    return struct.unpack_from("<I", data, 4)[0]


# --------------------------------------------------------------------------- responses


def upload_response_expedited(index: int, subindex: int, payload: bytes) -> bytes:
    n = 4 - len(payload)
    byte0 = ServerCommand.INITIATE_UPLOAD << 5 | n << 2 | EXPEDITED | SIZE_INDICATED
    return _MUX.pack(byte0, index, subindex) + payload + bytes(n)


def upload_response_segmented(index: int, subindex: int, size: int) -> bytes:
    return _MUX_U32.pack(ServerCommand.INITIATE_UPLOAD << 5 | SIZE_INDICATED, index, subindex, size)


def upload_segment_response(toggle: int, chunk: bytes, last: bool) -> bytes:
    n = 7 - len(chunk)
    byte0 = (ServerCommand.UPLOAD_SEGMENT << 5 | (TOGGLE if toggle else 0) | n << 1
             | (NO_MORE_SEGMENTS if last else 0))
    return bytes((byte0,)) + chunk + bytes(n)


def download_response(index: int, subindex: int) -> bytes:
    return _MUX_U32.pack(ServerCommand.INITIATE_DOWNLOAD << 5, index, subindex, 0)


def download_segment_response(toggle: int) -> bytes:
    return bytes((ServerCommand.DOWNLOAD_SEGMENT << 5 | (TOGGLE if toggle else 0),)) + bytes(7)
