"""What one emulated drive records about its faults: error code, error register, history, EMCY.

On a fault (docs/bus-protocol.md, section 5): 0x603F takes the code, 0x1001 the register bits
of its group, the code is pushed into the history 0x1003 (newest first) and an EMCY goes out
(in PRE-OPERATIONAL and OPERATIONAL, on 0x1014 unless it is invalid); a fault reset clears
0x603F and 0x1001 and sends EMCY 0x0000. What the fault does to the drive's state is the
node's (:class:`~plant_emulator.drive.node.DriveNode`).
"""

from __future__ import annotations

from typing import Callable

from drivers.cia402 import cob
from drivers.cia402.emcy import EmcyCode, emcy_frame, register_bits_for
from drivers.cia402.nmt import NmtState
from drivers.cia402.objects import COB_ID_EMCY, ERROR_CODE, ERROR_HISTORY, ERROR_REGISTER
from drivers.cia402.od import DriveDictionary
from plant_emulator.drive.report import FaultRecord

_EMCY_STATES = (NmtState.PRE_OPERATIONAL, NmtState.OPERATIONAL)


class ErrorLog:
    """The error objects of one drive and the EMCY it sends.

    :param values: the node's object values.
    :param send: ``send(cob_id, data)``: how the node transmits.
    """

    def __init__(self, od: DriveDictionary, values: dict, send: Callable[[int, bytes], None]):
        self._values = values
        self._send = send
        self._history = [s for s in od.subindices(ERROR_HISTORY) if s > 0]
        self.faults: list[FaultRecord] = []
        self.emcy_sent = 0

    def record(self, code: int, text: str, now: float, nmt_state: NmtState) -> None:
        """A fault with EMCY code ``code`` at ``now``."""
        self.faults.append(FaultRecord(now, code, text))
        v = self._values
        v[ERROR_CODE] = code
        v[ERROR_REGISTER] = int(v[ERROR_REGISTER]) | register_bits_for(code)
        subs = self._history
        for s in reversed(subs[1:]):
            v[(ERROR_HISTORY, s)] = v[(ERROR_HISTORY, s - 1)]
        v[(ERROR_HISTORY, subs[0])] = code & 0xFFFF
        v[(ERROR_HISTORY, 0)] = min(len(subs), int(v[(ERROR_HISTORY, 0)]) + 1)
        self.send_emcy(code, nmt_state)

    def clear(self, nmt_state: NmtState) -> None:
        """Fault reset: no error, EMCY 0x0000 (the history stays)."""
        self._values[ERROR_CODE] = 0
        self._values[ERROR_REGISTER] = 0
        self.send_emcy(EmcyCode.NO_ERROR, nmt_state)

    def send_emcy(self, code: int, nmt_state: NmtState) -> None:
        raw = int(self._values[COB_ID_EMCY])
        if raw & cob.COB_INVALID or nmt_state not in _EMCY_STATES:
            return
        self.emcy_sent += 1
        self._send(raw & cob.COB_ID_MASK_11, emcy_frame(code, int(self._values[ERROR_REGISTER])))
