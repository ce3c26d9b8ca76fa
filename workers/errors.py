"""Error hierarchy of the algorithms (thesis chapters 2-6).

Workers raise these for arguments out of range or arrays of the wrong shape; the
message names the argument, the value and the valid range.
"""

from __future__ import annotations

__all__ = ["ParameterError", "ShapeError", "WorkerError"]


class WorkerError(Exception):
    """Base class of the errors raised by ``workers``."""


class ParameterError(WorkerError, ValueError):
    """A parameter is out of its valid range."""


class ShapeError(WorkerError, ValueError):
    """An input array has the wrong shape or dtype."""
