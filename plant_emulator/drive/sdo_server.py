"""SDO server of one emulated drive (CiA 301, clause 7.2.4).

Expedited and segmented upload/download, the CiA 301 abort codes, a toggle-bit check
and a server-side timeout. Block transfer is not supported and is refused with
"command specifier not valid" (0x05040001), which clients such as ``canopen`` handle
by falling back to segmented transfer.

The server knows nothing about the drive: it looks objects up in the
:class:`~drivers.cia402.od.DriveDictionary` (existence, access, size) and calls back
into the node to read and write values, so state-dependent refusals (e.g. 0x08000022)
come from the node as :class:`~drivers.cia402.od.ObjectAccessError`.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Callable

from drivers.cia402 import sdo
from drivers.cia402.abort import AbortCode
from drivers.cia402.od import DriveDictionary, ObjectAccessError, ObjectEntry

ReadValue = Callable[[ObjectEntry], bytes]
WriteBytes = Callable[[ObjectEntry, bytes], None]
Send = Callable[[bytes], None]


@dataclass
class _Transfer:
    upload: bool
    entry: ObjectEntry
    toggle: int
    deadline: float
    buffer: bytearray
    expected_size: int | None = None


class SdoServer:
    """One SDO server channel (request COB 0x600 + id, response COB 0x580 + id)."""

    def __init__(self, dictionary: DriveDictionary, read_value: ReadValue, write_bytes: WriteBytes,
                 send: Send, timeout_s: float = 1.0):
        self._od = dictionary
        self._read = read_value
        self._write = write_bytes
        self._send = send
        self.timeout_s = timeout_s
        self._transfer: _Transfer | None = None
        self.requests = 0
        self.aborts_sent = 0
        self.malformed = 0
        self.aborts_received = 0

    @property
    def busy(self) -> bool:
        return self._transfer is not None

    def cancel(self) -> None:
        """Drop a transfer in progress silently (NMT reset, entering STOPPED)."""
        self._transfer = None

    def poll(self, now: float) -> None:
        """Abort a segmented transfer the client stopped answering (0x05040000)."""
        t = self._transfer
        if t is not None and now >= t.deadline:
            self._transfer = None
            self._abort(t.entry.index, t.entry.subindex, AbortCode.SDO_PROTOCOL_TIMED_OUT)

    def handle(self, data: bytes | bytearray, now: float) -> None:
        """Process one request frame; sends the response (or abort) through ``send``."""
        self.requests += 1
        if len(data) != sdo.FRAME_LENGTH:
            # CiA 301 SDO frames are always 8 bytes; with fewer the multiplexer may be
            # missing, so a malformed request is counted and not answered.
            self.malformed += 1
            return
        ccs = sdo.command_of(data[0])
        try:
            if ccs == sdo.ClientCommand.ABORT:
                self.aborts_received += 1
                self._transfer = None
            elif ccs == sdo.ClientCommand.INITIATE_UPLOAD:
                self._initiate_upload(data, now)
            elif ccs == sdo.ClientCommand.UPLOAD_SEGMENT:
                self._upload_segment(data, now)
            elif ccs == sdo.ClientCommand.INITIATE_DOWNLOAD:
                self._initiate_download(data, now)
            elif ccs == sdo.ClientCommand.DOWNLOAD_SEGMENT:
                self._download_segment(data, now)
            else:
                self.malformed += 1
                index, subindex = sdo.multiplexer(data)
                self._transfer = None
                self._abort(index, subindex, AbortCode.COMMAND_SPECIFIER_INVALID)
        except ObjectAccessError as exc:
            self._transfer = None
            self._abort(exc.index, exc.subindex, exc.code)

    # ----------------------------------------------------------------- upload

    def _initiate_upload(self, data: bytes | bytearray, now: float) -> None:
        index, subindex = sdo.multiplexer(data)
        self._transfer = None
        entry = self._od.entry(index, subindex)
        if not entry.readable:
            raise ObjectAccessError(AbortCode.READ_OF_WRITE_ONLY, index, subindex)
        payload = self._read(entry)
        if len(payload) <= 4 and len(payload) > 0:
            self._send(sdo.upload_response_expedited(index, subindex, payload))
            return
        self._transfer = _Transfer(True, entry, 0, now + self.timeout_s, bytearray(payload))
        self._send(sdo.upload_response_segmented(index, subindex, len(payload)))

    def _upload_segment(self, data: bytes | bytearray, now: float) -> None:
        t = self._transfer
        if t is None or not t.upload:
            self.malformed += 1
            self._abort(0, 0, AbortCode.COMMAND_SPECIFIER_INVALID)
            return
        toggle = 1 if data[0] & sdo.TOGGLE else 0
        if toggle != t.toggle:
            raise ObjectAccessError(AbortCode.TOGGLE_BIT_NOT_ALTERNATED, t.entry.index, t.entry.subindex)
        chunk = bytes(t.buffer[:7])
        del t.buffer[:7]
        last = not t.buffer
        self._send(sdo.upload_segment_response(toggle, chunk, last))
        if last:
            self._transfer = None
        else:
            t.toggle ^= 1
            t.deadline = now + self.timeout_s

    # ----------------------------------------------------------------- download

    def _entry_for_download(self, index: int, subindex: int) -> ObjectEntry:
        entry = self._od.entry(index, subindex)
        if not entry.writable:
            raise ObjectAccessError(AbortCode.WRITE_OF_READ_ONLY, index, subindex)
        return entry

    def _initiate_download(self, data: bytes | bytearray, now: float) -> None:
        index, subindex = sdo.multiplexer(data)
        self._transfer = None
        entry = self._entry_for_download(index, subindex)
        byte0 = data[0]
        if byte0 & sdo.EXPEDITED:
            if byte0 & sdo.SIZE_INDICATED:
                size = 4 - ((byte0 >> 2) & 0x3)
            else:
                # Size not indicated: the object's own size (all 4 bytes for variable types).
                size = entry.size if entry.size is not None and entry.size <= 4 else 4
            self._write(entry, bytes(data[4:4 + size]))
            self._send(sdo.download_response(index, subindex))
            return
        expected = int.from_bytes(data[4:8], "little") if byte0 & sdo.SIZE_INDICATED else None
        if expected is not None and entry.size is not None and expected != entry.size:
            code = AbortCode.LENGTH_TOO_HIGH if expected > entry.size else AbortCode.LENGTH_TOO_LOW
            raise ObjectAccessError(code, index, subindex, f"{expected} bytes for {entry.type_name}")
        self._transfer = _Transfer(False, entry, 0, now + self.timeout_s, bytearray(), expected)
        self._send(sdo.download_response(index, subindex))

    def _download_segment(self, data: bytes | bytearray, now: float) -> None:
        t = self._transfer
        if t is None or t.upload:
            self.malformed += 1
            self._abort(0, 0, AbortCode.COMMAND_SPECIFIER_INVALID)
            return
        byte0 = data[0]
        toggle = 1 if byte0 & sdo.TOGGLE else 0
        if toggle != t.toggle:
            raise ObjectAccessError(AbortCode.TOGGLE_BIT_NOT_ALTERNATED, t.entry.index, t.entry.subindex)
        n = (byte0 >> 1) & 0x7
        t.buffer += data[1:8 - n]
        if t.expected_size is not None and len(t.buffer) > t.expected_size:
            raise ObjectAccessError(AbortCode.LENGTH_TOO_HIGH, t.entry.index, t.entry.subindex)
        last = bool(byte0 & sdo.NO_MORE_SEGMENTS)
        if last:
            self._transfer = None
            if t.expected_size is not None and len(t.buffer) != t.expected_size:
                raise ObjectAccessError(AbortCode.LENGTH_TOO_LOW, t.entry.index, t.entry.subindex)
            self._write(t.entry, bytes(t.buffer))
        else:
            t.toggle ^= 1
            t.deadline = now + self.timeout_s
        self._send(sdo.download_segment_response(toggle))

    def _abort(self, index: int, subindex: int, code: int) -> None:
        self.aborts_sent += 1
        self._send(sdo.abort_frame(index, subindex, int(code)))
