"""The project's one error hierarchy (pure Python, no ROS).

Every error this project raises on purpose derives from :class:`BessError`, so a caller can catch
the project's failures without catching programming errors. Each subclass names where the bad
input came from (a file and field, a topic, a bag, a parameter) and what was expected.

    BessError
    +-- ConfigError        a configuration file or node parameter: file, field, what was expected
    +-- MessageRejected    a message failed validation or the round protocol: topic, reason
    |   +-- MalformedCdrError   the bytes are not a CDR Float64MultiArray at all
    +-- ProtocolError      a round machine was driven against the protocol (a bug in the caller)
    +-- PowerFlowError     the nonlinear power flow did not converge
    +-- BagError           a bag cannot be read or written: path, reason
    +-- LaunchError        bringup could not start, drive or stop the processes of a run
    +-- FigureSkipped      a report figure cannot be drawn from the runs given
"""

from __future__ import annotations

from pathlib import Path


class BessError(Exception):
    """Base of every error this project raises on purpose."""


class ConfigError(BessError, ValueError):
    """A configuration file or parameter is missing a field or holds a value that is not what is expected."""

    def __init__(self, file: Path | str, field: str, expected: str) -> None:
        super().__init__(f"{file}: field '{field}': {expected}")
        self.file = str(file)
        self.field = field


class MessageRejected(BessError):  # noqa: N818 - it names what happens to the message
    """A message failed validation or does not fit the round; it must be counted and ignored."""

    def __init__(self, topic: str, reason: str) -> None:
        super().__init__(f"{topic}: {reason}")
        self.topic = topic
        self.reason = reason


class MalformedCdrError(BessError, ValueError):
    """The bytes are not a little-endian CDR ``Float64MultiArray``."""


class ProtocolError(BessError, RuntimeError):
    """A round machine was given an event its state does not allow (a bug in the adapter driving it)."""


class PowerFlowError(BessError, RuntimeError):
    """The nonlinear power flow did not converge or produced a non-physical state."""


class BagError(BessError, RuntimeError):
    """A bag cannot be read or written (missing, truncated or corrupt)."""

    @classmethod
    def unreadable(cls, path: Path, err: Exception) -> BagError:
        """The one-line error for a storage failure."""
        detail = str(err).strip().splitlines()[0] if str(err).strip() else type(err).__name__
        return cls(f"{path}: cannot read bag ({type(err).__name__}: {detail})")


class LaunchError(BessError, RuntimeError):
    """Bringup could not start, drive or stop the processes of a run."""


class LaunchTimeout(LaunchError):  # noqa: N818 - a LaunchError that says which kind
    """A bounded wait of bringup ran out: a service, an answer or a transition did not come in time."""


class FigureSkipped(BessError):  # noqa: N818 - it names what happens to the figure
    """A report figure cannot be drawn from the runs given (the reason says which run is missing)."""
