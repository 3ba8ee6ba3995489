"""What the real-time loop needs from the machine it runs on (docs/realtime-host.md).

- :mod:`host.checks`: is this host ready for the 10 kHz loop, and what to change (``edcal doctor``).
- :mod:`host.rt_process`: the real-time habits a loop's process applies to itself
  (``enter_realtime`` / ``leave_realtime``).
- :mod:`host.stall_probe`: the machine's stall floor, measured the way the loop would suffer it.

Imports only the standard library, numpy, numba and :mod:`user_errors`.
"""
