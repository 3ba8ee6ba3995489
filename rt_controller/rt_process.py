"""Former home of :mod:`host.rt_process`; the names its remaining importers use, re-exported.

Delete this module once nothing imports ``rt_controller.rt_process``.
"""

from host.rt_process import RtSetup, enter_realtime, leave_realtime

__all__ = ["RtSetup", "enter_realtime", "leave_realtime"]
