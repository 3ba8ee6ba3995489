"""Former home of :mod:`host.checks`; the names its remaining importers use, re-exported.

Delete this module once nothing imports ``rt_controller.host_check``.
"""

from host.checks import SystemReader, can_interfaces

__all__ = ["SystemReader", "can_interfaces"]
