"""Domain errors. The library raises these; the CLI turns them into one line on stderr and exit 1."""


class LfscanError(Exception):
    """Base of every error lfscan reports to a user as one line."""


class ConfigError(LfscanError):
    """A config file, option or value is invalid."""


class WorldError(LfscanError):
    """A world file is missing, malformed or inconsistent."""


class EnvError(LfscanError):
    """The scan environment was used wrongly (bad action, bad shape, bad seed)."""


class PolicyError(LfscanError):
    """A policy folder or weights file is missing, corrupt or does not match its config."""


class TrainError(LfscanError):
    """Training cannot start or continue (bad run folder, resume mismatch)."""


class LogError(LfscanError):
    """A flight log cannot be read."""


class LogFormatError(LogError):
    """A file is not a log of the expected format, or too damaged to read."""


class AnalysisError(LfscanError):
    """An analysis has no data to work on (no overlap, no velocity messages, one vehicle only)."""


class SimError(LfscanError):
    """The embedded simulator cannot start or run (port in use, bad option)."""


class FlightError(LfscanError):
    """A flight could not be started or completed."""


class LinkError(FlightError):
    """A vehicle link could not be opened, or was lost."""


class SafetyError(FlightError):
    """A target or action was refused by the safety shield, or a pre-flight check failed."""


class GasError(LfscanError):
    """A beams file, sensor log, plume or gas analysis input is missing, malformed or unusable."""
