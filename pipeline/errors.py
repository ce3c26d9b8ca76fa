"""Error hierarchy of the driver.

Every message says what went wrong, where (file, config key, block id) and what
would be valid, so a user can fix the input without reading the code.
"""

from __future__ import annotations

__all__ = [
    "BlockFailedError",
    "ConfigError",
    "InputError",
    "JobError",
    "StageError",
    "StoreError",
    "UrbanModelError",
]


class UrbanModelError(Exception):
    """Base class of every error the pipeline raises on purpose."""


class ConfigError(UrbanModelError, ValueError):
    """A configuration value is missing, of the wrong type or out of range."""


class InputError(UrbanModelError, ValueError):
    """An input file is missing, unreadable, empty, truncated or has bad values."""


class StoreError(UrbanModelError):
    """The zarr store is missing, incomplete or was written with another layout."""


class StageError(UrbanModelError):
    """A stage chain is inconsistent (a need no earlier stage provides)."""


class JobError(UrbanModelError):
    """The job could not run (cluster unreachable, every block failed, ...)."""


class BlockFailedError(JobError):
    """Some blocks failed; their ids and errors are recorded in the store."""

    def __init__(self, message: str, failed: dict[int, str]) -> None:
        super().__init__(message)
        self.failed = dict(failed)
