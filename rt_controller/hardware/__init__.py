"""Hardware interfaces (ros2_control style), all declaring :class:`base.HardwareInterface`:
``configure`` / ``activate`` / ``deactivate``, and per cycle ``read`` (start the cycle and
return its joint feedback) and ``write`` (the joint torque command). :mod:`can` drives four
CiA 402 drives over CAN; :mod:`inprocess` talks to the emulated plant directly, with the bus's
quantization and timeline."""
