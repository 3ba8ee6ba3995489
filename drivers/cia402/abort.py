"""SDO abort codes of CiA 301 (clause 7.2.4.3.17, table 22) and their meanings."""

from __future__ import annotations

from enum import IntEnum


class AbortCode(IntEnum):
    TOGGLE_BIT_NOT_ALTERNATED = 0x0503_0000
    SDO_PROTOCOL_TIMED_OUT = 0x0504_0000
    COMMAND_SPECIFIER_INVALID = 0x0504_0001
    INVALID_BLOCK_SIZE = 0x0504_0002
    INVALID_SEQUENCE_NUMBER = 0x0504_0003
    CRC_ERROR = 0x0504_0004
    OUT_OF_MEMORY = 0x0504_0005
    UNSUPPORTED_ACCESS = 0x0601_0000
    READ_OF_WRITE_ONLY = 0x0601_0001
    WRITE_OF_READ_ONLY = 0x0601_0002
    OBJECT_DOES_NOT_EXIST = 0x0602_0000
    OBJECT_CANNOT_BE_MAPPED = 0x0604_0041
    PDO_LENGTH_EXCEEDED = 0x0604_0042
    GENERAL_PARAMETER_INCOMPATIBILITY = 0x0604_0043
    GENERAL_INTERNAL_INCOMPATIBILITY = 0x0604_0047
    HARDWARE_ERROR = 0x0606_0000
    LENGTH_MISMATCH = 0x0607_0010
    LENGTH_TOO_HIGH = 0x0607_0012
    LENGTH_TOO_LOW = 0x0607_0013
    SUBINDEX_DOES_NOT_EXIST = 0x0609_0011
    INVALID_VALUE = 0x0609_0030
    VALUE_TOO_HIGH = 0x0609_0031
    VALUE_TOO_LOW = 0x0609_0032
    MAX_BELOW_MIN = 0x0609_0036
    RESOURCE_NOT_AVAILABLE = 0x060A_0023
    GENERAL_ERROR = 0x0800_0000
    CANNOT_STORE = 0x0800_0020
    CANNOT_STORE_LOCAL_CONTROL = 0x0800_0021
    CANNOT_STORE_DEVICE_STATE = 0x0800_0022
    NO_OBJECT_DICTIONARY = 0x0800_0023
    NO_DATA_AVAILABLE = 0x0800_0024


MEANINGS: dict[int, str] = {
    AbortCode.TOGGLE_BIT_NOT_ALTERNATED: "toggle bit not alternated",
    AbortCode.SDO_PROTOCOL_TIMED_OUT: "SDO protocol timed out",
    AbortCode.COMMAND_SPECIFIER_INVALID: "client/server command specifier not valid or unknown",
    AbortCode.INVALID_BLOCK_SIZE: "invalid block size (block mode only)",
    AbortCode.INVALID_SEQUENCE_NUMBER: "invalid sequence number (block mode only)",
    AbortCode.CRC_ERROR: "CRC error (block mode only)",
    AbortCode.OUT_OF_MEMORY: "out of memory",
    AbortCode.UNSUPPORTED_ACCESS: "unsupported access to an object",
    AbortCode.READ_OF_WRITE_ONLY: "attempt to read a write-only object",
    AbortCode.WRITE_OF_READ_ONLY: "attempt to write a read-only object",
    AbortCode.OBJECT_DOES_NOT_EXIST: "object does not exist in the object dictionary",
    AbortCode.OBJECT_CANNOT_BE_MAPPED: "object cannot be mapped to the PDO",
    AbortCode.PDO_LENGTH_EXCEEDED: "the number and length of the objects to be mapped would exceed the PDO length",
    AbortCode.GENERAL_PARAMETER_INCOMPATIBILITY: "general parameter incompatibility",
    AbortCode.GENERAL_INTERNAL_INCOMPATIBILITY: "general internal incompatibility in the device",
    AbortCode.HARDWARE_ERROR: "access failed due to a hardware error",
    AbortCode.LENGTH_MISMATCH: "data type does not match, length of service parameter does not match",
    AbortCode.LENGTH_TOO_HIGH: "data type does not match, length of service parameter too high",
    AbortCode.LENGTH_TOO_LOW: "data type does not match, length of service parameter too low",
    AbortCode.SUBINDEX_DOES_NOT_EXIST: "sub-index does not exist",
    AbortCode.INVALID_VALUE: "invalid value for parameter (download only)",
    AbortCode.VALUE_TOO_HIGH: "value of parameter written too high (download only)",
    AbortCode.VALUE_TOO_LOW: "value of parameter written too low (download only)",
    AbortCode.MAX_BELOW_MIN: "maximum value is less than minimum value",
    AbortCode.RESOURCE_NOT_AVAILABLE: "resource not available: SDO connection",
    AbortCode.GENERAL_ERROR: "general error",
    AbortCode.CANNOT_STORE: "data cannot be transferred or stored to the application",
    AbortCode.CANNOT_STORE_LOCAL_CONTROL: "data cannot be transferred or stored to the application because of local control",
    AbortCode.CANNOT_STORE_DEVICE_STATE: "data cannot be transferred or stored to the application because of the present device state",
    AbortCode.NO_OBJECT_DICTIONARY: "object dictionary dynamic generation fails or no object dictionary is present",
    AbortCode.NO_DATA_AVAILABLE: "no data available",
}


def abort_meaning(code: int) -> str:
    """Text of a CiA 301 abort code ("unknown abort code" for codes outside the table)."""
    return MEANINGS.get(code, f"unknown abort code 0x{code:08X}")
