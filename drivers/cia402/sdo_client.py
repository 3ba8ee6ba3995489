"""A lean SDO client (CiA 301, clause 7.2.4): expedited and segmented transfers, typed from the EDS.

One transfer at a time, driven by the caller: a request goes out, the master's one receive
pump (:class:`~drivers.cia402.dispatch.Dispatcher`) runs until the server's response comes
back, handling every other frame on the way. :meth:`SdoClient.read` and
:meth:`SdoClient.write` encode and decode with the object's data type from the drive's
dictionary; :meth:`SdoClient.upload` and :meth:`SdoClient.download` move raw bytes.
"""

from __future__ import annotations

from typing import Callable

from drivers.cia402 import cob, sdo
from drivers.cia402.abort import AbortCode
from drivers.cia402.dispatch import Dispatcher
from drivers.cia402.errors import SdoAbort, SdoTimeout
from drivers.cia402.od import DriveDictionary, ObjectAccessError, ObjectEntry, Value


class SdoClient:
    """SDO client of the nodes in ``od`` (node id -> its dictionary); a node not in it is
    addressed with the dictionary of ``default_od``'s EDS."""

    def __init__(self, dispatcher: Dispatcher, od: dict[int, DriveDictionary], default_od: DriveDictionary, *,
                 timeout_s: float, clock: Callable[[], float]):
        self._dispatcher = dispatcher
        self.od = od
        self._default_source = default_od.source
        self.timeout_s = timeout_s
        self.clock = clock

    def _exchange(self, node: int, request: bytes, index: int, subindex: int) -> bytes:
        dispatcher = self._dispatcher
        dispatcher.send(cob.sdo_request(node), request)
        deadline = self.clock() + self.timeout_s
        while True:
            data = dispatcher.wait_for(cob.sdo_response(node), deadline)
            if data is None:
                dispatcher.send(cob.sdo_request(node),
                                sdo.abort_frame(index, subindex, AbortCode.SDO_PROTOCOL_TIMED_OUT))
                raise SdoTimeout(node, index, subindex, self.timeout_s)
            if len(data) != sdo.FRAME_LENGTH:
                dispatcher.counters.wrong_length += 1
                continue
            if sdo.command_of(data[0]) == sdo.ServerCommand.ABORT:
                a_index, a_sub = sdo.multiplexer(data)
                raise SdoAbort(node, a_index, a_sub, sdo.abort_code_of(data))
            return data

    def _abort(self, node: int, index: int, subindex: int, code: int) -> None:
        self._dispatcher.send(cob.sdo_request(node), sdo.abort_frame(index, subindex, int(code)))
        raise SdoAbort(node, index, subindex, int(code), by_client=True)

    def upload(self, node: int, index: int, subindex: int = 0) -> bytes:
        """Raw SDO upload (expedited or segmented)."""
        data = self._exchange(node, sdo.initiate_upload(index, subindex), index, subindex)
        if sdo.command_of(data[0]) != sdo.ServerCommand.INITIATE_UPLOAD or sdo.multiplexer(data) != (index, subindex):
            self._abort(node, index, subindex, AbortCode.COMMAND_SPECIFIER_INVALID)
        flags = data[0]
        if flags & sdo.EXPEDITED:
            size = 4 - ((flags >> 2) & 3) if flags & sdo.SIZE_INDICATED else 4
            return bytes(data[4:4 + size])
        size = int.from_bytes(data[4:8], "little") if flags & sdo.SIZE_INDICATED else None
        out = bytearray()
        toggle = 0
        while True:
            seg = self._exchange(node, sdo.upload_segment_request(toggle), index, subindex)
            if sdo.command_of(seg[0]) != sdo.ServerCommand.UPLOAD_SEGMENT:
                self._abort(node, index, subindex, AbortCode.COMMAND_SPECIFIER_INVALID)
            if (1 if seg[0] & sdo.TOGGLE else 0) != toggle:
                self._abort(node, index, subindex, AbortCode.TOGGLE_BIT_NOT_ALTERNATED)
            n = (seg[0] >> 1) & 7
            out += seg[1:8 - n]
            if seg[0] & sdo.NO_MORE_SEGMENTS:
                break
            toggle ^= 1
        if size is not None and len(out) != size:
            raise SdoAbort(node, index, subindex, AbortCode.LENGTH_MISMATCH, by_client=True)
        return bytes(out)

    def download(self, node: int, index: int, subindex: int, payload: bytes) -> None:
        """Raw SDO download (expedited up to 4 bytes, segmented above)."""
        if 0 < len(payload) <= 4:
            data = self._exchange(node, sdo.initiate_download_expedited(index, subindex, payload),
                                  index, subindex)
            if sdo.command_of(data[0]) != sdo.ServerCommand.INITIATE_DOWNLOAD:
                self._abort(node, index, subindex, AbortCode.COMMAND_SPECIFIER_INVALID)
            return
        data = self._exchange(node, sdo.initiate_download_segmented(index, subindex, len(payload)),
                              index, subindex)
        if sdo.command_of(data[0]) != sdo.ServerCommand.INITIATE_DOWNLOAD:
            self._abort(node, index, subindex, AbortCode.COMMAND_SPECIFIER_INVALID)
        toggle = 0
        for start in range(0, max(len(payload), 1), 7):
            chunk = payload[start:start + 7]
            last = start + 7 >= len(payload)
            seg = self._exchange(node, sdo.download_segment(toggle, chunk, last), index, subindex)
            if sdo.command_of(seg[0]) != sdo.ServerCommand.DOWNLOAD_SEGMENT:
                self._abort(node, index, subindex, AbortCode.COMMAND_SPECIFIER_INVALID)
            if (1 if seg[0] & sdo.TOGGLE else 0) != toggle:
                self._abort(node, index, subindex, AbortCode.TOGGLE_BIT_NOT_ALTERNATED)
            toggle ^= 1

    def read(self, node: int, index: int, subindex: int = 0) -> Value:
        """Upload an object and decode it with its EDS data type."""
        entry = self.entry(node, index, subindex)
        raw = self.upload(node, index, subindex)
        try:
            return entry.decode(raw)
        except ObjectAccessError as exc:
            raise SdoAbort(node, index, subindex, exc.code, by_client=True) from exc

    def write(self, node: int, index: int, subindex: int, value: Value) -> None:
        """Encode ``value`` with the object's EDS data type and download it."""
        entry = self.entry(node, index, subindex)
        try:
            payload = entry.encode(value)
        except ObjectAccessError as exc:
            raise SdoAbort(node, index, subindex, exc.code, by_client=True) from exc
        self.download(node, index, subindex, payload)

    def entry(self, node: int, index: int, subindex: int) -> ObjectEntry:
        """The object's description in the node's dictionary (an :class:`SdoAbort` if it has none)."""
        od = self.od.get(node) or DriveDictionary.from_eds(self._default_source, node)
        try:
            return od.entry(index, subindex)
        except ObjectAccessError as exc:
            raise SdoAbort(node, index, subindex, exc.code, "not in the drive's EDS: " + str(exc),
                           by_client=True) from exc
