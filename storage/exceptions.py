"""Exceptions of the storage package.

``StorageError`` is the root; ``InvalidTour`` says a tour file cannot be used, with a reason that
names what was found and what is missing (the HTTP layer maps it to 422).
"""

from __future__ import annotations

__all__ = ["InvalidTour", "StorageError"]


class StorageError(Exception):
    """Base class of every error raised by ``storage``."""


class InvalidTour(StorageError):
    """A tour file that is not valid MCAP, is corrupt or truncated, or holds no usable frames."""

    def __init__(self, reason: str) -> None:
        super().__init__(reason)
        self.reason = reason
