"""What an emulated drive counts about the traffic it got, for the end report."""

from __future__ import annotations

from dataclasses import asdict, dataclass, field


@dataclass
class TrafficCounters:
    """Frames a node received, and the bad ones per kind. Bad traffic is counted, never fatal."""

    sdo_requests: int = 0
    sdo_malformed: int = 0  # wrong length, unknown command specifier, segment without transfer
    sdo_aborts_sent: int = 0
    rpdo_received: int = 0
    rpdo_wrong_length: int = 0
    pdo_not_operational: int = 0  # a PDO before NMT start (or after stop)
    nmt_wrong_length: int = 0
    sync_wrong_length: int = 0
    rtr: int = 0
    ignored_in_stopped: int = 0
    # Cyclic facts, not bad traffic: a late or silent master.
    rpdo_held: int = 0  # SYNCs in operation enabled without a new RPDO: the previous command stayed
    rpdo_overwritten: int = 0  # synchronous RPDOs replaced by a newer one before a SYNC applied them

    def object_value(self, subindex: int) -> int:
        """The counter 0x2F01:``subindex`` reports (1..7)."""
        return {1: self.sdo_malformed, 2: self.sdo_aborts_sent, 3: self.rpdo_wrong_length,
                4: self.pdo_not_operational, 5: self.nmt_wrong_length + self.sync_wrong_length,
                6: self.rtr, 7: self.ignored_in_stopped}[subindex]

    def bad_total(self) -> int:
        return (self.sdo_malformed + self.rpdo_wrong_length + self.pdo_not_operational
                + self.nmt_wrong_length + self.sync_wrong_length + self.rtr + self.ignored_in_stopped)


@dataclass
class FaultRecord:
    time_s: float
    emcy_code: int
    text: str


@dataclass
class NodeReport:
    node_id: int
    nmt_state: str
    cia402_state: str
    statusword: int
    mode_display: int
    syncs: int
    tpdos_sent: int
    emcy_sent: int
    boots: int
    faults: list[FaultRecord] = field(default_factory=list)
    traffic: TrafficCounters = field(default_factory=TrafficCounters)

    def to_dict(self) -> dict:
        return asdict(self)
