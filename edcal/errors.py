"""Re-export of the project's user-facing error root (defined in :mod:`dualv.errors`)."""

from dualv.errors import ConfigError, KinematicsError, UserError

__all__ = ["UserError", "ConfigError", "KinematicsError"]
