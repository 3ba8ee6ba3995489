"""Where a :class:`~plant_emulator.faults.FaultPlan` acts on the emulator.

The plan decides (:mod:`plant_emulator.faults`); :class:`FaultHooks` carries its decisions out
on the emulator's parts: a received frame dropped, a joint's encoder frozen, a drive faulted,
the frames of a SYNC corrupted, dropped or held back, the power lost. The flags it computes
once (:attr:`FaultHooks.rx_plain`, :attr:`FaultHooks.sync_plain`, ...) let the receive loop and
the SYNC path skip every hook when the plan does not need it, so a run without injections pays
nothing.
"""

from __future__ import annotations

import os
from collections import deque
from typing import Callable

from plant_emulator.faults import FaultPlan, SyncActions
from plant_emulator.transmit import Frames, Transmitter


class FaultHooks:
    """The injections of ``plan`` (None: none) on ``nodes``.

    :param clock: the plant clock (:mod:`plant_emulator.plant_clock`): the time injections are
        scheduled in.
    :param wall: the wall clock (a frame sent outside a SYNC meets the plan at its time).
    :param exit: what an injected power loss calls with the exit status (``os._exit``).
    :param stop: ``stop(reason)`` asks the emulator's loop to return.
    :param wake: ``wake(t)``: the emulator's loop must run its service by ``t`` (held frames).
    """

    def __init__(self, plan: FaultPlan | None, *, nodes, report, clock, wall: Callable[[], float],
                 transmitter: Transmitter, exit: Callable[[int], None], stop: Callable[[str], None],
                 wake: Callable[[float], None]):
        self.plan = plan if plan else None
        plan = self.plan
        self.nodes = nodes
        self._index_of = {node.node_id: i for i, node in enumerate(nodes)}
        self._report = report
        self._clock = clock
        self._wall = wall
        self._tx = transmitter
        self._exit = exit
        self._stop = stop
        self._wake = wake
        #: node index -> frozen position [counts]
        self.frozen: dict[int, int] = {}
        #: frames of delayed SYNCs: (release time, frames), in release order
        self.held: deque[tuple[float, Frames]] = deque()
        #: Received frames need no look by the plan (the receive loop may take its shortcut).
        self.rx_plain = plan is None or not plan.drops_received
        #: Nor do the SYNCs and what they send (the fused feedback may be used).
        self.sync_plain = plan is None or not (plan.acts_at_sync or plan.acts_on_sent)
        self.at_sync_active = plan is not None and plan.acts_at_sync
        self.on_sent = plan is not None and plan.acts_on_sent
        self.between_syncs_active = plan is not None and plan.acts_between_syncs
        if self.on_sent:
            transmitter.outgoing = self._outgoing_now

    # ------------------------------------------------------------------ received frames

    def drop_received(self, cob_id: int, now: float) -> bool:
        """Whether the plan drops this received frame (counted)."""
        r = self._report
        if self.plan.drop_received(cob_id, r.syncs, self._clock.fault_time(now)):
            r.frames_dropped_received += 1
            return True
        return False

    # ------------------------------------------------------------------ SYNC

    def at_sync(self, k: int, now: float, pos: list[int], vel: list[int]) -> SyncActions | None:
        """What SYNC ``k`` must do, its encoder actions done on ``pos``/``vel``: power loss,
        freezing (the drive faults of the result come later, with the bookkeeping, as a
        drive's own would)."""
        acts = None
        if self.at_sync_active:
            acts = self.plan.at_sync(k, self._clock.fault_time(now))
            if acts is not None:
                if acts.die is not None:
                    self.power_loss(acts.die)
                else:
                    for inj in acts.freeze:
                        self.frozen[inj.joint] = pos[inj.joint]
                    for inj in acts.thaw:
                        self.frozen.pop(inj.joint, None)
        if self.frozen:
            for i, p in self.frozen.items():
                pos[i] = p
                vel[i] = 0
        return acts

    def injected(self, acts: SyncActions | None) -> bool:
        """Whether the frames of a SYNC meet the plan before they go out."""
        return acts is not None or self.on_sent

    def apply_faults(self, acts: SyncActions, now: float) -> None:
        for inj in acts.faults:
            self.apply_injection(inj, now)

    def apply_injection(self, inj, now: float) -> None:
        """A drive fault or power loss (at a SYNC or, in real time, between SYNCs)."""
        if inj.kind == "die":
            self.power_loss(inj)
            return
        node = self.nodes[self._index_of[inj.node]]
        node.inject_fault(inj.code, f"injected fault ({inj.spec})")

    def between_syncs(self, now: float) -> None:
        """Real time: time-triggered drive faults and power losses due at ``now``."""
        for inj in self.plan.due_between_syncs(self._clock.fault_time(now)):
            self.apply_injection(inj, now)

    def power_loss(self, inj) -> None:
        tx = self._tx
        tx.dead = True
        tx.batch = None
        self.held.clear()
        try:
            os.write(2, f"emulate: injected power loss ({inj.spec}): exiting with status {inj.status}, "
                        "no goodbye frames\n".encode())
        except OSError:
            pass
        self._exit(inj.status)
        # Only reached when ``exit`` returns (tests): the drives stay silent from now on.
        self._stop(f"power loss injected ({inj.spec})")

    # ------------------------------------------------------------------ sent frames

    def flush(self, batch: Frames, acts: SyncActions | None, k: int, now: float) -> None:
        """The frames of SYNC ``k`` through the plan: corrupted, dropped, held back or sent."""
        corrupt = []
        if acts is not None:
            for inj in acts.corrupt:
                nodes = self.nodes if inj.node is None else [self.nodes[self._index_of[inj.node]]]
                ids = frozenset(cob_id for node in nodes for cob_id in node.sync_tpdo_ids())
                corrupt.append((inj, ids))
        t = self._clock.fault_time(now)
        before = sum(i.frames for i, _ in corrupt)
        sent = self.plan.outgoing(batch, k, t, corrupt)
        r = self._report
        r.frames_corrupted += sum(i.frames for i, _ in corrupt) - before
        r.frames_dropped_sent += len(batch) - len(sent)
        if acts is not None and acts.delay is not None and sent:
            acts.delay.note(t, len(sent))
            r.syncs_delayed += 1
            release = now + acts.delay.delay_s
            self.held.append((release, sent))
            self._wake(release)
            return
        if sent:
            self._tx.transmit(sent)

    def release_due(self, now: float) -> None:
        """Send the held frames due by ``now``."""
        held = self.held
        while held and now >= held[0][0]:
            self._tx.transmit(held.popleft()[1])

    def _outgoing_now(self, frames: Frames) -> Frames:
        """A frame sent outside a SYNC (heartbeat, SDO, EMCY) through the plan's drops."""
        r = self._report
        sent = self.plan.outgoing(frames, r.syncs, self._clock.fault_time(self._wall()))
        r.frames_dropped_sent += len(frames) - len(sent)
        return sent
