"""Hardware interfaces (ros2_control style): ``configure`` / ``activate`` / ``deactivate``,
and per cycle ``trigger`` (start the cycle: SYNC), ``read`` (this cycle's joint feedback) and
``write`` (the joint torque command)."""
