"""The user-facing error root, shared by every package of the project; it imports nothing.

Anything a user can cause (a bad description or configuration file, an unreachable pose, an
out-of-range gain, a wrong CAN channel) raises a subclass of :class:`UserError`. Its message
names the thing that is wrong and says what to do; the command line prints it on one line,
without a traceback, and exits with status 2.

It lives in a package of its own so that the CAN layer (``drivers``), the robot model
(``dualv``) and the command line can all raise it without depending on each other.
"""


class UserError(Exception):
    """An error caused by the user's input, reported without a traceback."""


class ConfigError(UserError):
    """A configuration or description file that does not validate."""


class KinematicsError(UserError):
    """A pose or trajectory outside the workspace, or too close to a singularity."""


__all__ = ["UserError", "ConfigError", "KinematicsError"]
