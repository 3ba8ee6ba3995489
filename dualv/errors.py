"""User-facing errors shared by every package of the project.

Anything a user can cause (a bad description file, an unreachable pose, an out-of-range
gain, a wrong CAN channel) raises a subclass of :class:`UserError`. Its message names the
thing that is wrong and says what to do; the command line prints it without a traceback
and exits with status 2.
"""


class UserError(Exception):
    """An error caused by the user's input, reported without a traceback."""


class ConfigError(UserError):
    """A configuration or description file that does not validate."""


class KinematicsError(UserError):
    """A pose or trajectory outside the workspace, or too close to a singularity."""
