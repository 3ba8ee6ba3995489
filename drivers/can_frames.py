"""Length and wire time of one CAN or CAN FD data frame.

The bit counts follow the Linux kernel's ``include/linux/can/length.h`` (the
``can_frame_bits()`` refactoring of 2023) field for field, so a number computed here
can be compared with what the kernel's CAN drivers and ``can_skb_get_frame_len()``
assume:

===================  ===================================================  =============
part                 fields (ISO 11898-1:2015 names)                      bits
===================  ===================================================  =============
classic header SFF   SOF, base id 11, RTR, IDE, FDF(r0), DLC 4            19
classic header EFF   SOF, base id 11, SRR, IDE, id ext 18, RTR, FDF, r0,  39
                     DLC 4
FD header SFF        SOF, base id 11, RRS, IDE, FDF, res, BRS, ESI, DLC   22
FD header EFF        SOF, base id 11, SRR, IDE, id ext 18, RRS, FDF, res, 41
                     BRS, ESI, DLC
classic CRC field    CRC15, CRC delimiter                                 16
FD CRC17 field       stuff count 4, CRC17, delimiter, 6 fixed stuff bits  28  (len <= 16)
FD CRC21 field       stuff count 4, CRC21, delimiter, 7 fixed stuff bits  33  (len >= 20)
footer               ACK slot, ACK delimiter, EOF 7                       9
intermission         first part of the interframe space                   3
===================  ===================================================  =============

Worst-case dynamic bit stuffing adds one bit per four after the first bit of the
stuffed stream, ``n + (n - 1) // 4`` (kernel ``can_bitstuffing_len``): a sequence whose
polarity changes every four bits forces a stuff bit after bit 5, 9, 13, ... The
stuffed stream is header + data + CRC field for classic CAN, and header + data for
CAN FD, whose CRC field has fixed stuff bits instead (ISO 11898-1:2015 10.5).

With the results: a classic 8-byte standard frame is 135 bits worst case, a 0-byte one
(CANopen SYNC) 55 bits, a 64-byte CAN FD standard frame 712 bits.

Bit-rate switching (CAN FD BRS) splits a frame in two phases. The nominal (arbitration)
rate covers SOF up to and including the BRS bit, and from the CRC delimiter to the end
of the intermission; the data rate covers ESI, DLC, data, stuff count, CRC and the fixed
stuff bits. The standard switches at the sample points of BRS and of the CRC delimiter;
counting both bits wholly at the slower nominal rate, and the worst-case stuff bits of
the arbitration phase at the nominal rate, keeps the time an upper bound (it errs by at
most two data-phase bit fractions).
"""

from __future__ import annotations

from dataclasses import dataclass

# include/uapi/linux/can.h
CAN_MAX_DLEN = 8
CANFD_MAX_DLEN = 64
CAN_SFF_MASK = 0x7FF
CAN_EFF_MASK = 0x1FFFFFFF

# include/linux/can/length.h
CAN_FRAME_HEADER_SFF_BITS = 19
CAN_FRAME_HEADER_EFF_BITS = 39
CANFD_FRAME_HEADER_SFF_BITS = 22
CANFD_FRAME_HEADER_EFF_BITS = 41
CAN_FRAME_CRC_FIELD_BITS = 16
CANFD_FRAME_CRC17_FIELD_BITS = 28
CANFD_FRAME_CRC21_FIELD_BITS = 33
CAN_FRAME_FOOTER_BITS = 9
CAN_INTERMISSION_BITS = 3

# The CAN FD fields sent at the nominal rate before the bit-rate switch: SOF, the
# arbitration field and the control field up to BRS (the header minus ESI and DLC).
_FD_ESI_DLC_BITS = 5
CANFD_ARBITRATION_SFF_BITS = CANFD_FRAME_HEADER_SFF_BITS - _FD_ESI_DLC_BITS  # 17
CANFD_ARBITRATION_EFF_BITS = CANFD_FRAME_HEADER_EFF_BITS - _FD_ESI_DLC_BITS  # 36
_CRC_DELIMITER_BITS = 1

# The payload lengths a CAN FD DLC can express (ISO 11898-1:2015 table 5).
CANFD_LENGTHS = (0, 1, 2, 3, 4, 5, 6, 7, 8, 12, 16, 20, 24, 32, 48, 64)


def _check_length(length: int, *, fd: bool) -> None:
    limit = CANFD_MAX_DLEN if fd else CAN_MAX_DLEN
    if not isinstance(length, int) or isinstance(length, bool) or not 0 <= length <= limit:
        kind = "CAN FD" if fd else "classic CAN"
        raise ValueError(f"a {kind} frame carries 0..{limit} payload bytes, got {length!r}")


def bitstuffing_len(destuffed_len: int) -> int:
    """Worst-case length of a bit stream of ``destuffed_len`` bits after stuffing."""
    if destuffed_len <= 0:
        return 0
    return destuffed_len + (destuffed_len - 1) // 4


def canfd_len2dlc(length: int) -> int:
    """The CAN FD DLC code (0..15) of the smallest frame holding ``length`` bytes."""
    _check_length(length, fd=True)
    for dlc, capacity in enumerate(CANFD_LENGTHS):
        if length <= capacity:
            return dlc
    raise AssertionError("unreachable: length was checked against CANFD_MAX_DLEN")


def canfd_dlc2len(dlc: int) -> int:
    """The payload length of CAN FD DLC code ``dlc`` (0..15)."""
    if not 0 <= dlc <= 15:
        raise ValueError(f"a CAN FD DLC is 0..15, got {dlc}")
    return CANFD_LENGTHS[dlc]


def wire_length(length: int, *, fd: bool) -> int:
    """Payload bytes actually sent: a CAN FD frame is padded up to a DLC length."""
    _check_length(length, fd=fd)
    return CANFD_LENGTHS[canfd_len2dlc(length)] if fd else length


def dlc_code(length: int, *, fd: bool) -> int:
    """The 4-bit DLC field sent for a payload of ``length`` bytes."""
    return canfd_len2dlc(length) if fd else wire_length(length, fd=False)


@dataclass(frozen=True)
class FrameBits:
    """Bits of one frame on the wire, split by the bit rate they are sent at.

    ``nominal`` is at the nominal (arbitration) bit rate, ``data`` at the data bit rate;
    ``data`` is 0 unless the frame is CAN FD with BRS.
    """

    nominal: int
    data: int

    @property
    def total(self) -> int:
        return self.nominal + self.data


def frame_bits(
    length: int,
    *,
    fd: bool = False,
    extended: bool = False,
    stuffing: bool = True,
    intermission: bool = True,
) -> int:
    """Bits of one data frame carrying ``length`` payload bytes (kernel ``can_frame_bits``).

    ``stuffing`` selects the worst case of dynamic bit stuffing; ``intermission`` adds the
    3-bit intermission that separates back-to-back frames. A CAN FD payload is first
    padded to the next DLC length (10 bytes travel as 12), as the controller sends it.
    """
    length = wire_length(length, fd=fd)
    if fd:
        header = CANFD_FRAME_HEADER_EFF_BITS if extended else CANFD_FRAME_HEADER_SFF_BITS
        crc = CANFD_FRAME_CRC17_FIELD_BITS if length <= 16 else CANFD_FRAME_CRC21_FIELD_BITS
        stuffed = header + 8 * length
        body = (bitstuffing_len(stuffed) if stuffing else stuffed) + crc
    else:
        header = CAN_FRAME_HEADER_EFF_BITS if extended else CAN_FRAME_HEADER_SFF_BITS
        stuffed = header + 8 * length + CAN_FRAME_CRC_FIELD_BITS
        body = bitstuffing_len(stuffed) if stuffing else stuffed
    return body + CAN_FRAME_FOOTER_BITS + (CAN_INTERMISSION_BITS if intermission else 0)


def frame_bytes(length: int, *, fd: bool = False, extended: bool = False, stuffing: bool = False) -> int:
    """Frame length in whole bytes including intermission (kernel ``can_frame_bytes``)."""
    bits = frame_bits(length, fd=fd, extended=extended, stuffing=stuffing, intermission=True)
    return -(-bits // 8)


# Kernel CAN_FRAME_LEN_MAX / CANFD_FRAME_LEN_MAX: extended id, full payload, no stuffing.
CAN_FRAME_LEN_MAX = frame_bytes(CAN_MAX_DLEN, fd=False, extended=True)  # 17
CANFD_FRAME_LEN_MAX = frame_bytes(CANFD_MAX_DLEN, fd=True, extended=True)  # 75


def frame_phase_bits(
    length: int,
    *,
    fd: bool = False,
    brs: bool = False,
    extended: bool = False,
    stuffing: bool = True,
    intermission: bool = True,
) -> FrameBits:
    """:func:`frame_bits` split into the nominal-rate and the data-rate part.

    Without BRS (and always for classic CAN) every bit is at the nominal rate. With BRS
    the split is the one described in the module docstring; the total always equals
    :func:`frame_bits`.
    """
    if brs and not fd:
        raise ValueError("bit-rate switching (BRS) exists only for CAN FD frames")
    total = frame_bits(length, fd=fd, extended=extended, stuffing=stuffing, intermission=intermission)
    if not brs:
        return FrameBits(nominal=total, data=0)
    arbitration = CANFD_ARBITRATION_EFF_BITS if extended else CANFD_ARBITRATION_SFF_BITS
    # Within the first n bits of the stream at most (n - 1) // 4 stuff bits fit, and the
    # regular worst-case pattern reaches that bound and the frame's total at once.
    arbitration_stuffed = bitstuffing_len(arbitration) if stuffing else arbitration
    nominal = (
        arbitration_stuffed
        + _CRC_DELIMITER_BITS
        + CAN_FRAME_FOOTER_BITS
        + (CAN_INTERMISSION_BITS if intermission else 0)
    )
    return FrameBits(nominal=nominal, data=total - nominal)


@dataclass(frozen=True)
class BitTiming:
    """Bit rates of one bus [bit/s]: the nominal rate and, for CAN FD, the data rate."""

    bitrate: int = 1_000_000
    data_bitrate: int | None = None

    def __post_init__(self) -> None:
        if self.bitrate <= 0:
            raise ValueError(f"the nominal bit rate must be positive, got {self.bitrate} bit/s")
        if self.data_bitrate is not None and self.data_bitrate < self.bitrate:
            raise ValueError(
                f"the CAN FD data bit rate ({self.data_bitrate} bit/s) must be at least the "
                f"nominal bit rate ({self.bitrate} bit/s)"
            )

    @property
    def effective_data_bitrate(self) -> int:
        """The rate of the data phase of a BRS frame (the nominal rate if none is set)."""
        return self.data_bitrate if self.data_bitrate is not None else self.bitrate


def phase_time_s(bits: FrameBits, timing: BitTiming) -> float:
    """Seconds on the wire of a frame already split by :func:`frame_phase_bits`."""
    return bits.nominal / timing.bitrate + bits.data / timing.effective_data_bitrate


def frame_time_s(
    length: int,
    timing: BitTiming,
    *,
    fd: bool = False,
    brs: bool = False,
    extended: bool = False,
    stuffing: bool = True,
    intermission: bool = True,
) -> float:
    """Seconds one frame of ``length`` payload bytes occupies the bus.

    An emulator can hold the bus for this long per frame to reproduce a real bus's
    throughput. With ``brs`` the data phase runs at ``timing.data_bitrate``.
    """
    bits = frame_phase_bits(
        length, fd=fd, brs=brs, extended=extended, stuffing=stuffing, intermission=intermission
    )
    return phase_time_s(bits, timing)



def frame_time_table(
    timing: BitTiming, *, fd: bool = False, brs: bool = False, extended: bool = False
) -> tuple[float, ...]:
    """Worst-case wire time [s] by payload length, ``table[n]`` for ``n`` bytes.

    For a hot path (an emulator holding the bus per frame): computed once, then a tuple
    index per frame, no allocation. Index 0..8 for classic CAN, 0..64 for CAN FD.
    """
    limit = CANFD_MAX_DLEN if fd else CAN_MAX_DLEN
    return tuple(frame_time_s(n, timing, fd=fd, brs=brs, extended=extended) for n in range(limit + 1))
