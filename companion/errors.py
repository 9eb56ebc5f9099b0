"""The one exception tree of the project.

Library code raises these with messages that name the expectation and what was found; the daemon
loop is the one place that catches broadly, goes to the safe state and says why.
"""


class CompanionError(Exception):
    """Base of every error this package raises on purpose."""


class ConfigError(CompanionError):
    """A configuration file or value is malformed, unknown or out of range."""


class ContractError(CompanionError, ValueError):
    """An array or message does not meet its documented contract (shape, dtype, units, frame)."""


class LinkError(CompanionError):
    """The MAVLink connection cannot be opened or has failed."""


class CommandError(CompanionError):
    """A MAVLink command was rejected or not acknowledged in time."""

    def __init__(self, message: str, command: int | None = None, result: int | None = None):
        super().__init__(message)
        self.command = command
        self.result = result


class CameraError(CompanionError):
    """A camera source cannot be opened, stalled, or delivered a malformed frame."""


class ModelError(CompanionError):
    """A depth-model file is missing, unloadable or breaks the input/output contract."""


class ScaleError(CompanionError):
    """Metric scale cannot be recovered (too few points, degenerate fit)."""


class EstimatorError(CompanionError):
    """The visual-inertial estimator cannot run on the data it was given."""


class PlanningError(CompanionError):
    """No safe path exists, or the planner was given an impossible query."""


class MissionError(CompanionError):
    """A mission file or goal is malformed or impossible."""
