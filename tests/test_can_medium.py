"""The modelled CAN wire (plant_emulator.bus_timing.medium): wire times, one frame at a time, arbitration by
identifier, first in first out per transmitter, full queues dropping, against hand-computed
frame times (worst-case stuffing, kernel can/length.h: SYNC 55 bits, a 6-byte RPDO1 115 bits, an
8-byte TPDO2 135 bits, each with its 3-bit intermission)."""

from __future__ import annotations

import pytest

from drivers.can_frames import BitTiming, frame_time_s
from plant_emulator.bus_timing.medium import CanMedium, arbitration_key
from drivers.frame import FLAG_BRS, FLAG_EXTENDED, FLAG_FD, FLAG_REMOTE

US = 1e-6
SYNC_US, RPDO_US, TPDO_US = 55.0, 115.0, 135.0
ONE_MBIT = BitTiming(1_000_000)


def ends(medium: CanMedium) -> list[tuple[float, object]]:
    out = [(round(t / US, 6), p) for t, p in medium.done]
    medium.done.clear()
    return out


def test_hand_computed_frame_times_at_1_mbit():
    m = CanMedium(ONE_MBIT)
    assert m.wire_time_s(0, 0) == pytest.approx(SYNC_US * US)
    assert m.wire_time_s(0, 6) == pytest.approx(RPDO_US * US)
    assert m.wire_time_s(0, 8) == pytest.approx(TPDO_US * US)
    assert m.wire_time_s(FLAG_REMOTE, 8) == pytest.approx(SYNC_US * US)  # a remote frame has no data field
    fd = BitTiming(1_000_000, 8_000_000)
    assert CanMedium(fd).wire_time_s(FLAG_FD | FLAG_BRS, 8) == pytest.approx(frame_time_s(8, fd, fd=True, brs=True))
    assert CanMedium(fd).wire_time_s(FLAG_FD | FLAG_BRS, 8) < 0.5 * TPDO_US * US


def test_a_frame_is_delivered_when_its_last_bit_has_crossed_the_wire():
    m = CanMedium(ONE_MBIT)
    assert m.offer(0.0, "host", 0x080, 0, 0, "sync", group="host")
    m.advance(54 * US)
    assert ends(m) == []
    m.advance(55 * US)
    assert ends(m) == [(55.0, "sync")]
    assert m.next_event() == float("inf")


def test_one_cycle_sync_then_the_tpdos_in_node_order_takes_595_us():
    m = CanMedium(ONE_MBIT)
    m.offer(0.0, "host", 0x080, 0, 0, "SYNC", group="host")
    for node in (4, 2, 3, 1):  # offered in any order: arbitration puts the lowest id first
        m.offer(0.0, f"node {node}", 0x280 + node, 0, 8, f"TPDO2 {node}")
    m.advance(1.0)
    assert ends(m) == [(55.0, "SYNC"), (190.0, "TPDO2 1"), (325.0, "TPDO2 2"), (460.0, "TPDO2 3"),
                       (595.0, "TPDO2 4")]


def test_the_lowest_identifier_waiting_wins_when_the_bus_falls_idle_and_nothing_is_pre_empted():
    m = CanMedium(ONE_MBIT)
    m.offer(0.0, "node 5", 0x285, 0, 8, "0x285")  # starts at once
    m.advance(1 * US)
    m.offer(1 * US, "node 4", 0x284, 0, 8, "0x284")
    m.advance(2 * US)
    m.offer(2 * US, "node 1", 0x281, 0, 8, "0x281")  # later, but a lower id: goes before 0x284
    m.advance(100 * US)
    m.offer(100 * US, "host", 0x080, 0, 0, "SYNC", group="host")  # lowest of all, waits for the wire
    m.advance(1.0)
    assert ends(m) == [(135.0, "0x285"), (190.0, "SYNC"), (325.0, "0x281"), (460.0, "0x284")]


def test_a_start_is_only_decided_for_a_time_already_reached():
    m = CanMedium(ONE_MBIT)
    m.offer(0.0, "node 4", 0x284, 0, 8, "0x284")
    m.advance(0.0)  # 0x284 is on the wire from 0 to 135 us
    m.offer(10 * US, "node 3", 0x283, 0, 8, "0x283")
    m.advance(100 * US)  # the arbitration at 135 us is not decided yet ...
    m.offer(120 * US, "node 1", 0x281, 0, 8, "0x281")  # ... so a lower id offered before it still wins
    m.advance(1.0)
    assert [p for _, p in ends(m)] == ["0x284", "0x281", "0x283"]


def test_each_transmitter_sends_first_in_first_out():
    m = CanMedium(ONE_MBIT)
    # the host queued last cycle's RPDO before this SYNC: the SYNC waits behind it
    m.offer(0.0, "host", 0x201, 0, 6, "RPDO1 1", group="host")
    m.offer(0.0, "host", 0x080, 0, 0, "SYNC", group="host")
    m.advance(1.0)
    assert ends(m) == [(115.0, "RPDO1 1"), (170.0, "SYNC")]


def test_a_full_transmit_queue_drops_and_counts():
    m = CanMedium(ONE_MBIT, queue_limits={"host": 2})
    accepted = [m.offer(0.0, "host", 0x080, 0, 0, k, group="host") for k in range(5)]
    assert accepted == [True, True, False, False, False]
    m.advance(1.0)
    assert [p for _, p in ends(m)] == [0, 1]
    r = m.report()
    assert r.dropped == {"host": 3}
    assert r.frames == 2


def test_queue_limits_are_checked():
    with pytest.raises(ValueError, match="at least 1 frame"):
        CanMedium(ONE_MBIT, queue_limits={"host": 0})


def test_arbitration_order_of_the_identifier_field():
    std_data = arbitration_key(0x123, 0)
    std_remote = arbitration_key(0x123, FLAG_REMOTE)
    ext = arbitration_key(0x123 << 18, FLAG_EXTENDED)
    ext_higher = arbitration_key((0x123 << 18) | 1, FLAG_EXTENDED)
    ext_remote = arbitration_key(0x123 << 18, FLAG_EXTENDED | FLAG_REMOTE)
    assert std_data < std_remote < ext < ext_remote < ext_higher
    assert arbitration_key(0x122 << 18, FLAG_EXTENDED) < std_data  # the base id decides first


def test_a_10_khz_cycle_does_not_fit_1_mbit_the_host_starves_the_drives_and_queues_overflow():
    """SYNC + 4 RPDO1 from the host every 100 us, each drive answering a SYNC with a TPDO2:
    1055 us of wire per 100 us period (docs/deployment.md, section 2). The host's identifiers (0x080,
    0x201..) are all lower than the TPDO2s' (0x281..), and its queue never empties: no
    feedback ever crosses the wire."""
    m = CanMedium(ONE_MBIT, queue_limits={"host": 10})
    period = 100 * US
    through = {"SYNC": 0, "RPDO1": 0, "TPDO2": 0}
    for k in range(200):
        t = k * period
        m.advance(t)
        for t_end, payload in m.done:
            through[payload] += 1
            if payload == "SYNC":
                for node in (1, 2, 3, 4):
                    m.offer(t_end, f"node {node}", 0x280 + node, 0, 8, "TPDO2")
        m.done.clear()
        m.offer(t, "host", 0x080, 0, 0, "SYNC", group="host")
        for node in (1, 2, 3, 4):
            m.offer(t, "host", 0x200 + node, 0, 6, "RPDO1", group="host")
    r = m.report()
    assert through["TPDO2"] == 0
    assert through["SYNC"] + through["RPDO1"] == r.frames
    assert r.dropped["host"] > 500 and r.dropped["nodes"] > 500
    assert 99.0 < r.load_pct <= 100.0
    assert r.wait_us["host"]["p50"] > 500  # a host frame waits behind the ten before it


def test_a_500_hz_cycle_fits_with_room_and_nothing_waits_long():
    m = CanMedium(ONE_MBIT)
    period = 2000 * US
    feedback_done = []
    for k in range(50):
        t = k * period
        m.offer(t, "host", 0x080, 0, 0, "SYNC", group="host")
        m.advance(t + 55 * US)
        assert [p for _, p in m.done] == ["SYNC"]
        m.done.clear()
        for node in (1, 2, 3, 4):
            m.offer(t + 55 * US, f"node {node}", 0x280 + node, 0, 8, "TPDO2")
        m.advance(t + 1000 * US)
        feedback_done.append(m.done[-1][0] - t)
        m.done.clear()
        for node in (1, 2, 3, 4):
            m.offer(t + 1000 * US, "host", 0x200 + node, 0, 6, "RPDO1", group="host")
        m.advance(t + period - 1 * US)
        m.done.clear()
    r = m.report()
    assert r.dropped == {"host": 0, "nodes": 0}
    assert feedback_done == pytest.approx([595 * US] * 50)
    assert r.load_pct == pytest.approx(100 * 1055 / 2000, rel=0.01)


@pytest.mark.parametrize("fd", [False, True])
def test_one_cycle_on_the_modelled_wire_takes_what_the_bus_budget_says(fd):
    """The emulator's wire and `edcal bus-budget` agree on a cycle: the same frame lengths."""
    from drivers.bus_budget import CycleConfig, plan_cycle

    timing = BitTiming(1_000_000, 8_000_000)
    flags = FLAG_FD | FLAG_BRS if fd else 0
    m = CanMedium(timing)
    m.offer(0.0, "host", 0x080, flags, 0, None, group="host")
    for node in (1, 2, 3, 4):
        m.offer(0.0, f"node {node}", 0x280 + node, flags, 8, None)
        m.offer(0.0, "host", 0x200 + node, flags, 6, None, group="host")
    m.advance(1.0)
    budget = plan_cycle(CycleConfig(rate_hz=100.0, timing=timing, fd=fd, brs=fd))
    assert m.report().busy_s == pytest.approx(budget.buses[0].cycle_time_s, rel=1e-12)
    assert m.done[-1][0] == pytest.approx(budget.buses[0].cycle_time_s, rel=1e-12)  # back to back, no idle
