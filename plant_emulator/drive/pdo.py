"""PDO channels of one emulated drive (CiA 301, clauses 7.2.2 and 7.5.2.35-38).

A channel's behaviour is derived from its communication parameter (0x1400+n / 0x1800+n)
and mapping parameter (0x1600+n / 0x1A00+n) objects every time one of them is written;
the cyclic path then only uses what :meth:`PdoChannel.refresh` compiled: the
:class:`struct.Struct` of the mapping and a getter of the mapped values.
Mapping validation (what may be mapped, in which state) lives here too, so the SDO path
and the channel agree on it.
"""

from __future__ import annotations

import struct
from dataclasses import dataclass, field
from operator import itemgetter
from typing import Callable

from drivers.cia402 import cob
from drivers.cia402.abort import AbortCode
from drivers.cia402.od import FIXED_FORMATS, DriveDictionary, ObjectAccessError, ObjectEntry

RPDO_COMM, RPDO_MAP = 0x1400, 0x1600
TPDO_COMM, TPDO_MAP = 0x1800, 0x1A00
MAX_PDO_BITS = 64
#: Transmission types this drive supports: synchronous 0..240, event-driven 254/255.
#: 252/253 (RTR only) are refused, 241..251 are reserved.
SUPPORTED_TRANSMISSION_TYPES = frozenset(range(0, 241)) | {254, 255}

ValueOf = Callable[[int, int], object]


def is_pdo_comm(index: int) -> bool:
    return RPDO_COMM <= index < RPDO_COMM + 0x200 or TPDO_COMM <= index < TPDO_COMM + 0x200


@dataclass
class PdoChannel:
    """One RPDO or TPDO: its current parameters and its run-time state."""

    number: int  # 1-based
    transmit: bool
    comm_index: int
    map_index: int
    cob_id: int = 0
    valid: bool = False
    transmission_type: int = 255
    inhibit_time_s: float = 0.0
    event_timer_s: float = 0.0
    entries: tuple[ObjectEntry, ...] = ()
    codec: struct.Struct = field(default_factory=lambda: struct.Struct("<"))
    size: int = 0  # bytes of the mapped data (codec.size)
    #: (index, sub-index) of each mapped object, and a getter that takes them, as a tuple,
    #: from a dict of values (compiled on refresh, not per frame).
    keys: tuple[tuple[int, int], ...] = ()
    getter: Callable[[dict], tuple] = field(default=lambda values: (), repr=False)
    #: What receiving each mapped object does (RPDO), compiled by the node that owns the
    #: channel whenever a PDO changes: ``(kind, key, entry, low, high)`` per entry.
    plan: tuple = ()
    slow_plan: tuple = ()  # the entry-by-entry plan, also when ``plan`` is a fast-path marker
    torque_range: tuple[int, int] = (0, 0)  # fast path: saturation of the torque entry
    #: The mapping holds objects whose value the node derives on demand (TPDO).
    derived: bool = False
    #: Synchronous TPDO mapping nothing but position and velocity actual: for each entry, 0
    #: (position) or 1 (velocity), so it can be packed from the encoder sample alone (None: not).
    sample_order: tuple[int, ...] | None = None
    # run time
    sync_counter: int = 0
    #: The data last sent, for the channels that compare with it (event-driven, acyclic synchronous).
    last_data: bytes | None = None
    last_tx_s: float = float("-inf")
    event_pending: bool = False
    received: bytes | None = None  # RPDO data waiting for the next SYNC

    @property
    def name(self) -> str:
        return f"{'TPDO' if self.transmit else 'RPDO'}{self.number}"

    @property
    def synchronous(self) -> bool:
        return self.transmission_type <= 240

    @property
    def length(self) -> int:
        return self.codec.size

    def refresh(self, od: DriveDictionary, value_of: ValueOf) -> None:
        """Re-derive the channel from its communication and mapping objects."""
        raw_cob = int(value_of(self.comm_index, 1))
        self.valid = not raw_cob & cob.COB_INVALID
        self.cob_id = raw_cob & cob.COB_ID_MASK_11
        self.transmission_type = int(value_of(self.comm_index, 2))
        e = od.get(self.comm_index, 3)
        self.inhibit_time_s = int(value_of(self.comm_index, 3)) * 100e-6 if e else 0.0
        e = od.get(self.comm_index, 5)
        self.event_timer_s = int(value_of(self.comm_index, 5)) * 1e-3 if e else 0.0
        count = int(value_of(self.map_index, 0))
        entries = []
        for sub in range(1, count + 1):
            mapped = int(value_of(self.map_index, sub))
            entries.append(od.entry(mapped >> 16, (mapped >> 8) & 0xFF))
        self.entries = tuple(entries)
        self.codec = struct.Struct("<" + "".join(FIXED_FORMATS[x.data_type][1:] for x in entries))
        self.size = self.codec.size
        self.keys = tuple((x.index, x.subindex) for x in entries)
        self.getter = tuple_getter(self.keys)
        self.sync_counter = 0
        self.last_data = None
        self.received = None
        self.event_pending = False


def tuple_getter(keys: tuple) -> Callable[[dict], tuple]:
    """``values -> tuple(values[k] for k in keys)`` in one C call (itemgetter), for any length."""
    if not keys:
        return lambda values: ()
    if len(keys) == 1:
        one = itemgetter(keys[0])
        return lambda values: (one(values),)
    return itemgetter(*keys)


def discover_channels(od: DriveDictionary) -> list[PdoChannel]:
    """Every PDO channel the EDS defines (communication and mapping object both present)."""
    channels = []
    for transmit, comm, mapping in ((False, RPDO_COMM, RPDO_MAP), (True, TPDO_COMM, TPDO_MAP)):
        for n in range(512):
            if od.has_index(comm + n) and od.has_index(mapping + n):
                channels.append(PdoChannel(n + 1, transmit, comm + n, mapping + n))
    return channels


def check_mapping_entry(od: DriveDictionary, channel: PdoChannel, value: int) -> ObjectEntry | None:
    """The object a mapping entry refers to, or the abort the CiA 301 procedure calls for."""
    if value == 0:
        return None
    index, subindex, bits = value >> 16, (value >> 8) & 0xFF, value & 0xFF
    entry = od.entry(index, subindex)  # 0x06020000 / 0x06090011
    if not entry.pdo_mappable:
        raise ObjectAccessError(AbortCode.OBJECT_CANNOT_BE_MAPPED, channel.map_index, 0,
                                f"0x{index:04X}:{subindex:02X} is not PDO-mappable")
    if channel.transmit and not entry.readable or not channel.transmit and not entry.writable:
        raise ObjectAccessError(AbortCode.OBJECT_CANNOT_BE_MAPPED, channel.map_index, 0,
                                f"0x{index:04X}:{subindex:02X} has access '{entry.access}', "
                                f"not usable in a {'T' if channel.transmit else 'R'}PDO")
    if entry.size is None or bits != entry.bit_length:
        raise ObjectAccessError(AbortCode.GENERAL_PARAMETER_INCOMPATIBILITY, channel.map_index, 0,
                                f"0x{index:04X}:{subindex:02X} is {entry.type_name}, mapped with {bits} bits")
    return entry


def check_mapping_write(od: DriveDictionary, channel: PdoChannel, subindex: int, value: int,
                        value_of: ValueOf) -> None:
    """Refuse a mapping-parameter write the CiA 301 procedure does not allow.

    The procedure: invalidate the PDO (COB-ID bit 31), set sub-index 0 to 0, write the
    entries, write the number of entries, re-validate the PDO.
    """
    if channel.valid:
        raise ObjectAccessError(AbortCode.CANNOT_STORE_DEVICE_STATE, channel.map_index, subindex,
                                f"{channel.name} is valid: set bit 31 of 0x{channel.comm_index:04X}:01 first")
    if subindex == 0:
        bits = 0
        for sub in range(1, value + 1):
            mapped = int(value_of(channel.map_index, sub))
            if mapped == 0:
                raise ObjectAccessError(AbortCode.GENERAL_PARAMETER_INCOMPATIBILITY, channel.map_index, 0,
                                        f"mapping entry {sub} is empty")
            entry = check_mapping_entry(od, channel, mapped)
            bits += entry.bit_length  # type: ignore[union-attr]
        if bits > MAX_PDO_BITS:
            raise ObjectAccessError(AbortCode.PDO_LENGTH_EXCEEDED, channel.map_index, 0,
                                    f"{bits} bits > {MAX_PDO_BITS}")
        return
    if int(value_of(channel.map_index, 0)) != 0:
        raise ObjectAccessError(AbortCode.CANNOT_STORE_DEVICE_STATE, channel.map_index, subindex,
                                f"set 0x{channel.map_index:04X}:00 to 0 before changing entries")
    check_mapping_entry(od, channel, value)


def check_comm_write(channel: PdoChannel, subindex: int, value: int) -> None:
    """Refuse a communication-parameter value this drive cannot honour."""
    if subindex == 1:
        if value & cob.COB_EXTENDED or value & 0x1FFF_F800:
            raise ObjectAccessError(AbortCode.INVALID_VALUE, channel.comm_index, 1,
                                    "only 11-bit identifiers are supported")
        new_valid = not value & cob.COB_INVALID
        if channel.transmit and not value & cob.COB_NO_RTR:
            raise ObjectAccessError(AbortCode.INVALID_VALUE, channel.comm_index, 1,
                                    "remote request (RTR) of a TPDO is not supported: set bit 30")
        if channel.valid and new_valid and (value & cob.COB_ID_MASK_11) != channel.cob_id:
            raise ObjectAccessError(AbortCode.INVALID_VALUE, channel.comm_index, 1,
                                    "change the COB-ID of a valid PDO only after invalidating it")
    elif subindex == 2:
        if value not in SUPPORTED_TRANSMISSION_TYPES:
            raise ObjectAccessError(AbortCode.INVALID_VALUE, channel.comm_index, 2,
                                    f"transmission type {value} not supported (0..240, 254, 255)")
