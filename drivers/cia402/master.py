"""The CANopen master for the four CiA 402 drives (the "driver").

The same code drives the emulated drives and real ones: it only uses CiA 301 services
(NMT, SDO, SYNC, PDO, EMCY, heartbeat) and the CiA 402 state machine, with object
types and PDO layouts read from the drive's EDS.

Bus ownership is explicit and single-threaded: the master is the only reader of its
python-can bus. There is no Notifier and no ``canopen`` network object; the slow
services (SDO, NMT, heartbeat consumer) share the one receive pump the cyclic path
uses, so nothing else ever takes a frame off the bus.

Lifecycle (ros2_control style)::

    m = Cia402Master(bus)
    m.discover()        # boot-up / heartbeat, SDO probe for silent nodes
    m.configure()       # SDO: mode 10, PDO mapping, cycle period, heartbeat, watchdogs
    m.start()           # NMT start, wait for OPERATIONAL in the heartbeats
    m.enable()          # shutdown -> switch on -> enable operation, through RPDO1/SYNC cycles
    while running:      # the cyclic exchange (DESIGN section 4, one period of delay)
        m.read()        # SYNC k, collect the 4 TPDO2 of SYNC k -> m.position_counts, ...
        m.write(tau)    # 4 RPDO1 (controlword + torque [micro N m]), applied at SYNC k+1
    m.disable(); m.stop(); m.close()

The cyclic path (``read``/``write``) uses preallocated numpy arrays, precompiled
``struct`` codecs and preallocated ``can.Message`` objects; per cycle it allocates only
what python-can's ``recv`` returns and the tuples ``struct.unpack_from`` makes.
"""

from __future__ import annotations

import struct
import time
from dataclasses import asdict, dataclass
from typing import Callable, Iterable

import can
import numpy as np

from drivers.cia402 import cob, sdo
from drivers.cia402.abort import AbortCode
from drivers.cia402.emcy import EmcyCode, emcy_meaning, parse_emcy
from drivers.cia402.errors import (
    BusError,
    ConfigurationMismatch,
    DriveError,
    DriveFault,
    FeedbackTimeout,
    HeartbeatLost,
    NmtStateChanged,
    SdoAbort,
    SdoTimeout,
)
from drivers.cia402.nmt import NmtCommand, NmtState, nmt_frame, state_name
from drivers.cia402.od import FIXED_FORMATS, DriveDictionary, ObjectAccessError, Value
from drivers.cia402.setup import DriveSetup
from drivers.cia402.statemachine import Command, State, Status, decode_state
from drivers.cia402.statemachine import state_name as cia402_state_name
from drivers.units import nm_to_micro_nm
from drivers.frame import NOT_CANOPEN, raw_to_message
from drivers.frame import PDO_FORMATS as FRAME_FORMATS

# Kinds of received identifiers in the routing table.
_UNKNOWN, _FEEDBACK, _STATUS, _EMCY, _HEARTBEAT, _SDO, _OWN = range(7)
#: Raw-frame flag bits that make a frame something other than a plain data frame (FD and BRS
#: do not: a CAN FD data frame is one).
_NOT_PLAIN = NOT_CANOPEN
#: The frame formats of the cyclic exchange, and their raw-frame flags.
PDO_FORMATS = FRAME_FORMATS


class NodesMissing(ConfigurationMismatch):
    """Some expected nodes neither sent a heartbeat nor answered an SDO."""


class StateTransitionTimeout(DriveError):
    """A drive did not reach the CiA 402 state the master commanded in time."""

    def __init__(self, node: int, wanted: str, statusword: int, timeout_s: float):
        self.node = node
        self.wanted = wanted
        self.statusword = statusword
        super().__init__(
            f"drive {node} did not reach {wanted} within {timeout_s * 1e3:.0f} ms: it reports "
            f"{cia402_state_name(statusword)} (statusword 0x{statusword:04X})")


@dataclass
class DiscoveredNode:
    node_id: int
    nmt_state: str | None  # from its heartbeat/boot-up, None if it only answered an SDO
    heard: str  # "boot-up", "heartbeat" or "sdo"


@dataclass
class MasterCounters:
    """Frames the master received that it did not expect; counted, never fatal."""

    unknown_id: int = 0
    wrong_length: int = 0
    error_frames: int = 0
    remote_frames: int = 0
    stale_feedback: int = 0  # a TPDO2 outside read(), or a second one within one SYNC
    sdo_unexpected: int = 0
    emcy_received: int = 0
    boot_ups: int = 0

    def to_dict(self) -> dict:
        return asdict(self)


@dataclass
class EmcyRecord:
    node_id: int
    code: int
    register: int
    time_s: float

    @property
    def text(self) -> str:
        return emcy_meaning(self.code)


class Cia402Master:
    """Master of ``node_ids`` (in joint order) on a python-can bus it owns."""

    def __init__(self, bus: can.BusABC, node_ids: Iterable[int] = (1, 2, 3, 4), *,
                 setup: DriveSetup | None = None, eds_path: str | None = None,
                 sdo_timeout_s: float = 0.5, feedback_timeout_s: float = 0.1,
                 heartbeat_timeout_factor: float = 3.0, clock: Callable[[], float] = time.monotonic,
                 pdo_format: str = "classic"):
        if pdo_format not in PDO_FORMATS:
            raise ValueError(f"pdo_format must be one of {', '.join(PDO_FORMATS)}, not {pdo_format!r}")
        self.bus = bus
        #: The frames of the cyclic exchange (SYNC, RPDOs): classic CAN, CAN FD, or CAN FD with
        #: bit-rate switching. Feedback is accepted in any of them; SDO and NMT stay classic
        #: (valid on every bus, and not on the cyclic path).
        self.pdo_format = pdo_format
        self._pdo_flags = PDO_FORMATS[pdo_format]
        self.node_ids = tuple(cob.check_node_id(n) for n in node_ids)
        self.setup = setup or DriveSetup()
        self.od = {n: DriveDictionary.from_eds(eds_path, n) for n in self.node_ids}
        self.sdo_timeout_s = sdo_timeout_s
        self.feedback_timeout_s = feedback_timeout_s
        self.heartbeat_timeout_s = heartbeat_timeout_factor * self.setup.heartbeat_ms * 1e-3
        self.clock = clock
        self.counters = MasterCounters()
        n = len(self.node_ids)
        self._index_of = {nid: i for i, nid in enumerate(self.node_ids)}
        # ------------------------------------------------------------- cyclic state
        self.position_counts = np.zeros(n, np.int64)
        self.velocity_counts_per_s = np.zeros(n, np.int64)
        self.statusword = np.zeros(n, np.int64)
        self.controlword = np.zeros(n, np.int64)
        self.torque_unm = np.zeros(n, np.int64)
        self.sync_count = 0
        self.last_heartbeat_s = np.full(n, -np.inf)
        self.nmt_state: list[int | None] = [None] * n
        self.last_emcy: list[EmcyRecord | None] = [None] * n
        self.emcy_log: list[EmcyRecord] = []
        self._expected_nmt: int | None = None
        self._enabled = False
        self._pending_error: DriveError | None = None
        self._heartbeat_watch = False
        self._oldest_heartbeat = -np.inf
        # ------------------------------------------------------------- codecs from the EDS
        od0 = self.od[self.node_ids[0]]
        fb = self.setup.tpdos[self.setup.feedback_tpdo].mapping
        self._feedback = struct.Struct("<" + "".join(
            FIXED_FORMATS[od0.entry(*k).data_type][1:] for k in fb))
        st = self.setup.tpdos[self.setup.status_tpdo].mapping
        self._status = struct.Struct("<" + FIXED_FORMATS[od0.entry(*st[0]).data_type][1:])
        cmd = self.setup.rpdos[self.setup.command_rpdo].mapping
        self._command = struct.Struct("<" + "".join(
            FIXED_FORMATS[od0.entry(*k).data_type][1:] for k in cmd))
        # The torque object is micro N m (0x2071 of the EDCAL drive) or, on a drive without
        # it, the standard 0x6071 in per mille of the rated torque 0x6076 [mN m]:
        # per mille = micro N m / rated mN m. The divisor is read from the drive at configure.
        self._torque_per_mille = cmd[1] == TARGET_TORQUE_PERMILLE
        self._rated_mnm = np.full(n, int(od0.entry(*RATED_TORQUE).default) if od0.get(*RATED_TORQUE) else 1,
                                  np.int64)
        torque_entry = od0.entry(*cmd[1])
        self._torque_range = torque_entry.natural_range()
        fd, brs = pdo_format != "classic", pdo_format == "fd-brs"
        self._sync_msg = can.Message(arbitration_id=cob.SYNC, data=b"", is_extended_id=False, is_fd=fd,
                                     bitrate_switch=brs)
        # A bus with a raw fast path (uvcan: recv_raw / send_raw / send_many) saves building
        # a can.Message per frame on the 10 kHz path; any other python-can bus uses the
        # standard calls. Frames that are not this cycle's feedback still go through
        # _dispatch as can.Message objects.
        self._raw = all(hasattr(bus, a) for a in ("recv_raw", "send_raw", "send_many"))
        self._deadline = 0.0
        self._rpdo_msgs = [
            can.Message(arbitration_id=cob.rpdo(self.setup.command_rpdo, nid),
                        data=bytes(self._command.size), is_extended_id=False, is_fd=fd, bitrate_switch=brs)
            for nid in self.node_ids]
        self._kind = [_UNKNOWN] * 0x800
        self._node = [0] * 0x800
        for i, nid in enumerate(self.node_ids):
            for cob_id, kind in ((cob.tpdo(self.setup.feedback_tpdo, nid), _FEEDBACK),
                                 (cob.tpdo(self.setup.status_tpdo, nid), _STATUS),
                                 (cob.emcy(nid), _EMCY), (cob.heartbeat(nid), _HEARTBEAT),
                                 (cob.sdo_response(nid), _SDO),
                                 (cob.rpdo(self.setup.command_rpdo, nid), _OWN),
                                 (cob.sdo_request(nid), _OWN)):
                self._kind[cob_id] = kind
                self._node[cob_id] = i
        self._kind[cob.SYNC] = _OWN
        self._kind[cob.NMT] = _OWN
        self._all_mask = (1 << n) - 1
        nm_to_micro_nm(0.0)  # compile/load the unit kernel now, not in the first cycle

    # ================================================================== bus primitives

    def _send(self, msg: can.Message) -> None:
        try:
            self.bus.send(msg)
        except can.CanError as exc:
            raise BusError(f"cannot send on the CAN bus: {exc}") from exc

    def _send_frame(self, cob_id: int, data: bytes) -> None:
        self._send(can.Message(arbitration_id=cob_id, data=data, is_extended_id=False))

    def _recv(self, timeout: float) -> can.Message | None:
        try:
            return self.bus.recv(timeout=timeout)
        except can.CanError as exc:
            raise BusError(f"cannot receive from the CAN bus: {exc}") from exc

    def _dispatch(self, msg: can.Message) -> int:
        """Handle a frame outside the feedback collection; returns its kind."""
        c = self.counters
        if msg.is_error_frame:
            c.error_frames += 1
            return _UNKNOWN
        if msg.is_remote_frame:
            c.remote_frames += 1
            return _UNKNOWN
        cob_id = msg.arbitration_id
        if msg.is_extended_id or cob_id >= 0x800:
            c.unknown_id += 1
            return _UNKNOWN
        kind = self._kind[cob_id]
        i = self._node[cob_id]
        data = msg.data
        if kind == _HEARTBEAT:
            if len(data) != 1:
                c.wrong_length += 1
                return kind
            self._on_heartbeat(i, data[0] & 0x7F)
        elif kind == _STATUS:
            if len(data) != self._status.size:
                c.wrong_length += 1
                return kind
            self._on_status(i, self._status.unpack_from(data)[0])
        elif kind == _EMCY:
            try:
                code, register, _ = parse_emcy(data)
            except ValueError:
                c.wrong_length += 1
                return kind
            c.emcy_received += 1
            rec = EmcyRecord(self.node_ids[i], code, register, self.clock())
            self.emcy_log.append(rec)
            self.last_emcy[i] = rec if code != EmcyCode.NO_ERROR else None
        elif kind == _FEEDBACK:
            c.stale_feedback += 1
        elif kind == _SDO:
            c.sdo_unexpected += 1
        elif kind == _UNKNOWN:
            c.unknown_id += 1
        return kind

    def _on_heartbeat(self, i: int, state: int) -> None:
        now = self.clock()
        self.last_heartbeat_s[i] = now
        self._oldest_heartbeat = float(self.last_heartbeat_s.min())
        previous = self.nmt_state[i]
        self.nmt_state[i] = state
        node = self.node_ids[i]
        if state == NmtState.INITIALISING:
            self.counters.boot_ups += 1
            if self._expected_nmt is not None and self._pending_error is None:
                self._pending_error = NmtStateChanged(node, "INITIALISING (boot-up: the node was reset)",
                                                      state_name(self._expected_nmt))
            self.nmt_state[i] = NmtState.PRE_OPERATIONAL
        elif (self._expected_nmt is not None and state != self._expected_nmt and previous is not None
              and self._pending_error is None):
            self._pending_error = NmtStateChanged(node, state_name(state), state_name(self._expected_nmt))

    def _on_status(self, i: int, statusword: int) -> None:
        previous = int(self.statusword[i])
        self.statusword[i] = statusword
        if self._pending_error is not None:
            return
        if statusword & Status.FAULT:
            if previous & Status.FAULT:
                return  # fault reaction active -> fault: the same fault, already reported
            rec = self.last_emcy[i]
            node = self.node_ids[i]
            if rec is not None:
                self._pending_error = DriveFault(node, rec.code, rec.register)
            else:
                self._pending_error = DriveFault(node, 0, 0, f"statusword 0x{statusword:04X} reports "
                                                 f"{cia402_state_name(statusword)} (no EMCY received)")
        elif self._enabled and decode_state(statusword) != State.OPERATION_ENABLED:
            self._pending_error = DriveFault(
                self.node_ids[i], 0, 0,
                f"left OPERATION ENABLED without a fault: now {cia402_state_name(statusword)}")

    def _raise_pending(self) -> None:
        err = self._pending_error
        if err is not None:
            self._pending_error = None
            if isinstance(err, DriveFault):
                self._enabled = False
            raise err

    def _wait_for(self, cob_id: int, deadline: float) -> bytearray | None:
        """Pump the bus until a data frame with ``cob_id`` arrives (None at the deadline)."""
        while True:
            remaining = deadline - self.clock()
            if remaining <= 0:
                return None
            msg = self._recv(remaining)
            if msg is None:
                continue
            if (msg.arbitration_id == cob_id and not msg.is_error_frame and not msg.is_remote_frame
                    and not msg.is_extended_id):
                return msg.data
            self._dispatch(msg)

    def pump(self, duration_s: float) -> None:
        """Receive and handle frames for ``duration_s`` (heartbeats, EMCY, status)."""
        deadline = self.clock() + duration_s
        while True:
            remaining = deadline - self.clock()
            if remaining <= 0:
                return
            msg = self._recv(remaining)
            if msg is not None:
                self._dispatch(msg)

    # ================================================================== NMT

    def nmt(self, command: NmtCommand, node_id: int = 0) -> None:
        """Send an NMT node-control command (node 0 = all nodes)."""
        self._send_frame(cob.NMT, nmt_frame(command, node_id))

    # ================================================================== SDO client

    def _sdo_exchange(self, node: int, request: bytes, index: int, subindex: int) -> bytearray:
        self._send_frame(cob.sdo_request(node), request)
        deadline = self.clock() + self.sdo_timeout_s
        while True:
            data = self._wait_for(cob.sdo_response(node), deadline)
            if data is None:
                self._send_frame(cob.sdo_request(node),
                                 sdo.abort_frame(index, subindex, AbortCode.SDO_PROTOCOL_TIMED_OUT))
                raise SdoTimeout(node, index, subindex, self.sdo_timeout_s)
            if len(data) != sdo.FRAME_LENGTH:
                self.counters.wrong_length += 1
                continue
            if sdo.command_of(data[0]) == sdo.ServerCommand.ABORT:
                a_index, a_sub = sdo.multiplexer(data)
                raise SdoAbort(node, a_index, a_sub, sdo.abort_code_of(data))
            return data

    def sdo_upload(self, node: int, index: int, subindex: int = 0) -> bytes:
        """Raw SDO upload (expedited or segmented)."""
        data = self._sdo_exchange(node, sdo.initiate_upload(index, subindex), index, subindex)
        if sdo.command_of(data[0]) != sdo.ServerCommand.INITIATE_UPLOAD or sdo.multiplexer(data) != (index, subindex):
            self._abort_client(node, index, subindex, AbortCode.COMMAND_SPECIFIER_INVALID)
        flags = data[0]
        if flags & sdo.EXPEDITED:
            size = 4 - ((flags >> 2) & 3) if flags & sdo.SIZE_INDICATED else 4
            return bytes(data[4:4 + size])
        size = int.from_bytes(data[4:8], "little") if flags & sdo.SIZE_INDICATED else None
        out = bytearray()
        toggle = 0
        while True:
            seg = self._sdo_exchange(node, sdo.upload_segment_request(toggle), index, subindex)
            if sdo.command_of(seg[0]) != sdo.ServerCommand.UPLOAD_SEGMENT:
                self._abort_client(node, index, subindex, AbortCode.COMMAND_SPECIFIER_INVALID)
            if (1 if seg[0] & sdo.TOGGLE else 0) != toggle:
                self._abort_client(node, index, subindex, AbortCode.TOGGLE_BIT_NOT_ALTERNATED)
            n = (seg[0] >> 1) & 7
            out += seg[1:8 - n]
            if seg[0] & sdo.NO_MORE_SEGMENTS:
                break
            toggle ^= 1
        if size is not None and len(out) != size:
            raise SdoAbort(node, index, subindex, AbortCode.LENGTH_MISMATCH, by_client=True)
        return bytes(out)

    def sdo_download(self, node: int, index: int, subindex: int, payload: bytes) -> None:
        """Raw SDO download (expedited up to 4 bytes, segmented above)."""
        if 0 < len(payload) <= 4:
            data = self._sdo_exchange(node, sdo.initiate_download_expedited(index, subindex, payload),
                                      index, subindex)
            if sdo.command_of(data[0]) != sdo.ServerCommand.INITIATE_DOWNLOAD:
                self._abort_client(node, index, subindex, AbortCode.COMMAND_SPECIFIER_INVALID)
            return
        data = self._sdo_exchange(node, sdo.initiate_download_segmented(index, subindex, len(payload)),
                                  index, subindex)
        if sdo.command_of(data[0]) != sdo.ServerCommand.INITIATE_DOWNLOAD:
            self._abort_client(node, index, subindex, AbortCode.COMMAND_SPECIFIER_INVALID)
        toggle = 0
        for start in range(0, max(len(payload), 1), 7):
            chunk = payload[start:start + 7]
            last = start + 7 >= len(payload)
            seg = self._sdo_exchange(node, sdo.download_segment(toggle, chunk, last), index, subindex)
            if sdo.command_of(seg[0]) != sdo.ServerCommand.DOWNLOAD_SEGMENT:
                self._abort_client(node, index, subindex, AbortCode.COMMAND_SPECIFIER_INVALID)
            if (1 if seg[0] & sdo.TOGGLE else 0) != toggle:
                self._abort_client(node, index, subindex, AbortCode.TOGGLE_BIT_NOT_ALTERNATED)
            toggle ^= 1

    def _abort_client(self, node: int, index: int, subindex: int, code: int) -> None:
        self._send_frame(cob.sdo_request(node), sdo.abort_frame(index, subindex, int(code)))
        raise SdoAbort(node, index, subindex, int(code), by_client=True)

    def sdo_read(self, node: int, index: int, subindex: int = 0) -> Value:
        """Upload an object and decode it with its EDS data type."""
        entry = self._entry(node, index, subindex)
        raw = self.sdo_upload(node, index, subindex)
        try:
            return entry.decode(raw)
        except ObjectAccessError as exc:
            raise SdoAbort(node, index, subindex, exc.code, by_client=True) from exc

    def sdo_write(self, node: int, index: int, subindex: int, value: Value) -> None:
        """Encode ``value`` with the object's EDS data type and download it."""
        entry = self._entry(node, index, subindex)
        try:
            payload = entry.encode(value)
        except ObjectAccessError as exc:
            raise SdoAbort(node, index, subindex, exc.code, by_client=True) from exc
        self.sdo_download(node, index, subindex, payload)

    def _entry(self, node: int, index: int, subindex: int):
        od = self.od.get(node) or DriveDictionary.from_eds(self.od[self.node_ids[0]].source, node)
        try:
            return od.entry(index, subindex)
        except ObjectAccessError as exc:
            raise SdoAbort(node, index, subindex, exc.code, "not in the drive's EDS: " + str(exc),
                           by_client=True) from exc

    # ================================================================== lifecycle

    def discover(self, timeout_s: float = 1.0, *, require_all: bool = True) -> dict[int, DiscoveredNode]:
        """Find the nodes: listen for boot-up/heartbeat, then probe silent ones by SDO (0x1000)."""
        found: dict[int, DiscoveredNode] = {}
        deadline = self.clock() + timeout_s
        while len(found) < len(self.node_ids):
            remaining = deadline - self.clock()
            if remaining <= 0:
                break
            msg = self._recv(remaining)
            if msg is None:
                continue
            kind = self._dispatch(msg)
            if kind == _HEARTBEAT and len(msg.data) == 1:
                nid = self.node_ids[self._node[msg.arbitration_id]]
                state = msg.data[0] & 0x7F
                heard = "boot-up" if state == NmtState.INITIALISING else "heartbeat"
                shown = NmtState.PRE_OPERATIONAL if state == NmtState.INITIALISING else state
                found[nid] = DiscoveredNode(nid, state_name(shown), heard)
        for nid in self.node_ids:
            if nid not in found:
                try:
                    self.sdo_upload(nid, *DEVICE_TYPE_KEY)
                    found[nid] = DiscoveredNode(nid, None, "sdo")
                except SdoTimeout:
                    pass
                except SdoAbort:
                    found[nid] = DiscoveredNode(nid, None, "sdo")
        missing = [n for n in self.node_ids if n not in found]
        if missing and require_all:
            raise NodesMissing(
                f"node(s) {missing} sent no heartbeat within {timeout_s:.1f} s and did not answer an SDO. "
                "Check power, wiring, bit rate and node ids (the drives must be node ids "
                f"{list(self.node_ids)}).")
        return found

    def configure(self) -> None:
        """Check identity and write the setup over SDO (PRE-OPERATIONAL or OPERATIONAL, disabled)."""
        for nid in self.node_ids:
            self._configure_node(nid)

    def _configure_node(self, nid: int) -> None:
        od = self.od[nid]
        device_type = int(self.sdo_read(nid, *DEVICE_TYPE_KEY))
        if device_type & 0xFFFF != 0x0192:
            raise ConfigurationMismatch(
                f"node {nid} is not a CiA 402 drive: device type 0x{device_type:08X} "
                "(expected profile 402 = 0x0192 in the low 16 bits)")
        statusword = int(self.sdo_read(nid, 0x6041, 0))
        self.statusword[self._index_of[nid]] = statusword
        if decode_state(statusword) in (State.OPERATION_ENABLED, State.QUICK_STOP_ACTIVE):
            raise ConfigurationMismatch(
                f"drive {nid} is {cia402_state_name(statusword)}: disable it before configuring")
        if self._torque_per_mille:
            rated = int(self.sdo_read(nid, *RATED_TORQUE))
            if rated <= 0:
                raise ConfigurationMismatch(f"drive {nid} reports a rated torque 0x6076 of {rated} mN m")
            self._rated_mnm[self._index_of[nid]] = rated
        s = self.setup
        for e in s.parameter_writes(od):
            self._write_noted(nid, e.index, e.subindex, e.value, e.purpose)
        for transmit, table, comm, mapping in ((False, s.rpdos, 0x1400, 0x1600), (True, s.tpdos, 0x1800, 0x1A00)):
            kind = "TPDO" if transmit else "RPDO"
            for n in range(1, 513):
                if not od.has_index(comm + n - 1):
                    continue
                c_idx, m_idx = comm + n - 1, mapping + n - 1
                current = int(self.sdo_read(nid, c_idx, 1))
                want = table.get(n)
                if want is None:
                    if not current & cob.COB_INVALID:
                        self._write_noted(nid, c_idx, 1, current | cob.COB_INVALID, f"disable unused {kind}{n}")
                    continue
                # CiA 301 procedure: invalidate, transmission type, clear mapping, entries, count, validate.
                valid_id = s.pdo_cob_id(transmit, n, nid)
                self._write_noted(nid, c_idx, 1, valid_id | cob.COB_INVALID, f"invalidate {kind}{n}")
                self._write_noted(nid, c_idx, 2, want.transmission_type, f"{kind}{n} transmission type")
                self._write_noted(nid, m_idx, 0, 0, f"clear {kind}{n} mapping")
                for k, key in enumerate(want.mapping, 1):
                    self._write_noted(nid, m_idx, k, od.mapping_value(*key),
                                      f"{kind}{n} mapping entry {k} = 0x{key[0]:04X}:{key[1]:02X}")
                self._write_noted(nid, m_idx, 0, len(want.mapping), f"{kind}{n} number of mapped objects")
                self._write_noted(nid, c_idx, 1, valid_id, f"validate {kind}{n}")
        self._write_noted(nid, *HEARTBEAT_KEY, s.heartbeat_ms, "producer heartbeat time")

    def _write_noted(self, nid: int, index: int, sub: int, value: int, purpose: str) -> None:
        try:
            self.sdo_write(nid, index, sub, value)
        except SdoAbort as exc:
            exc.add_note(f"while configuring drive {nid}: {purpose}")
            raise

    def start(self, timeout_s: float | None = None) -> None:
        """NMT start every node and wait until each heartbeat says OPERATIONAL."""
        self.nmt(NmtCommand.START, 0)
        self._wait_nmt(NmtState.OPERATIONAL, timeout_s)
        self._expected_nmt = NmtState.OPERATIONAL
        self._heartbeat_watch = True

    def stop(self, timeout_s: float | None = None) -> None:
        """Back to PRE-OPERATIONAL (PDOs off, SDO still possible)."""
        self._enabled = False
        self._expected_nmt = None
        self._heartbeat_watch = False
        self.nmt(NmtCommand.ENTER_PRE_OPERATIONAL, 0)
        self._wait_nmt(NmtState.PRE_OPERATIONAL, timeout_s)
        self._expected_nmt = NmtState.PRE_OPERATIONAL
        self._pending_error = None

    def _wait_nmt(self, state: int, timeout_s: float | None) -> None:
        timeout_s = timeout_s if timeout_s is not None else 3 * self.setup.heartbeat_ms * 1e-3 + 0.5
        for i in range(len(self.node_ids)):
            self.nmt_state[i] = None
        deadline = self.clock() + timeout_s
        while any(s != state for s in self.nmt_state):
            remaining = deadline - self.clock()
            if remaining <= 0:
                late = [self.node_ids[i] for i, s in enumerate(self.nmt_state) if s != state]
                silent = [n for n in late if self.nmt_state[self._index_of[n]] is None]
                if silent:
                    raise HeartbeatLost(silent[0], timeout_s, timeout_s)
                got = self.nmt_state[self._index_of[late[0]]]
                raise NmtStateChanged(late[0], state_name(got or 0), state_name(state))
            msg = self._recv(remaining)
            if msg is not None:
                self._dispatch(msg)
        self._pending_error = None

    # ================================================================== cyclic exchange

    def read(self) -> None:
        """Send SYNC and collect this SYNC's feedback TPDO of every node.

        Fills :attr:`position_counts` and :attr:`velocity_counts_per_s`. Raises
        :class:`FeedbackTimeout` if a TPDO is missing at the deadline,
        :class:`DriveFault` / :class:`NmtStateChanged` / :class:`HeartbeatLost` when a
        drive reports one. With several buses, call :meth:`send_sync` on every master
        first and then :meth:`collect` on each, so the drives of all buses sample together.
        """
        self.send_sync()
        self.collect()

    def send_sync(self) -> None:
        """Start a cycle: drain what arrived before it, send SYNC, arm the feedback deadline.

        Whatever is queued before the SYNC leaves arrived before it: feedback among it is
        late (of an earlier SYNC) and must not pass for this one's, or the loop would run a
        period behind from then on. It is counted as stale; other frames are handled."""
        kind_of = self._kind
        size = self._feedback.size
        counters = self.counters
        try:
            if self._raw:
                recv_raw = self.bus.recv_raw
                frame = recv_raw(0.0)
                while frame is not None:
                    cob_id, flags, data = frame
                    if not flags & _NOT_PLAIN and cob_id < 0x800 and kind_of[cob_id] == _FEEDBACK:
                        if len(data) != size:
                            counters.wrong_length += 1
                        else:
                            counters.stale_feedback += 1
                    else:
                        self._dispatch(raw_to_message(cob_id, flags, data))
                    frame = recv_raw(0.0)
                self.bus.send_raw(cob.SYNC, b"", self._pdo_flags)
            else:
                msg = self._recv(0.0)
                while msg is not None:
                    cob_id = msg.arbitration_id
                    if (cob_id < 0x800 and kind_of[cob_id] == _FEEDBACK and not msg.is_remote_frame
                            and not msg.is_extended_id and not msg.is_error_frame):
                        if len(msg.data) != size:
                            counters.wrong_length += 1
                        else:
                            counters.stale_feedback += 1
                    else:
                        self._dispatch(msg)
                    msg = self._recv(0.0)
                self._send(self._sync_msg)
        except can.CanError as exc:
            raise BusError(f"CAN bus failure: {exc}") from exc
        self.sync_count += 1
        self._deadline = self.clock() + self.feedback_timeout_s

    def collect(self) -> None:
        """Wait (until the deadline :meth:`send_sync` armed) for this SYNC's feedback."""
        clock = self.clock
        deadline = self._deadline
        missing = self._all_mask
        kind_of, node_of = self._kind, self._node
        unpack = self._feedback.unpack_from
        size = self._feedback.size
        pos, vel = self.position_counts, self.velocity_counts_per_s
        raw = self._raw
        recv = self.bus.recv_raw if raw else self.bus.recv
        while missing:
            remaining = deadline - clock()
            if remaining <= 0:
                raise FeedbackTimeout([self.node_ids[i] for i in range(len(self.node_ids)) if missing >> i & 1],
                                      self.sync_count, self.feedback_timeout_s)
            try:
                got = recv(remaining)
            except can.CanError as exc:
                raise BusError(f"cannot receive from the CAN bus: {exc}") from exc
            if got is None:
                continue
            if raw:
                cob_id, flags, data = got
                plain = not flags & _NOT_PLAIN
            else:
                cob_id, data = got.arbitration_id, got.data
                plain = not (got.is_remote_frame or got.is_extended_id or got.is_error_frame)
            if plain and cob_id < 0x800 and kind_of[cob_id] == _FEEDBACK:
                i = node_of[cob_id]
                bit = 1 << i
                if len(data) != size:
                    self.counters.wrong_length += 1
                elif missing & bit:
                    pos[i], vel[i] = unpack(data)
                    missing &= ~bit
                else:
                    self.counters.stale_feedback += 1
            else:
                self._dispatch(raw_to_message(cob_id, flags, data) if raw else got)
                if self._pending_error is not None:
                    self._raise_pending()
        if self._heartbeat_watch and clock() - self._oldest_heartbeat > self.heartbeat_timeout_s:
            self._check_heartbeats()
        if self._pending_error is not None:
            self._raise_pending()

    def _check_heartbeats(self) -> None:
        now = self.clock()
        for i, t in enumerate(self.last_heartbeat_s):
            if now - t > self.heartbeat_timeout_s:
                self._enabled = False
                raise HeartbeatLost(self.node_ids[i], now - float(t), self.heartbeat_timeout_s)

    def write(self, torque_unm: np.ndarray | None = None) -> None:
        """Send every node its command RPDO: controlword + target torque [micro N m].

        ``torque_unm`` (int, per joint) is copied into :attr:`torque_unm` first; the
        drives apply it at the next SYNC. The controlword is :attr:`controlword`, which
        the enable/disable sequences set.
        """
        if torque_unm is not None:
            self.torque_unm[:] = torque_unm
        pack_into = self._command.pack_into
        cw, tq = self.controlword, self.torque_unm
        send = self.bus.send
        try:
            if self._torque_per_mille:
                lo, hi = self._torque_range
                for i, msg in enumerate(self._rpdo_msgs):
                    v = round(int(tq[i]) / int(self._rated_mnm[i]))
                    pack_into(msg.data, 0, int(cw[i]), lo if v < lo else hi if v > hi else v)
                    send(msg)
                return
            for i, msg in enumerate(self._rpdo_msgs):
                pack_into(msg.data, 0, int(cw[i]), int(tq[i]))
            if self._raw:
                self.bus.send_many(self._rpdo_msgs)  # one write per peer for the cycle's RPDOs
                return
            for msg in self._rpdo_msgs:
                send(msg)
        except can.CanError as exc:
            raise BusError(f"cannot send on the CAN bus: {exc}") from exc
        except struct.error as exc:
            raise ValueError(f"torque command out of the wire range (i32 micro N m): {tq}") from exc

    def write_nm(self, torque_nm: np.ndarray) -> None:
        """:meth:`write` with torques in N m (converted by :func:`drivers.units.nm_to_micro_nm`)."""
        tq = self.torque_unm
        for i in range(len(tq)):
            tq[i] = nm_to_micro_nm(float(torque_nm[i]))
        self.write()

    def cycle(self, torque_unm: np.ndarray | None = None) -> None:
        """One exchange while idle or enabling: :meth:`write` then :meth:`read`."""
        self.write(torque_unm)
        self.read()

    # ================================================================== state machine

    def enable(self, timeout_s: float = 1.0) -> None:
        """Shutdown -> switch on -> enable operation on every drive, with zero torque.

        Runs SYNC cycles (the drives apply the controlword of RPDO1 at SYNC); the nodes
        must be OPERATIONAL (:meth:`start`). A drive in FAULT raises :class:`DriveFault`:
        call :meth:`fault_reset` first.
        """
        if self._expected_nmt != NmtState.OPERATIONAL:
            raise DriveError("the drives exchange PDOs only in OPERATIONAL: call start() before enable()")
        self.torque_unm[:] = 0
        self.refresh_statuswords()
        for i, s in enumerate(self.statusword):
            if decode_state(int(s)) in (State.FAULT, State.FAULT_REACTION_ACTIVE):
                rec = self.last_emcy[i]
                raise DriveFault(self.node_ids[i], rec.code if rec else 0, rec.register if rec else 0,
                                 rec.text if rec else "drive is in FAULT: call fault_reset() first")
        self._step(Command.SHUTDOWN, (State.READY_TO_SWITCH_ON, State.SWITCHED_ON, State.OPERATION_ENABLED),
                   timeout_s, skip_if=(State.SWITCHED_ON, State.OPERATION_ENABLED))
        self._step(Command.SWITCH_ON, (State.SWITCHED_ON, State.OPERATION_ENABLED), timeout_s,
                   skip_if=(State.OPERATION_ENABLED,))
        self._step(Command.ENABLE_OPERATION, (State.OPERATION_ENABLED,), timeout_s)
        self._enabled = True

    def disable(self, timeout_s: float = 1.0) -> None:
        """Disable operation and shut down (torque off, drives in READY TO SWITCH ON).

        Drives already off (FAULT, SWITCH ON DISABLED, READY TO SWITCH ON) are left as they
        are, so this is also the way out after a :class:`DriveFault` of one drive.
        """
        self._enabled = False
        self.torque_unm[:] = 0
        off = (State.FAULT, State.FAULT_REACTION_ACTIVE, State.SWITCH_ON_DISABLED, State.NOT_READY_TO_SWITCH_ON)
        self._step(Command.DISABLE_OPERATION, (State.SWITCHED_ON, State.READY_TO_SWITCH_ON) + off, timeout_s,
                   skip_if=off + (State.READY_TO_SWITCH_ON,))
        self._step(Command.SHUTDOWN, (State.READY_TO_SWITCH_ON,) + off, timeout_s,
                   skip_if=off + (State.READY_TO_SWITCH_ON,))

    def _step(self, command: int, reached: tuple[State, ...], timeout_s: float,
              skip_if: tuple[State, ...] = ()) -> None:
        todo = [i for i, s in enumerate(self.statusword) if decode_state(int(s)) not in skip_if]
        if not todo:
            return
        for i in todo:
            self.controlword[i] = command
        deadline = self.clock() + timeout_s
        while True:
            self.cycle()
            late = [i for i in todo if decode_state(int(self.statusword[i])) not in reached]
            if not late:
                return
            if self.clock() > deadline:
                i = late[0]
                raise StateTransitionTimeout(self.node_ids[i], "/".join(s.name for s in reached),
                                             int(self.statusword[i]), timeout_s)

    def fault_reset(self, timeout_s: float = 1.0) -> None:
        """Reset faulted drives (rising edge of controlword bit 7, by SDO) to SWITCH ON DISABLED."""
        self._pending_error = None
        self._enabled = False
        for i, nid in enumerate(self.node_ids):
            sw = int(self.sdo_read(nid, 0x6041, 0))
            self.statusword[i] = sw
            if not sw & Status.FAULT:
                continue
            self.sdo_write(nid, 0x6040, 0, Command.DISABLE_VOLTAGE)
            self.sdo_write(nid, 0x6040, 0, Command.FAULT_RESET)
            deadline = self.clock() + timeout_s
            while True:
                sw = int(self.sdo_read(nid, 0x6041, 0))
                self.statusword[i] = sw
                if decode_state(sw) == State.SWITCH_ON_DISABLED:
                    break
                if self.clock() > deadline:
                    raise StateTransitionTimeout(nid, "SWITCH_ON_DISABLED", sw, timeout_s)
            self.sdo_write(nid, 0x6040, 0, Command.DISABLE_VOLTAGE)
            self.controlword[i] = Command.DISABLE_VOLTAGE
            self.last_emcy[i] = None
        self._pending_error = None

    def refresh_statuswords(self) -> None:
        """Read every statusword by SDO (the TPDO reports only changes)."""
        for i, nid in enumerate(self.node_ids):
            self.statusword[i] = int(self.sdo_read(nid, 0x6041, 0))

    @property
    def enabled(self) -> bool:
        return self._enabled

    def close(self) -> None:
        """Stop watching; the bus is the caller's to shut down."""
        self._enabled = False
        self._heartbeat_watch = False


DEVICE_TYPE_KEY = (0x1000, 0)
HEARTBEAT_KEY = (0x1017, 0)
TARGET_TORQUE_PERMILLE = (0x6071, 0)
RATED_TORQUE = (0x6076, 0)


def open_bus(interface: str, channel: str, **kwargs) -> can.BusABC:
    """``can.Bus(interface=..., channel=...)`` with a :class:`BusError` a user can act on."""
    try:
        return can.Bus(interface=interface, channel=channel, **kwargs)
    except (can.CanError, OSError, ValueError, ImportError, NotImplementedError) as exc:
        raise BusError(
            f"cannot open CAN interface '{interface}' channel '{channel}': {exc}. Check the "
            "interface name (python-can's: socketcan, uvcan, virtual, ...) and that the channel "
            "exists (e.g. 'ip link show vcan0' for SocketCAN).") from exc
