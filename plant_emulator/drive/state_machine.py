"""The CiA 402 state machine of one emulated drive: controlword in, state and statusword out.

The transitions are :func:`drivers.cia402.statemachine.next_state` (the one table the master
and the drive share); :class:`DriveStateMachine` adds what a drive does with them: the
transitions it makes by itself, the statusword of its state, and remembering a controlword
whose state is a fixed point, so the SYNC path skips the evaluation when the master repeats it
(docs/bus-protocol.md, section 4).
"""

from __future__ import annotations

from typing import Callable

from drivers.cia402.nmt import NmtState
from drivers.cia402.objects import CONTROLWORD, QUICK_STOP_OPTION
from drivers.cia402.statemachine import State, Status, next_state, power_stage_on

#: States the drive leaves by itself (CiA 402-2 transitions 1, 13/14, quick stop completed).
AUTOMATIC = frozenset((State.NOT_READY_TO_SWITCH_ON, State.FAULT_REACTION_ACTIVE, State.QUICK_STOP_ACTIVE))
#: States with the DC link switched on (statusword bit 4, voltage enabled).
_VOLTAGE_ENABLED = frozenset((State.READY_TO_SWITCH_ON, State.SWITCHED_ON, State.OPERATION_ENABLED,
                              State.QUICK_STOP_ACTIVE, State.FAULT_REACTION_ACTIVE))


class DriveStateMachine:
    """The state of one drive, driven by controlwords and by the drive itself.

    :param values: the node's object values (0x6040 is stored here, 0x605A read).
    :param on_transition: ``on_transition(old, new)`` after every change of state (the node
        arms and disarms its watchdogs, clears a fault, re-evaluates its statusword).
    """

    def __init__(self, values: dict, on_transition: Callable[[State, State], None]):
        self._values = values
        self._on_transition = on_transition
        self.state = State.NOT_READY_TO_SWITCH_ON
        self.power_on = False  # power_stage_on(state)
        self.previous_controlword = 0
        #: (controlword, the state it keeps): that controlword again changes nothing.
        self.cw_fixed: tuple[int, State] | None = None

    def reset(self) -> None:
        """Power-on state (NMT reset node), without a transition."""
        self.state = State.NOT_READY_TO_SWITCH_ON
        self.power_on = False
        self.previous_controlword = 0
        self.cw_fixed = None

    def set_state(self, new: State) -> None:
        old = self.state
        if new == old:
            return
        self.state = new
        self.power_on = power_stage_on(new)
        self._on_transition(old, new)

    def advance_automatic(self, nmt_state: NmtState) -> None:
        """Transitions the drive makes by itself (CiA 402-2 transitions 1, 12, 14)."""
        state = self.state
        if state == State.NOT_READY_TO_SWITCH_ON and nmt_state != NmtState.INITIALISING:
            self.set_state(State.SWITCH_ON_DISABLED)
        elif state == State.FAULT_REACTION_ACTIVE:
            # Torque is already off (torque mode): the reaction is complete.
            self.set_state(State.FAULT)
        elif state == State.QUICK_STOP_ACTIVE and int(self._values[QUICK_STOP_OPTION]) < 5:
            self.set_state(State.SWITCH_ON_DISABLED)

    def write_controlword(self, value: int) -> None:
        v = self._values
        v[CONTROLWORD] = value
        qs = int(v[QUICK_STOP_OPTION])
        new = next_state(self.state, int(value), self.previous_controlword, qs)
        self.set_state(new)
        self.previous_controlword = int(value)
        # The same controlword again from the state it led to changes nothing when that
        # state is a fixed point: remember it so the SYNC path can skip the evaluation.
        self.cw_fixed = (int(value), new) if next_state(new, int(value), int(value), qs) is new else None

    def statusword(self, limited: bool, torque_enabled: bool) -> int:
        """The statusword 0x6041 of the state; ``limited``: an internal limit is active (bit 11)."""
        s = int(self.state)
        if self.state in _VOLTAGE_ENABLED:
            s |= Status.VOLTAGE_ENABLED
        s |= Status.REMOTE
        if limited:
            s |= Status.INTERNAL_LIMIT_ACTIVE | Status.WARNING
        if torque_enabled:
            s |= Status.DRIVE_FOLLOWS_COMMAND
            if not limited:
                s |= Status.TARGET_REACHED
        return s
