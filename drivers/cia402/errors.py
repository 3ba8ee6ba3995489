"""Faults the master reports, as exceptions a caller can act on.

Every exception carries the data needed to decide what to do (node, codes), and a
message that says what happened and what to try. :class:`BusError` is also a
:class:`user_errors.UserError` because its usual cause is a wrong interface/channel.
"""

from __future__ import annotations

from user_errors import UserError
from drivers.cia402.abort import abort_meaning
from drivers.cia402.emcy import emcy_meaning


class DriveError(Exception):
    """Root of everything the drive master raises."""


class DriveFault(DriveError):
    """A drive reported a fault (EMCY and/or statusword FAULT), or left the enabled state."""

    def __init__(self, node: int, emcy_code: int, register: int, text: str = ""):
        self.node = node
        self.emcy_code = emcy_code
        self.register = register
        self.text = text or emcy_meaning(emcy_code)
        super().__init__(
            f"drive {node} fault: EMCY 0x{emcy_code:04X} (error register 0x{register:02X}): {self.text}. "
            "Check the cause, then call fault_reset() before enabling again.")


class HeartbeatLost(DriveError):
    """No heartbeat from a node within the consumer time."""

    def __init__(self, node: int, silent_s: float, timeout_s: float):
        self.node = node
        self.silent_s = silent_s
        self.timeout_s = timeout_s
        super().__init__(
            f"drive {node}: no heartbeat for {silent_s * 1e3:.0f} ms (consumer time "
            f"{timeout_s * 1e3:.0f} ms). Is it powered and on the bus?")


class NmtStateChanged(DriveError):
    """A node's heartbeat reports an NMT state the master did not command."""

    def __init__(self, node: int, state: str, expected: str):
        self.node = node
        self.state = state
        self.expected = expected
        super().__init__(f"drive {node} is in NMT {state}, expected {expected} (was it reset?)")


class SdoAbort(DriveError):
    """An SDO transfer was aborted (by the server, or by this client)."""

    def __init__(self, node: int, index: int, subindex: int, code: int, meaning: str | None = None,
                 by_client: bool = False):
        self.node = node
        self.index = index
        self.subindex = subindex
        self.code = code
        self.meaning = meaning or abort_meaning(code)
        self.by_client = by_client
        who = "client" if by_client else f"drive {node}"
        super().__init__(
            f"SDO 0x{index:04X}:{subindex:02X} of node {node} aborted by {who}: "
            f"0x{code:08X} {self.meaning}")


class SdoTimeout(SdoAbort):
    """No SDO response in time (the client aborts with 0x05040000)."""

    def __init__(self, node: int, index: int, subindex: int, timeout_s: float):
        super().__init__(node, index, subindex, 0x0504_0000, by_client=True)
        self.timeout_s = timeout_s
        self.args = (f"SDO 0x{index:04X}:{subindex:02X} of node {node}: no response within "
                     f"{timeout_s * 1e3:.0f} ms. Is node {node} on the bus and in PRE-OPERATIONAL "
                     "or OPERATIONAL?",)


class FeedbackTimeout(DriveError):
    """Not every TPDO of a SYNC arrived before the deadline."""

    def __init__(self, missing_nodes: list[int], sync_index: int, timeout_s: float):
        self.missing_nodes = missing_nodes
        self.sync_index = sync_index
        self.timeout_s = timeout_s
        super().__init__(
            f"SYNC {sync_index}: no feedback PDO from node(s) {missing_nodes} within "
            f"{timeout_s * 1e3:.1f} ms")


class ConfigurationMismatch(DriveError, UserError):
    """A node is not the drive the master expects (device type, identity, refused setting)."""


class BusError(DriveError, UserError):
    """The CAN bus could not be opened, or failed (bus off, interface gone)."""


class FeedbackIntegrityError(DriveError):
    """The bus carries feedback or SYNC frames that the drives and this master did not make
    alone: a second producer of a node's feedback TPDO within one SYNC, a SYNC this master did
    not send (another SYNC producer), or a position jump the drive's speed limit and the
    reported velocity cannot explain (``docs/bus-protocol.md``, section 7).

    ``node`` is the node concerned (None for a SYNC), ``cob_id`` the identifier of the frame,
    ``kind`` one of ``second_producer``, ``foreign_sync``, ``position_jump``.
    """

    def __init__(self, kind: str, cob_id: int, message: str, node: int | None = None):
        self.kind = kind
        self.cob_id = cob_id
        self.node = node
        super().__init__(message)
