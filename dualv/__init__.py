"""The Dual-V robot model shared by the controller and the emulator.

Description (TOML data), kinematics, the controller's lumped model and the desired
trajectories. Neither :mod:`rt_controller` nor :mod:`plant_emulator` is imported here, nor the
bus layer :mod:`drivers` (docs/architecture.md); the default robot is described in docs/robot.md.
"""
