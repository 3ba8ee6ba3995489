"""Errors raised by the uvcan interface.

Each error is both the python-can exception a python-can program expects and, where the
user caused it, a :class:`user_errors.UserError`, so the ``edcal`` command line prints it
without a traceback.
"""

from __future__ import annotations

import can

from user_errors import UserError


class UVCanConfigError(can.CanInitializationError, UserError):
    """A bad channel name, an unusable endpoint directory or a bad bus option."""


class UVCanFrameError(can.CanOperationError, ValueError):
    """A frame that no CAN controller could put on the wire (data too long, id out of range...)."""


class UVCanClosedError(can.CanOperationError):
    """An operation on a bus after ``shutdown()``."""
