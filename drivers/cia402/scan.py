"""What is on the bus: the nodes that answer, who they are, and how they are set up.

Read-only: ``scan_nodes`` sends no NMT command and writes nothing. It compares each
node's objects with what the master configures (:meth:`DriveSetup.expectations`), so a
user sees before a run whether the drives are the expected ones and what ``configure``
will change.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field

from drivers.cia402 import cob
from drivers.cia402.abort import AbortCode
from drivers.cia402.errors import SdoAbort
from drivers.cia402.master import Cia402Master
from drivers.cia402.objects import DEVICE_NAME, DEVICE_TYPE, IDENTITY, MODE, MODE_DISPLAY, STATUSWORD
from drivers.cia402.statemachine import state_name as cia402_state_name


@dataclass
class PdoScan:
    name: str
    cob_id: int
    valid: bool
    transmission_type: int
    mapping: list[str]


@dataclass
class NodeScan:
    node_id: int
    answered: bool
    heard: str | None = None
    nmt_state: str | None = None
    device_type: int | None = None
    vendor_id: int | None = None
    product_code: int | None = None
    revision: int | None = None
    serial: int | None = None
    device_name: str | None = None
    statusword: int | None = None
    cia402_state: str | None = None
    mode: int | None = None
    mode_display: int | None = None
    pdos: list[PdoScan] = field(default_factory=list)
    #: every object that differs from what the driver sets
    mismatches: list[str] = field(default_factory=list)
    #: of those, what configuration cannot change (the device type): the drive is not usable as is
    incompatible: list[str] = field(default_factory=list)
    errors: list[str] = field(default_factory=list)

    @property
    def matches(self) -> bool:
        return self.answered and not self.mismatches and not self.errors

    @property
    def ready(self) -> bool:
        """Answers, and configuration makes it what the driver needs (a drive in its power-up
        state, mode of operation 0, is ready: ``edcal run`` configures it)."""
        return self.answered and not self.incompatible and not self.errors

    @property
    def power_up(self) -> bool:
        """Mode of operation 0 (none), as a drive powers up: not configured yet."""
        return self.answered and self.mode == 0

    def to_dict(self) -> dict:
        d = asdict(self)
        d["matches"] = self.matches
        d["ready"] = self.ready
        d["power_up"] = self.power_up
        return d


def scan_nodes(master: Cia402Master, timeout_s: float = 1.0) -> list[NodeScan]:
    found = master.discover(timeout_s, require_all=False)
    out = []
    for nid in master.node_ids:
        info = found.get(nid)
        scan = NodeScan(nid, info is not None)
        out.append(scan)
        if info is None:
            scan.errors.append("no heartbeat and no SDO answer")
            continue
        scan.heard, scan.nmt_state = info.heard, info.nmt_state

        def read(index: int, sub: int = 0):
            try:
                return master.sdo_read(nid, index, sub)
            except SdoAbort as exc:
                scan.errors.append(str(exc))
                return None

        scan.device_type = read(*DEVICE_TYPE)
        scan.vendor_id, scan.product_code, scan.revision, scan.serial = (read(IDENTITY, s) for s in (1, 2, 3, 4))
        scan.device_name = read(*DEVICE_NAME)
        scan.statusword = read(*STATUSWORD)
        scan.cia402_state = cia402_state_name(scan.statusword) if scan.statusword is not None else None
        scan.mode, scan.mode_display = read(*MODE), read(*MODE_DISPLAY)
        od = master.od[nid]
        for transmit, comm, mapping in ((False, 0x1400, 0x1600), (True, 0x1800, 0x1A00)):
            for n in range(512):
                if not od.has_index(comm + n):
                    continue
                raw, tt, count = read(comm + n, 1), read(comm + n, 2), read(mapping + n, 0)
                if raw is None or tt is None or count is None:
                    continue
                entries = []
                for k in range(1, int(count) + 1):
                    v = read(mapping + n, k)
                    if v is not None:
                        entries.append(f"0x{v >> 16:04X}:{(v >> 8) & 0xFF:02X}/{v & 0xFF}")
                scan.pdos.append(PdoScan(f"{'TPDO' if transmit else 'RPDO'}{n + 1}", raw & cob.COB_ID_MASK_11,
                                         not raw & cob.COB_INVALID, int(tt), entries))
        # The objects the setup maps must exist on the drive, or configuration fails: another
        # drive profile is needed (a standard drive has no manufacturer torque object).
        setup = master.setup
        for key in sorted({k for pdo in (*setup.rpdos.values(), *setup.tpdos.values()) for k in pdo.mapping}):
            try:
                master.sdo_read(nid, *key)
            except SdoAbort as exc:
                if exc.code in (AbortCode.OBJECT_DOES_NOT_EXIST, AbortCode.SUBINDEX_DOES_NOT_EXIST):
                    scan.mismatches.append(f"0x{key[0]:04X}:{key[1]:02X} mapped by the drive profile: the drive lacks it")
                    scan.incompatible.append(scan.mismatches[-1] + " (choose the drive's profile: --drive-profile)")
                elif exc.code != AbortCode.READ_OF_WRITE_ONLY:
                    scan.errors.append(str(exc))
        for e in master.setup.expectations(od, nid):
            got = read(e.index, e.subindex)
            if got is not None and int(got) != e.value:
                if e.configured:
                    scan.mismatches.append(
                        f"0x{e.index:04X}:{e.subindex:02X} {e.purpose}: is 0x{int(got):X}, driver sets 0x{e.value:X}")
                else:
                    text = f"0x{e.index:04X}:{e.subindex:02X} {e.purpose}: is 0x{int(got):X}, driver needs 0x{e.value:X}"
                    scan.mismatches.append(text)
                    scan.incompatible.append(text)
        del read
    return out
