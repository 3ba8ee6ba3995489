"""Four CiA 402 drives on one to four python-can buses as a hardware interface.

Life cycle (ros2_control's): ``configure`` finds the drives (boot-up/heartbeat), checks they
are CiA 402 servo drives, writes the cycle period, the heartbeat, mode 10 and the PDO mapping
over SDO, and starts them (NMT); ``activate`` walks the state machine to operation enabled
with zero torque; ``deactivate`` commands zero torque and disables them. The cyclic exchange
is the driver's lean path: ``read`` sends SYNC and collects the four TPDO2, ``write`` sends the
four RPDO1. Units go through :class:`~rt_controller.hardware.base.JointScaling`, the same
conversions as the in-process simulation.

With several buses (a channel per drive group) there is one driver per bus: each cycle sends
the SYNC on every bus first, then collects every bus's feedback, so all drives sample at
(nearly) the same instant; joint j is node ``node_ids[j]`` wherever it is.
"""

from __future__ import annotations

import numpy as np

from drivers.cia402.errors import DriveError
from drivers.cia402.master import Cia402Master
from drivers.cia402.setup import DriveSetup
from rt_controller.hardware.base import HardwareInterface, JointScaling


class DeactivateError(DriveError):
    """The drives could not all be confirmed disabled at the end of a run."""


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
        groups=None,
        pdo_format: str = "classic",
    ):
        """``bus``: one python-can bus, or a list of them with ``groups`` (the node ids on
        each, default: the joints split evenly in order). ``torque_off``: commissioning; the
        drives are configured and started but never enabled, and no command frame (RPDO) is
        ever sent: only SYNC, to read the encoders. ``pdo_format``: the frames of the cyclic
        exchange, ``classic``, ``fd`` or ``fd-brs`` (CAN FD with bit-rate switching)."""
        buses = list(bus) if isinstance(bus, (list, tuple)) else [bus]
        node_ids = tuple(node_ids)
        if groups is None:
            from drivers.bus_budget import split_nodes

            groups = split_nodes(node_ids, len(buses)) if len(buses) > 1 else [node_ids]
        groups = [tuple(g) for g in groups]
        if len(groups) != len(buses):
            raise ValueError(f"{len(buses)} buses but {len(groups)} drive groups")
        if sorted(n for g in groups for n in g) != sorted(node_ids):
            raise ValueError(f"the drive groups {groups} must hold each of the nodes {list(node_ids)} once")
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
        self.masters = [Cia402Master(b, g, setup=self.setup, feedback_timeout_s=feedback_timeout_s, pdo_format=pdo_format)
                        for b, g in zip(buses, groups)]
        self.master = self.masters[0]
        self.groups = groups
        # joint j <- (master, index in that master's arrays)
        where = {n: (gi, i) for gi, g in enumerate(groups) for i, n in enumerate(g)}
        self._joint_src = [where[n] for n in node_ids]
        self._single = len(self.masters) == 1 and groups[0] == node_ids
        self.position_counts = np.zeros(len(node_ids), dtype=np.int64)
        self.velocity_counts_per_s = np.zeros(len(node_ids), dtype=np.int64)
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
        self.discovered = {}
        for m in self.masters:
            self.discovered.update(m.discover(self.discover_timeout_s))
        for m in self.masters:
            m.configure()
        for m in self.masters:
            m.start()

    def activate(self) -> None:
        if self.torque_off:
            return  # commissioning: never enable
        from drivers.cia402.statemachine import State, decode_state

        for m in self.masters:
            m.refresh_statuswords()
            if any(decode_state(int(s)) in (State.FAULT, State.FAULT_REACTION_ACTIVE) for s in m.statusword):
                m.fault_reset()
        for m in self.masters:
            m.enable()
        self.active = True

    def deactivate(self) -> None:
        """Zero torque, disable, NMT pre-operational, on every bus; best effort on a failing bus
        (the drives' own watchdogs fault them if the bus is gone).

        :raises DeactivateError: when a drive could not be confirmed disabled or stopped (after
            trying every step on every bus), so the caller never reports drives disabled that
            are not.
        """
        self.active = False
        # The disable steps cycle back to back, not on the control period: on a physical bus
        # the SYNC then waits behind the RPDOs just sent, longer than a period's deadline
        # (1055 us for a 1250 us period at 800 Hz on 1 Mbit/s classic CAN).
        self.enter_cyclic(self.slow_feedback_timeout_s)
        failures = []
        for m in self.masters:
            if not self.torque_off:
                try:
                    # disable() zeroes the torque and sends it with each step's controlword; no
                    # extra write first: with the last cycle's RPDOs still queued it would put 13
                    # frames in a SocketCAN queue of 10 (txqueuelen), and the SYNC among the lost
                    m.disable()
                except DriveError as exc:
                    failures.append(f"disable nodes {list(m.node_ids)}: {type(exc).__name__}: {exc}")
            try:
                m.stop()
            except DriveError as exc:
                failures.append(f"NMT pre-operational for nodes {list(m.node_ids)}: {type(exc).__name__}: {exc}")
        if failures:
            raise DeactivateError("; ".join(failures) + " (a drive still enabled faults on leaving NMT "
                                  "OPERATIONAL or by its SYNC watchdog)")

    # -- cyclic ---------------------------------------------------------------------------
    def trigger(self) -> None:
        # The SYNC leaves at the start of read(): the driver sends it and then collects.
        pass

    def read(self):
        if self._single:
            m = self.master
            m.read()
            self.scaling.to_joint(m.position_counts, m.velocity_counts_per_s, self.q, self.q_dot)
            return self.q, self.q_dot
        for m in self.masters:
            m.send_sync()
        try:
            for m in self.masters:
                m.collect()
        finally:
            self._gather()
        self.scaling.to_joint(self.position_counts, self.velocity_counts_per_s, self.q, self.q_dot)
        return self.q, self.q_dot

    def _gather(self) -> None:
        pos, vel, masters = self.position_counts, self.velocity_counts_per_s, self.masters
        for j, (g, i) in enumerate(self._joint_src):
            pos[j] = masters[g].position_counts[i]
            vel[j] = masters[g].velocity_counts_per_s[i]

    def counts(self) -> np.ndarray:
        """The last encoder positions [counts], in joint order."""
        if self._single:
            return self.master.position_counts.copy()
        self._gather()
        return self.position_counts.copy()

    def held(self):
        """The last feedback received (after a FeedbackTimeout: the joints that answered are
        fresh, the others keep their previous values)."""
        if self._single:
            m = self.master
            self.scaling.to_joint(m.position_counts, m.velocity_counts_per_s, self.q, self.q_dot)
        else:
            self._gather()
            self.scaling.to_joint(self.position_counts, self.velocity_counts_per_s, self.q, self.q_dot)
        return self.q, self.q_dot

    def warm_up(self) -> None:
        """The unit conversions of the cyclic path, once (numba loads them on first call)."""
        self.scaling.to_wire(np.zeros(len(self.q)), np.zeros(len(self.q), dtype=np.int64))

    def enter_cyclic(self, feedback_timeout_s: float) -> None:
        """Switch to the cyclic deadline (after the slow configuration and enable steps)."""
        for m in self.masters:
            m.feedback_timeout_s = feedback_timeout_s

    def write(self, torque_nm) -> None:
        if self.torque_off:
            return  # commissioning: no RPDO, ever
        self.scaling.to_wire(torque_nm, self.torque_unm)
        if self._single:
            self.master.write(self.torque_unm)
        else:
            tq = self.torque_unm
            for j, (g, i) in enumerate(self._joint_src):
                self.masters[g].torque_unm[i] = tq[j]
            for m in self.masters:
                m.write()
        self.command_frames_sent += len(self.torque_unm)

    def counters(self) -> dict:
        """The drivers' counters, summed over the buses."""
        total: dict = {}
        for m in self.masters:
            for k, v in m.counters.to_dict().items():
                total[k] = total.get(k, 0) + v
        return total

    def close(self) -> None:
        for m in self.masters:
            m.close()
