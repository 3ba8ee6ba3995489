"""Bus budget: frame lengths against hand-computed numbers, the cycle, fits, the CLI.

The hand computations follow ISO 11898-1 field by field (the layout the Linux kernel's
can/length.h encodes); worst-case stuffing of an n-bit stream adds (n - 1) // 4 bits.
"""

from __future__ import annotations

import json

import pytest

from drivers import can_frames as cf
from drivers.bus_budget import (
    BitTiming,
    BusBudgetError,
    CycleConfig,
    FrameSpec,
    PeriodicFrame,
    budget_bus,
    check_cycle_fits,
    cia402_cycle_frames,
    plan_cycle,
    split_nodes,
)
from user_errors import UserError
from edcal.cli import main

# ---------------------------------------------------------------- classic CAN lengths


def test_classic_standard_8_bytes_is_135_bits_worst_case():
    # SOF 1 + id 11 + RTR + IDE + r0 + DLC 4 = 19, data 64, CRC 15 + delimiter = 16:
    # 99 stuffed bits -> 99 + 98 // 4 = 123; ACK 2 + EOF 7 + intermission 3 -> 135.
    assert cf.frame_bits(8) == 135
    assert cf.frame_bits(8, stuffing=False) == 111
    assert cf.frame_bits(8, intermission=False) == 132


def test_classic_sync_and_rpdo_lengths():
    # 0 bytes: 35 -> 35 + 8 = 43, + 12 = 55.  6 bytes: 83 -> 83 + 20 = 103, + 12 = 115.
    assert cf.frame_bits(0) == 55
    assert cf.frame_bits(6) == 115
    assert cf.frame_bits(1) == 65  # heartbeat: 43 -> 53, + 12


def test_classic_extended_ids():
    # header 39 (SRR, IDE, 18-bit extension, RTR, r1, r0): 8 bytes 119 -> 119 + 29 = 148, + 12 = 160
    assert cf.frame_bits(8, extended=True) == 160
    assert cf.frame_bits(8, extended=True, stuffing=False) == 131
    # 0 bytes: 55 -> 55 + 13 = 68, + 12 = 80
    assert cf.frame_bits(0, extended=True) == 80


def test_kernel_byte_constants():
    assert cf.CAN_FRAME_LEN_MAX == 17
    assert cf.CANFD_FRAME_LEN_MAX == 75
    assert cf.frame_bytes(8, stuffing=True) == 17  # 135 bits
    assert cf.frame_bytes(64, fd=True, extended=True, stuffing=True) == 92  # 736 bits


# ---------------------------------------------------------------- CAN FD lengths

# Standard id: header 22 + 8n stuffed, + CRC field 28 (n <= 16) or 33, + 12.
FD_SFF_WORST_BITS = {
    0: 67,  # 22 -> 27, + 28 + 12
    8: 147,  # 86 -> 107
    12: 187,  # 118 -> 147
    16: 227,  # 150 -> 187
    20: 272,  # 182 -> 227, + 33 + 12
    24: 312,  # 214 -> 267
    32: 392,  # 278 -> 347
    48: 552,  # 406 -> 507
    64: 712,  # 534 -> 667
}


@pytest.mark.parametrize("length, bits", sorted(FD_SFF_WORST_BITS.items()))
def test_canfd_standard_lengths(length, bits):
    assert cf.frame_bits(length, fd=True) == bits


def test_canfd_kernel_table():
    # The four CAN FD rows of the table in the kernel's can_frame_bits() commit.
    assert cf.frame_bits(64, fd=True, stuffing=False) == 579
    assert cf.frame_bits(64, fd=True, extended=True, stuffing=False) == 598
    assert cf.frame_bits(64, fd=True, extended=True) == 736


def test_canfd_pads_to_a_dlc_length():
    assert cf.wire_length(10, fd=True) == 12
    assert cf.frame_bits(10, fd=True) == FD_SFF_WORST_BITS[12]
    assert cf.frame_bits(17, fd=True) == FD_SFF_WORST_BITS[20]
    assert [cf.canfd_len2dlc(n) for n in (8, 9, 12, 13, 33, 64)] == [8, 9, 9, 10, 14, 15]
    assert cf.canfd_dlc2len(15) == 64


def test_lengths_out_of_range_are_refused():
    with pytest.raises(ValueError, match="0..8"):
        cf.frame_bits(9)
    with pytest.raises(ValueError, match="0..64"):
        cf.frame_bits(65, fd=True)


# ---------------------------------------------------------------- BRS split


def test_brs_split_standard_id():
    # Nominal: SOF + id 11 + RRS + IDE + FDF + res + BRS = 17 bits, 4 worst-case stuff bits,
    # then CRC delimiter 1 + ACK 2 + EOF 7 + intermission 3: 34 bits.
    bits = cf.frame_phase_bits(8, fd=True, brs=True)
    assert bits.nominal == 34
    assert bits.data == 147 - 34
    assert bits.total == cf.frame_bits(8, fd=True)
    t = cf.frame_time_s(8, BitTiming(1_000_000, 5_000_000), fd=True, brs=True)
    assert t == pytest.approx(34e-6 + 113 / 5e6, rel=1e-12)  # 56.6 us


def test_brs_split_extended_id():
    # Nominal: 36 arbitration bits (+ SRR and the 18-bit extension) + 8 stuff bits + 13.
    bits = cf.frame_phase_bits(64, fd=True, brs=True, extended=True)
    assert bits.nominal == 57
    assert bits.total == 736


def test_without_brs_every_bit_is_nominal():
    bits = cf.frame_phase_bits(8, fd=True, brs=False)
    assert (bits.nominal, bits.data) == (147, 0)
    assert cf.frame_time_s(8, BitTiming(1_000_000, 8_000_000), fd=True) == pytest.approx(147e-6)
    with pytest.raises(ValueError, match="BRS"):
        cf.frame_phase_bits(8, fd=False, brs=True)


def test_bit_timing_validation():
    with pytest.raises(ValueError):
        BitTiming(0)
    with pytest.raises(ValueError, match="at least"):
        BitTiming(1_000_000, 500_000)


# ---------------------------------------------------------------- one cycle


def test_default_cycle_on_one_classic_bus():
    budget = plan_cycle(CycleConfig(rate_hz=900.0))
    (bus,) = budget.buses
    # SYNC 55 + 4 x TPDO2 135 + 4 x RPDO1 115 = 1055 bits = 1055 us at 1 Mbit/s, exactly.
    assert [f.bits.total for f in bus.frames] == [55] + [135] * 4 + [115] * 4
    assert bus.cycle_time_s == pytest.approx(1.055e-3, rel=1e-12)
    assert bus.max_rate_hz == pytest.approx(1 / 1.055e-3, rel=1e-12)
    # The design quotes these rounded. "About 1.06 ms": the exact 1.055 ms sits on the
    # rounding boundary of that last digit, so allow one unit of it (0.01 ms). "At most
    # about 950 Hz": 947.9 Hz is within half a unit of the last quoted digit (5 Hz).
    assert abs(bus.cycle_time_s - 1.06e-3) <= 0.01e-3
    assert abs(bus.max_rate_hz - 950.0) <= 5.0
    assert bus.fits and budget.fits
    assert bus.load == pytest.approx(900 * 1.055e-3)


def test_fits_at_the_boundary():
    assert plan_cycle(CycleConfig(rate_hz=947.0)).fits
    not_fitting = plan_cycle(CycleConfig(rate_hz=948.0))
    assert not not_fitting.fits
    assert any("longer than" in r for r in not_fitting.buses[0].reasons)


def test_idle_reserve_and_load_limit():
    # 1055 us + 60 us reserve > 1111 us period at 900 Hz
    assert not plan_cycle(CycleConfig(rate_hz=900.0, idle_s=60e-6)).fits
    assert plan_cycle(CycleConfig(rate_hz=850.0, idle_s=60e-6)).fits
    limited = plan_cycle(CycleConfig(rate_hz=900.0, max_load=0.8))
    assert not limited.fits
    assert limited.max_rate_hz == pytest.approx(0.8 / 1.055e-3)
    assert any("exceeds" in r for r in limited.buses[0].reasons)


def test_heartbeats_add_average_load():
    # 4 heartbeats of 65 us every 10 ms: 2.6 % of the bus.
    assert plan_cycle(CycleConfig(rate_hz=930.0)).fits
    budget = plan_cycle(CycleConfig(rate_hz=930.0, heartbeat_period_s=0.010))
    bus = budget.buses[0]
    assert bus.periodic_load == pytest.approx(4 * 65e-6 / 0.010)
    assert bus.cycle_time_s == pytest.approx(1.055e-3)  # heartbeats are not cyclic frames
    assert bus.max_rate_hz == pytest.approx((1 - 0.026) / 1.055e-3)
    assert not budget.fits  # 98.1 % + 2.6 % > 100 %
    assert any("exceeds" in r for r in bus.reasons)


def test_split_nodes_evenly():
    assert split_nodes((1, 2, 3, 4), 1) == [(1, 2, 3, 4)]
    assert split_nodes((1, 2, 3, 4), 2) == [(1, 2), (3, 4)]
    assert split_nodes((1, 2, 3, 4), 3) == [(1, 2), (3,), (4,)]
    assert split_nodes((1, 2, 3, 4), 4) == [(1,), (2,), (3,), (4,)]
    with pytest.raises(ValueError, match="at most one bus per drive"):
        split_nodes((1, 2, 3, 4), 5)


def test_several_buses_each_carry_a_sync():
    budget = plan_cycle(CycleConfig(n_buses=3, rate_hz=1000.0))
    assert [b.nodes for b in budget.buses] == [(1, 2), (3,), (4,)]
    for bus in budget.buses:
        assert bus.frames[0].spec.name == "SYNC"
    assert budget.buses[0].cycle_time_s == pytest.approx((55 + 2 * 135 + 2 * 115) * 1e-6)
    assert budget.buses[2].cycle_time_s == pytest.approx((55 + 135 + 115) * 1e-6)
    assert budget.cycle_time_s == budget.buses[0].cycle_time_s  # the slowest bus
    assert budget.max_rate_hz == budget.buses[0].max_rate_hz


def test_canfd_buses_at_10_khz():
    fd5 = BitTiming(1_000_000, 5_000_000)
    one = plan_cycle(CycleConfig(fd=True, brs=True, timing=fd5))
    # SYNC 34 + 33/5, TPDO2 34 + 113/5, RPDO1 34 + 93/5 [us]
    sync, tpdo, rpdo = 34 + 33 / 5, 34 + 113 / 5, 34 + 93 / 5
    assert one.cycle_time_s == pytest.approx((sync + 4 * tpdo + 4 * rpdo) * 1e-6)
    four = plan_cycle(CycleConfig(fd=True, brs=True, timing=fd5, n_buses=4))
    assert four.cycle_time_s == pytest.approx((sync + tpdo + rpdo) * 1e-6)
    # 102 nominal bits per bus (3 frames x 34) already exceed a 100 us period at 1 Mbit/s:
    # even one drive per bus at 8 Mbit/s data does not carry 10 kHz with a SYNC per bus.
    fd8 = plan_cycle(CycleConfig(fd=True, brs=True, timing=BitTiming(1_000_000, 8_000_000), n_buses=4))
    assert not fd8.fits
    assert 7000 < fd8.max_rate_hz < 8000
    no_sync = plan_cycle(CycleConfig(fd=True, brs=True, timing=BitTiming(1_000_000, 8_000_000), n_buses=4,
                                     sync=False))
    assert no_sync.fits


def test_actual_pdo_lengths_from_the_configuration():
    frames = cia402_cycle_frames((1,), rpdo_len=4, tpdo_len=6)
    assert [(f.name, f.can_id, f.length) for f in frames] == [
        ("SYNC", 0x080, 0), ("TPDO2 node 1", 0x281, 6), ("RPDO1 node 1", 0x201, 4)]
    bus = budget_bus(frames, BitTiming(), 1000.0)
    assert bus.cycle_bits == 55 + 115 + cf.frame_bits(4)


def test_custom_frames_and_periodic_frames():
    frames = [FrameSpec("command", 0x18FF0001, 8, extended=True)]
    bus = budget_bus(frames, BitTiming(500_000), 100.0,
                     periodic=[PeriodicFrame(FrameSpec("hb", 0x701, 1), 0.5)])
    assert bus.cycle_time_s == pytest.approx(160 / 500_000)
    assert bus.periodic_load == pytest.approx(65 / 500_000 / 0.5)


def test_frame_spec_validation():
    with pytest.raises(ValueError, match="11-bit"):
        FrameSpec("x", 0x800, 0)
    with pytest.raises(ValueError, match="BRS"):
        FrameSpec("x", 0x100, 8, brs=True)
    with pytest.raises(ValueError, match="0..8"):
        FrameSpec("x", 0x100, 12)
    FrameSpec("x", 0x800, 0, extended=True)
    FrameSpec("x", 0x100, 12, fd=True)


def test_plan_cycle_refuses_impossible_configurations():
    with pytest.raises(BusBudgetError, match="data bit rate"):
        plan_cycle(CycleConfig(fd=True, brs=True))
    with pytest.raises(BusBudgetError, match="needs CAN FD"):
        plan_cycle(CycleConfig(brs=True, timing=BitTiming(1_000_000, 5_000_000)))
    with pytest.raises(BusBudgetError):
        plan_cycle(CycleConfig(n_buses=5))


def test_check_cycle_fits():
    ok = plan_cycle(CycleConfig(rate_hz=500.0))
    assert check_cycle_fits(ok) is ok
    bad = plan_cycle(CycleConfig(rate_hz=10_000.0))
    with pytest.raises(BusBudgetError) as info:
        check_cycle_fits(bad)
    assert isinstance(info.value, UserError)
    assert "948 Hz" in str(info.value)
    assert check_cycle_fits(bad, force=True) is bad


def test_frame_times_add_up_to_the_cycle():
    timing = BitTiming(1_000_000, 5_000_000)
    budget = plan_cycle(CycleConfig(fd=True, brs=True, timing=timing))
    bus = budget.buses[0]
    total = sum(cf.frame_time_s(f.spec.length, timing, fd=True, brs=True) for f in bus.frames)
    assert bus.cycle_time_s == pytest.approx(total)


# ---------------------------------------------------------------- CLI


def _json(capsys, argv):
    code = main(argv)
    return code, json.loads(capsys.readouterr().out)


def test_cli_json_keys(capsys):
    code, doc = _json(capsys, ["bus-budget", "--json"])
    assert code == 1  # 10 kHz does not fit one classic bus
    assert doc["fits"] is False
    assert doc["inputs"]["rate_hz"] == 10_000.0 and doc["inputs"]["buses"] == 1
    (bus,) = doc["buses"]
    assert {"frames", "cycle_time_us", "load_pct", "max_rate_hz", "fits"} <= bus.keys()
    assert bus["cycle_time_us"] == pytest.approx(1055.0)
    first = bus["frames"][0]
    assert {"name", "id", "dlc", "len", "bits", "time_us"} <= first.keys()
    assert (first["name"], first["id"], first["bits"]) == ("SYNC", 0x080, 55)


def test_cli_fd_four_buses(capsys):
    code, doc = _json(capsys, ["bus-budget", "--json", "--fd", "--data-bitrate", "8M", "--buses", "4",
                               "--rate", "5000"])
    assert code == 0 and doc["fits"] is True
    assert doc["inputs"]["brs"] is True and doc["inputs"]["data_bitrate"] == 8_000_000
    assert len(doc["buses"]) == 4
    assert all(len(b["frames"]) == 3 for b in doc["buses"])


def test_cli_table(capsys):
    assert main(["bus-budget", "--rate", "900"]) == 0
    out = capsys.readouterr().out
    assert "can0" in out and "1055" in out and "fits" in out


def test_cli_compare(capsys):
    code, doc = _json(capsys, ["bus-budget", "--compare", "--json"])
    assert code == 0
    labels = {(c["label"], c["buses"]) for c in doc["configurations"]}
    assert ("classic 1M", 1) in labels and ("FD 1M/8M BRS", 4) in labels


@pytest.mark.parametrize("argv, message", [
    (["--brs"], "--brs needs --fd"),
    (["--data-bitrate", "5M"], "--data-bitrate needs --fd"),
    (["--fd", "--data-bitrate", "500k"], "below the nominal"),
    (["--buses", "5"], "--buses 5"),
    (["--rpdo-len", "12"], "use --fd"),
])
def test_cli_bad_input(capsys, argv, message):
    assert main(["bus-budget", *argv]) == 2
    assert message in capsys.readouterr().err


def test_cli_bad_bitrate(capsys):
    with pytest.raises(SystemExit) as info:
        main(["bus-budget", "--bitrate", "fast"])
    assert info.value.code == 2
    assert "not a bit rate" in capsys.readouterr().err


def test_frame_time_table_matches_frame_time():
    timing = BitTiming(1_000_000, 5_000_000)
    table = cf.frame_time_table(timing, fd=True, brs=True)
    assert len(table) == 65
    assert table[8] == pytest.approx(56.6e-6)
    assert table[10] == table[12]  # padded to the DLC length
    assert cf.frame_time_table(BitTiming())[8] == pytest.approx(135e-6)
