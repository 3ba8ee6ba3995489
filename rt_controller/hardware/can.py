"""Four CiA 402 drives on a python-can bus as a hardware interface.

Life cycle (ros2_control's): ``configure`` finds the drives (boot-up/heartbeat), checks they
are CiA 402 servo drives, writes the cycle period, the heartbeat, mode 10 and the PDO mapping
over SDO, and starts them (NMT); ``activate`` walks the state machine to operation enabled
with zero torque; ``deactivate`` commands zero torque and disables them. The cyclic exchange
is the driver's lean path: ``read`` sends SYNC and collects the four TPDO2, ``write`` sends the
four RPDO1. Units go through :class:`~rt_controller.hardware.base.JointScaling`, the same
conversions as the in-process simulation.
"""

from __future__ import annotations

import numpy as np

from drivers.cia402.errors import DriveError
from drivers.cia402.master import Cia402Master
from drivers.cia402.setup import DriveSetup
from rt_controller.hardware.base import HardwareInterface, JointScaling


class CanHardware(HardwareInterface):
    def __init__(
        self,
        bus,
        scaling: JointScaling,
        rate_hz: float,
        node_ids=(1, 2, 3, 4),
        lockstep: bool = True,
        feedback_timeout_s: float | None = None,
        discover_timeout_s: float = 10.0,
        heartbeat_ms: int = 100,
        sync_watchdog_periods: int = 10,
        torque_off: bool = False,
    ):
        """``torque_off``: commissioning; the drives are configured and started but never
        enabled, and no command frame (RPDO) is ever sent: only SYNC, to read the encoders."""
        period_us = int(round(1e6 / rate_hz))
        # The drives fault without a SYNC for this many nominal periods (their protection
        # against a dead controller); 10 periods = 1 ms at 10 kHz, as a drive ships.
        self.setup = DriveSetup(cycle_period_us=period_us, heartbeat_ms=heartbeat_ms, sync_watchdog_periods=int(sync_watchdog_periods))
        if feedback_timeout_s is None:
            # Generous while configuring and enabling (and for every cycle in lock-step, where
            # the emulator answers when it has integrated). A real-time run switches to a
            # deadline of about a period with enter_cyclic() once the drives are enabled.
            feedback_timeout_s = 1.0 if lockstep else 0.5
        self.slow_feedback_timeout_s = feedback_timeout_s
        self.master = Cia402Master(bus, node_ids, setup=self.setup, feedback_timeout_s=feedback_timeout_s)
        self.scaling = scaling
        self.discover_timeout_s = discover_timeout_s
        self.q = np.zeros(len(node_ids))
        self.q_dot = np.zeros(len(node_ids))
        self.torque_unm = np.zeros(len(node_ids), dtype=np.int64)
        self.discovered: dict = {}
        self.active = False
        self.torque_off = torque_off
        self.command_frames_sent = 0  # RPDOs handed to the bus by write()

    # -- life cycle ---------------------------------------------------------------------
    def configure(self) -> None:
        self.discovered = self.master.discover(self.discover_timeout_s)
        self.master.configure()
        self.master.start()

    def activate(self) -> None:
        if self.torque_off:
            return  # commissioning: never enable
        m = self.master
        m.refresh_statuswords()
        from drivers.cia402.statemachine import State, decode_state

        if any(decode_state(int(s)) in (State.FAULT, State.FAULT_REACTION_ACTIVE) for s in m.statusword):
            m.fault_reset()
        m.enable()
        self.active = True

    def deactivate(self) -> None:
        """Zero torque, then disable; best effort on a failing bus (the drives' own watchdogs
        fault them if the bus is gone)."""
        self.active = False
        m = self.master
        if self.torque_off:
            try:
                m.stop()
            except DriveError:
                pass
            return
        try:
            self.torque_unm[:] = 0
            m.write(self.torque_unm)
            m.disable()
        except DriveError:
            pass
        try:
            m.stop()
        except DriveError:
            pass

    # -- cyclic ---------------------------------------------------------------------------
    def trigger(self) -> None:
        # The SYNC leaves at the start of read(): the driver sends it and then collects.
        pass

    def read(self):
        m = self.master
        m.read()
        self.scaling.to_joint(m.position_counts, m.velocity_counts_per_s, self.q, self.q_dot)
        return self.q, self.q_dot

    def held(self):
        """The last feedback received (after a FeedbackTimeout: the joints that answered are
        fresh, the others keep their previous values)."""
        m = self.master
        self.scaling.to_joint(m.position_counts, m.velocity_counts_per_s, self.q, self.q_dot)
        return self.q, self.q_dot

    def warm_up(self) -> None:
        """The unit conversions of the cyclic path, once (numba loads them on first call)."""
        self.scaling.to_wire(np.zeros(len(self.q)), np.zeros(len(self.q), dtype=np.int64))

    def enter_cyclic(self, feedback_timeout_s: float) -> None:
        """Switch to the cyclic deadline (after the slow configuration and enable steps)."""
        self.master.feedback_timeout_s = feedback_timeout_s

    def write(self, torque_nm) -> None:
        if self.torque_off:
            return  # commissioning: no RPDO, ever
        self.scaling.to_wire(torque_nm, self.torque_unm)
        self.master.write(self.torque_unm)
        self.command_frames_sent += len(self.torque_unm)

    def close(self) -> None:
        self.master.close()
