"""The protections of one emulated drive (docs/bus-protocol.md, section 5).

* RPDO watchdog: operation enabled and 0x2100:01 SYNCs in a row without a new RPDO: fault
  0x8250 (the previous command is held until then: a late master's cost is physical);
* SYNC watchdog: operation enabled and no SYNC for 0x2100:03 ms (lock-step, where plant time
  stops with the SYNCs) or 0x2100:02 nominal periods of 0x1006 (real time): fault 0x8700;
* overspeed: the sampled velocity above 0x2100:04 rpm with the power stage on: fault 0x8400;
* link lost: NMT leaves OPERATIONAL while the power stage is on: what 0x2100:05 says (1 fault
  0x8100, 2 switch on disabled, 3 quick stop; the CiA 402 abort connection option);
* reference limit: the torque pipeline limited the reference (the plant's ``torque_limited``):
  statusword bit 11, internal limit active.

The checks run inside the node's SYNC path; :class:`Protections` keeps their state and the
thresholds the SYNC path compares with, derived from the objects when they change.
"""

from __future__ import annotations

import math
from typing import Callable

from drivers.cia402.emcy import EmcyCode
from drivers.cia402.objects import CYCLE_PERIOD_US, ENCODER_INCREMENTS, MOTOR_REVOLUTIONS, PROTECTION
from drivers.cia402.statemachine import State


class Protections:
    """The protections' state of one drive.

    :param values: the node's object values (0x2100, 0x1006, 0x608F are read).
    :param fault: ``fault(emcy_code, text)``: what a protection that trips calls.
    :param lockstep: how the SYNC watchdog measures time (see the module docstring).
    """

    def __init__(self, values: dict, fault: Callable[[int, str], None], *, lockstep: bool):
        self._values = values
        self._fault = fault
        self.lockstep = lockstep
        self.syncs_without_rpdo = 0
        #: A SYNC came in operation enabled: the SYNC watchdog runs.
        self.sync_armed = False
        self.last_sync_s = -math.inf
        #: Below this |velocity| [counts/s] the overspeed check cannot fire.
        self.overspeed_counts_per_s = 0.0
        #: The reference was limited at the last SYNC (statusword bit 11).
        self.limited = False

    def on_enabled(self) -> None:
        """Operation enabled (again): the RPDO count starts anew, the SYNC watchdog waits for a SYNC."""
        self.syncs_without_rpdo = 0
        self.sync_armed = False

    def rpdo_missed(self, traffic) -> None:
        """A SYNC in operation enabled without a new RPDO."""
        self.syncs_without_rpdo += 1
        traffic.rpdo_held += 1
        limit = self._values[(PROTECTION, 1)]
        if limit and self.syncs_without_rpdo >= limit:
            self._fault(EmcyCode.RPDO_TIMEOUT, f"no valid RPDO for {self.syncs_without_rpdo} SYNC periods")

    def check_overspeed(self, velocity_counts_per_s: int) -> None:
        """The exact check, for a velocity at or above :attr:`overspeed_counts_per_s`."""
        v = self._values
        rpm = abs(velocity_counts_per_s) * 60.0 * int(v[MOTOR_REVOLUTIONS]) / int(v[ENCODER_INCREMENTS])
        limit_rpm = int(v[(PROTECTION, 4)])
        if rpm > limit_rpm:
            self._fault(EmcyCode.VELOCITY_CONTROLLER, f"overspeed {rpm:.0f} rpm > {limit_rpm} rpm")

    def check_sync(self, now: float) -> None:
        """The SYNC watchdog, in operation enabled."""
        if self.sync_armed:
            timeout = self.sync_timeout_s()
            if timeout and now - self.last_sync_s > timeout:
                self._fault(EmcyCode.SYNC_CONTROLLER, f"no SYNC for {(now - self.last_sync_s) * 1e3:.0f} ms")

    def link_lost(self, state_machine) -> None:
        """NMT left OPERATIONAL with the power stage on: the abort connection option 0x2100:05."""
        action = int(self._values[(PROTECTION, 5)])
        if action == 1:
            self._fault(EmcyCode.COMMUNICATION, "NMT left OPERATIONAL while the drive was enabled")
        elif action == 2:
            state_machine.set_state(State.SWITCH_ON_DISABLED)
        elif action == 3:
            state_machine.set_state(State.QUICK_STOP_ACTIVE)

    def sync_timeout_s(self) -> float:
        """The SYNC-loss watchdog time (0 = off)."""
        v = self._values
        if self.lockstep:
            return int(v[(PROTECTION, 3)]) * 1e-3
        return int(v[(PROTECTION, 2)]) * int(v[CYCLE_PERIOD_US]) * 1e-6

    def refresh_limits(self) -> bool:
        """Re-derive the overspeed threshold from its objects; True when it changed."""
        v = self._values
        try:
            limit_rpm = int(v[(PROTECTION, 4)])
            counts_per_rev = int(v[ENCODER_INCREMENTS]) / (int(v[MOTOR_REVOLUTIONS]) or 1)
            # The exact check (in rpm) runs only above 99.9 % of the limit in counts/s: the
            # margin covers the rounding of this conversion.
            threshold = 0.999 * limit_rpm * counts_per_rev / 60.0
        except (KeyError, ZeroDivisionError):
            threshold = 0.0  # always run the exact check
        if threshold == self.overspeed_counts_per_s:
            return False
        self.overspeed_counts_per_s = threshold
        return True
