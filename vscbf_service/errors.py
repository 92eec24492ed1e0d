"""The project's exceptions: one root, one subclass per boundary.

Every error that vscbf raises on purpose is a :class:`VscbfError`. Callers that must
keep running (the service loop) catch the root; callers that can act on a cause
catch the boundary's subclass. Backend errors (OSQP, Pinocchio, sockets) are wrapped
with ``raise ... from error`` so that no backend's vocabulary leaks out.
"""

from __future__ import annotations

from pathlib import Path


class VscbfError(Exception):
    """Root of every error that vscbf raises on purpose."""


class ConfigError(VscbfError):
    """A configuration file or value is invalid.

    The message names the file and the dotted key, e.g.
    ``config/core.toml: estimator.memory_size: must be >= 20, got 5``.
    """

    def __init__(self, message: str, *, file: str | Path | None = None, key: str | None = None):
        self.file = str(file) if file is not None else None
        self.key = key
        where = ": ".join(part for part in (self.file, key) if part)
        super().__init__(f"{where}: {message}" if where else message)


class MeasurementError(VscbfError):
    """A measurement handed to the control core is unusable (perception boundary).

    Raised before any state is changed: an estimator that refuses a measurement keeps
    its previous state.
    """

    def __init__(self, message: str, *, what: str | None = None):
        self.what = what
        super().__init__(f"{what}: {message}" if what else message)


class KinematicsError(VscbfError):
    """The robot model cannot be loaded or a joint vector is unusable."""


class SolverError(VscbfError):
    """The safety filter's QP could not be set up (solve failures are results, not raised)."""


class RobotConnectionError(VscbfError):
    """The robot cannot be reached, dropped the connection or stopped answering."""


class ProtocolError(VscbfError):
    """A peer sent something that the wire protocol does not allow."""


class CameraError(VscbfError):
    """A camera source cannot be opened, stalled, or delivered a corrupt frame."""
