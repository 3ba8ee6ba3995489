"""The drive's object dictionary as data, loaded from the EDS (CiA 306).

The EDS file ``drivers/data/edcal_drive.eds`` is the single source of truth: this
module turns it (parsed by :func:`canopen.import_od`) into flat, immutable
:class:`ObjectEntry` records keyed by (index, sub-index). Protocol code on both sides
reads data type, access, default and limits from here and never spells them itself.
"""

from __future__ import annotations

import struct
from dataclasses import dataclass
from functools import lru_cache
from importlib import resources
from pathlib import Path
from typing import Iterable, Iterator

import canopen
from canopen import objectdictionary as cod

from drivers.cia402.abort import AbortCode, abort_meaning

# CiA 301 basic data types (table 44).
BOOLEAN = 0x01
INTEGER8 = 0x02
INTEGER16 = 0x03
INTEGER32 = 0x04
UNSIGNED8 = 0x05
UNSIGNED16 = 0x06
UNSIGNED32 = 0x07
REAL32 = 0x08
VISIBLE_STRING = 0x09
OCTET_STRING = 0x0A
UNICODE_STRING = 0x0B
DOMAIN = 0x0F
REAL64 = 0x11
INTEGER64 = 0x15
UNSIGNED64 = 0x1B

#: struct format of each fixed-size type (little endian, CiA 301 clause 7.1.2).
FIXED_FORMATS: dict[int, str] = {
    BOOLEAN: "<?", INTEGER8: "<b", INTEGER16: "<h", INTEGER32: "<i", INTEGER64: "<q",
    UNSIGNED8: "<B", UNSIGNED16: "<H", UNSIGNED32: "<I", UNSIGNED64: "<Q",
    REAL32: "<f", REAL64: "<d",
}
SIGNED = {INTEGER8, INTEGER16, INTEGER32, INTEGER64}
UNSIGNED = {BOOLEAN, UNSIGNED8, UNSIGNED16, UNSIGNED32, UNSIGNED64}
INTEGERS = SIGNED | UNSIGNED
VARIABLE = {VISIBLE_STRING, OCTET_STRING, UNICODE_STRING, DOMAIN}

TYPE_NAMES = {
    BOOLEAN: "BOOLEAN", INTEGER8: "INTEGER8", INTEGER16: "INTEGER16", INTEGER32: "INTEGER32",
    INTEGER64: "INTEGER64", UNSIGNED8: "UNSIGNED8", UNSIGNED16: "UNSIGNED16",
    UNSIGNED32: "UNSIGNED32", UNSIGNED64: "UNSIGNED64", REAL32: "REAL32", REAL64: "REAL64",
    VISIBLE_STRING: "VISIBLE_STRING", OCTET_STRING: "OCTET_STRING",
    UNICODE_STRING: "UNICODE_STRING", DOMAIN: "DOMAIN",
}

Value = int | float | bytes | str


def default_eds_path() -> Path:
    """The shipped EDS of the emulated drive."""
    return Path(str(resources.files("drivers") / "data" / "edcal_drive.eds"))


class ObjectAccessError(Exception):
    """An access the object dictionary refuses; ``code`` is the CiA 301 abort code."""

    def __init__(self, code: int, index: int, subindex: int, detail: str = ""):
        self.code = int(code)
        self.index = index
        self.subindex = subindex
        super().__init__(
            f"0x{index:04X}:{subindex:02X}: {abort_meaning(code)}" + (f" ({detail})" if detail else ""))


@dataclass(frozen=True)
class ObjectEntry:
    """One sub-object: what an SDO or PDO needs to know about it."""

    index: int
    subindex: int
    name: str
    data_type: int
    access: str  # ro, wo, rw, rwr, rww, const
    default: Value
    low: int | None
    high: int | None
    pdo_mappable: bool

    @property
    def readable(self) -> bool:
        return self.access != "wo"

    @property
    def writable(self) -> bool:
        return self.access in ("wo", "rw", "rwr", "rww")

    @property
    def size(self) -> int | None:
        """Size in bytes of a fixed-size type, None for strings and domains."""
        fmt = FIXED_FORMATS.get(self.data_type)
        return struct.calcsize(fmt) if fmt else None

    @property
    def bit_length(self) -> int:
        size = self.size
        if size is None:
            raise ValueError(f"0x{self.index:04X}:{self.subindex:02X} has no fixed length")
        return 8 * size

    @property
    def type_name(self) -> str:
        return TYPE_NAMES.get(self.data_type, f"0x{self.data_type:04X}")

    def natural_range(self) -> tuple[int, int] | None:
        size = self.size
        if self.data_type not in INTEGERS or size is None:
            return None
        if self.data_type == BOOLEAN:
            return 0, 1
        if self.data_type in SIGNED:
            return -(1 << (8 * size - 1)), (1 << (8 * size - 1)) - 1
        return 0, (1 << (8 * size)) - 1

    def encode(self, value: Value) -> bytes:
        """Wire bytes of ``value`` (no range check; see :meth:`check_range`)."""
        if self.data_type in FIXED_FORMATS:
            if self.data_type in INTEGERS:
                lo, hi = self.natural_range()  # type: ignore[misc]
                if not lo <= int(value) <= hi:
                    raise ObjectAccessError(AbortCode.INVALID_VALUE, self.index, self.subindex,
                                            f"{value} does not fit {self.type_name}")
                return struct.pack(FIXED_FORMATS[self.data_type], int(value))
            return struct.pack(FIXED_FORMATS[self.data_type], float(value))
        if isinstance(value, str):
            return value.encode("utf-16-le" if self.data_type == UNICODE_STRING else "latin-1")
        return bytes(value)

    def decode(self, data: bytes | bytearray) -> Value:
        """Value of wire bytes; raises ObjectAccessError on a length mismatch."""
        size = self.size
        if size is not None:
            if len(data) > size:
                raise ObjectAccessError(AbortCode.LENGTH_TOO_HIGH, self.index, self.subindex,
                                        f"{len(data)} bytes for {self.type_name}")
            if len(data) < size:
                raise ObjectAccessError(AbortCode.LENGTH_TOO_LOW, self.index, self.subindex,
                                        f"{len(data)} bytes for {self.type_name}")
            return struct.unpack(FIXED_FORMATS[self.data_type], bytes(data))[0]
        if self.data_type == VISIBLE_STRING:
            return bytes(data).decode("latin-1")
        if self.data_type == UNICODE_STRING:
            return bytes(data).decode("utf-16-le")
        return bytes(data)

    def check_range(self, value: Value) -> None:
        """Raise the CiA 301 abort for a value outside LowLimit..HighLimit of the EDS."""
        if self.data_type not in INTEGERS:
            return
        if self.high is not None and int(value) > self.high:
            raise ObjectAccessError(AbortCode.VALUE_TOO_HIGH, self.index, self.subindex,
                                    f"{value} > {self.high}")
        if self.low is not None and int(value) < self.low:
            raise ObjectAccessError(AbortCode.VALUE_TOO_LOW, self.index, self.subindex,
                                    f"{value} < {self.low}")

    def mapping_value(self) -> int:
        """The PDO mapping entry (index << 16 | subindex << 8 | bit length) of this object."""
        return self.index << 16 | self.subindex << 8 | self.bit_length


class DriveDictionary:
    """The object dictionary of one node: (index, sub-index) -> :class:`ObjectEntry`.

    A simple variable has sub-index 0. A record or array keeps its sub-index 0
    ("highest sub-index" / "number of entries") as a normal entry.
    """

    def __init__(self, entries: dict[tuple[int, int], ObjectEntry], node_id: int | None,
                 source: str, device_info: dict[str, object]):
        self._entries = entries
        self._indices = {index for index, _ in entries}
        self.node_id = node_id
        self.source = source
        self.device_info = device_info

    @classmethod
    def from_eds(cls, path: str | Path | None = None, node_id: int | None = None) -> "DriveDictionary":
        return _load(str(path or default_eds_path()), node_id)

    def entry(self, index: int, subindex: int = 0) -> ObjectEntry:
        """The entry, or ObjectAccessError with the abort code for a missing object/sub-index."""
        e = self._entries.get((index, subindex))
        if e is not None:
            return e
        if index in self._indices:
            raise ObjectAccessError(AbortCode.SUBINDEX_DOES_NOT_EXIST, index, subindex)
        raise ObjectAccessError(AbortCode.OBJECT_DOES_NOT_EXIST, index, subindex)

    def get(self, index: int, subindex: int = 0) -> ObjectEntry | None:
        return self._entries.get((index, subindex))

    def has_index(self, index: int) -> bool:
        return index in self._indices

    def __iter__(self) -> Iterator[ObjectEntry]:
        return iter(self._entries.values())

    def __len__(self) -> int:
        return len(self._entries)

    def subindices(self, index: int) -> list[int]:
        return sorted(s for i, s in self._entries if i == index)

    def defaults(self) -> dict[tuple[int, int], Value]:
        return {key: e.default for key, e in self._entries.items()}

    def mapping_value(self, index: int, subindex: int = 0) -> int:
        return self.entry(index, subindex).mapping_value()

    def pdo_codec(self, mapping: Iterable[tuple[int, int]]) -> struct.Struct:
        """The frame layout of a PDO that maps these objects, in order (little endian,
        each object with its EDS data type)."""
        return struct.Struct("<" + "".join(FIXED_FORMATS[self.entry(*key).data_type][1:] for key in mapping))


@lru_cache(maxsize=64)
def _load(path: str, node_id: int | None) -> DriveDictionary:
    od = canopen.import_od(path, node_id)
    entries: dict[tuple[int, int], ObjectEntry] = {}

    def add(var: "cod.ODVariable", subindex: int) -> None:
        default = var.default
        if default is None:
            if var.data_type in VARIABLE:
                default = "" if var.data_type in (VISIBLE_STRING, UNICODE_STRING) else b""
            else:
                default = 0
        entries[(var.index, subindex)] = ObjectEntry(
            index=var.index, subindex=subindex, name=var.name, data_type=var.data_type,
            access=var.access_type, default=default, low=var.min, high=var.max,
            pdo_mappable=bool(var.pdo_mappable))

    for obj in od.values():
        if isinstance(obj, cod.ODVariable):
            add(obj, 0)
        else:
            for sub, var in obj.subindices.items():
                add(var, sub)
    info = od.device_information
    device_info = {
        "vendor_name": info.vendor_name, "vendor_number": info.vendor_number,
        "product_name": info.product_name, "product_number": info.product_number,
        "revision_number": info.revision_number,
    }
    return DriveDictionary(entries, node_id, path, device_info)
