"""uvcan: a vcan that lives in user space, as a python-can interface.

``can.Bus(interface="uvcan", channel="vcan0")`` joins channel ``vcan0``; every frame a node
sends reaches every other node of that channel on this machine, with vcan semantics
(own frames only with ``receive_own_messages=True``, CAN FD, receive timestamps, drops
counted instead of blocking). No kernel module, no root, no network socket: AF_UNIX
SOCK_STREAM sockets in a per-user directory (see :mod:`drivers.uvcan.bus` for why).

Registered under python-can's ``can.interface`` entry point, so ``python -m can.logger
-i uvcan -c vcan0`` and ``python -m can.viewer -i uvcan -c vcan0`` work too.
"""

from .bus import UVCanBus, UVCanStats
from .channel_dir import ENV_DIR, default_base_dir, validate_channel
from .errors import UVCanClosedError, UVCanConfigError, UVCanFrameError
from ..frame import FLAG_BRS, FLAG_ERROR, FLAG_ESI, FLAG_EXTENDED, FLAG_FD, FLAG_REMOTE

__all__ = [
    "ENV_DIR",
    "FLAG_BRS",
    "FLAG_ERROR",
    "FLAG_ESI",
    "FLAG_EXTENDED",
    "FLAG_FD",
    "FLAG_REMOTE",
    "UVCanBus",
    "UVCanClosedError",
    "UVCanConfigError",
    "UVCanFrameError",
    "UVCanStats",
    "default_base_dir",
    "validate_channel",
]
