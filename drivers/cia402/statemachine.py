"""The CiA 402 drive state machine (CiA 402-2, clause 7.3 "PDS finite state automaton").

Both sides use these definitions: the master decodes the statusword 0x6041 and builds
controlwords 0x6040; the emulated drive runs :func:`next_state` on every controlword it
receives. States are identified from the statusword with the masks of CiA 402-2
table 30; commands from the controlword with the masks of table 32.
"""

from __future__ import annotations

from enum import IntEnum

# --------------------------------------------------------------------------- statusword bits


class Status(IntEnum):
    READY_TO_SWITCH_ON = 1 << 0
    SWITCHED_ON = 1 << 1
    OPERATION_ENABLED = 1 << 2
    FAULT = 1 << 3
    VOLTAGE_ENABLED = 1 << 4
    QUICK_STOP = 1 << 5  # active low: 0 = quick stop is active
    SWITCH_ON_DISABLED = 1 << 6
    WARNING = 1 << 7
    REMOTE = 1 << 9
    TARGET_REACHED = 1 << 10
    INTERNAL_LIMIT_ACTIVE = 1 << 11
    #: Cyclic synchronous modes: the drive follows the command value (target torque used).
    DRIVE_FOLLOWS_COMMAND = 1 << 12


STATE_BITS_MASK = 0x6F  # bits 0-3, 5, 6


class State(IntEnum):
    """Power drive system states; the value is the statusword pattern of table 30."""

    NOT_READY_TO_SWITCH_ON = 0x00
    SWITCH_ON_DISABLED = 0x40
    READY_TO_SWITCH_ON = 0x21
    SWITCHED_ON = 0x23
    OPERATION_ENABLED = 0x27
    QUICK_STOP_ACTIVE = 0x07
    FAULT_REACTION_ACTIVE = 0x0F
    FAULT = 0x08


# (mask, value) of table 30, checked in this order.
_DECODE = (
    (0x4F, 0x00, State.NOT_READY_TO_SWITCH_ON),
    (0x4F, 0x40, State.SWITCH_ON_DISABLED),
    (0x6F, 0x21, State.READY_TO_SWITCH_ON),
    (0x6F, 0x23, State.SWITCHED_ON),
    (0x6F, 0x27, State.OPERATION_ENABLED),
    (0x6F, 0x07, State.QUICK_STOP_ACTIVE),
    (0x4F, 0x0F, State.FAULT_REACTION_ACTIVE),
    (0x4F, 0x08, State.FAULT),
)


def decode_state(statusword: int) -> State | None:
    """The state a statusword reports, or None for a pattern table 30 does not define."""
    for mask, value, state in _DECODE:
        if statusword & mask == value:
            return state
    return None


def state_name(statusword: int) -> str:
    state = decode_state(statusword)
    return state.name if state is not None else f"UNDEFINED(0x{statusword:04X})"


# --------------------------------------------------------------------------- controlword


class Control(IntEnum):
    SWITCH_ON = 1 << 0
    ENABLE_VOLTAGE = 1 << 1
    QUICK_STOP = 1 << 2  # active low
    ENABLE_OPERATION = 1 << 3
    FAULT_RESET = 1 << 7
    HALT = 1 << 8


class Command(IntEnum):
    """Controlword values of the device control commands (table 32), bit 7 = 0."""

    SHUTDOWN = 0x0006
    SWITCH_ON = 0x0007
    DISABLE_VOLTAGE = 0x0000
    QUICK_STOP = 0x0002
    DISABLE_OPERATION = 0x0007
    ENABLE_OPERATION = 0x000F
    FAULT_RESET = 0x0080


def _is_shutdown(cw: int) -> bool:
    return cw & 0x87 == 0x06


def _is_switch_on(cw: int) -> bool:
    return cw & 0x8F == 0x07


def _is_enable_operation(cw: int) -> bool:
    return cw & 0x8F == 0x0F


def _is_disable_voltage(cw: int) -> bool:
    return cw & 0x82 == 0x00


def _is_quick_stop(cw: int) -> bool:
    return cw & 0x86 == 0x02


def next_state(state: State, controlword: int, previous_controlword: int,
               quick_stop_option: int = 2) -> State:
    """State after the drive has seen ``controlword`` (transitions 2-12, 15, 16).

    Fault reset (transition 15) happens on the rising edge of bit 7 only, so the
    previous controlword is needed. Transitions 0, 1, 13 and 14 are not commanded by the
    controlword; the drive performs them itself. ``quick_stop_option`` (0x605A) decides
    whether quick stop active may return to operation enabled (option 5..8, transition
    16); with 0..4 the drive leaves quick stop active by itself once stopped.
    """
    cw = controlword
    if state is State.FAULT:
        rising = cw & Control.FAULT_RESET and not previous_controlword & Control.FAULT_RESET
        return State.SWITCH_ON_DISABLED if rising else state
    if cw & Control.FAULT_RESET:
        # Bit 7 set outside FAULT is not a device control command: no change.
        return state
    if state is State.SWITCH_ON_DISABLED:
        return State.READY_TO_SWITCH_ON if _is_shutdown(cw) else state
    if state is State.READY_TO_SWITCH_ON:
        if _is_switch_on(cw):
            return State.SWITCHED_ON
        if _is_enable_operation(cw):  # transitions 3 + 4 in one step
            return State.OPERATION_ENABLED
        if _is_disable_voltage(cw) or _is_quick_stop(cw):
            return State.SWITCH_ON_DISABLED
        return state
    if state is State.SWITCHED_ON:
        if _is_enable_operation(cw):
            return State.OPERATION_ENABLED
        if _is_shutdown(cw):
            return State.READY_TO_SWITCH_ON
        if _is_disable_voltage(cw) or _is_quick_stop(cw):
            return State.SWITCH_ON_DISABLED
        return state
    if state is State.OPERATION_ENABLED:
        if _is_switch_on(cw):  # disable operation
            return State.SWITCHED_ON
        if _is_shutdown(cw):
            return State.READY_TO_SWITCH_ON
        if _is_disable_voltage(cw):
            return State.SWITCH_ON_DISABLED
        if _is_quick_stop(cw):
            return State.QUICK_STOP_ACTIVE
        return state
    if state is State.QUICK_STOP_ACTIVE:
        if _is_disable_voltage(cw):
            return State.SWITCH_ON_DISABLED
        if _is_enable_operation(cw) and quick_stop_option >= 5:
            return State.OPERATION_ENABLED
        return state
    return state


def power_stage_on(state: State) -> bool:
    """Whether the drive applies current in ``state`` (torque may be non-zero)."""
    return state in (State.OPERATION_ENABLED, State.QUICK_STOP_ACTIVE, State.FAULT_REACTION_ACTIVE)


class Mode(IntEnum):
    """Modes of operation 0x6060 this project knows (CiA 402-2, table 70)."""

    NONE = 0
    PROFILE_POSITION = 1
    VELOCITY = 2
    PROFILE_VELOCITY = 3
    PROFILE_TORQUE = 4
    HOMING = 6
    INTERPOLATED_POSITION = 7
    CYCLIC_SYNC_POSITION = 8
    CYCLIC_SYNC_VELOCITY = 9
    CYCLIC_SYNC_TORQUE = 10


#: Device type 0x1000 of a CiA 402 servo drive: profile 402 (0x0192), type servo (0x02).
DEVICE_TYPE_SERVO_DRIVE = 0x0002_0192
