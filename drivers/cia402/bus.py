"""Opening the CAN bus a master owns, with an error a user can act on."""

from __future__ import annotations

import can

from drivers.cia402.errors import BusError


def open_bus(interface: str, channel: str, **kwargs) -> can.BusABC:
    """``can.Bus(interface=..., channel=...)`` with a :class:`BusError` a user can act on."""
    try:
        return can.Bus(interface=interface, channel=channel, **kwargs)
    except (can.CanError, OSError, ValueError, ImportError, NotImplementedError) as exc:
        raise BusError(
            f"cannot open CAN interface '{interface}' channel '{channel}': {exc}. Check the "
            "interface name (python-can's: socketcan, uvcan, virtual, ...) and that the channel "
            "exists (e.g. 'ip link show vcan0' for SocketCAN).") from exc
