"""Exceptions of the storage package.

``StorageError`` is the root; ``InvalidTour`` says a tour file cannot be used, with a reason that
names what was found and what is missing (the HTTP layer maps it to 422). The others say what a
tour store refused and why, with the offending values (404, 409 and 413 in the HTTP layer).
"""

from __future__ import annotations

__all__ = [
    "InvalidTour",
    "PartConflict",
    "PartOutOfOrder",
    "PartTooLarge",
    "SourceConflict",
    "StorageError",
    "TourNotFound",
    "UpNotFound",
]


class StorageError(Exception):
    """Base class of every error raised by ``storage``."""


class InvalidTour(StorageError):
    """A tour file that is not valid MCAP, is corrupt or truncated, or holds no usable frames."""

    def __init__(self, reason: str) -> None:
        super().__init__(reason)
        self.reason = reason


class TourNotFound(StorageError):
    """No tour of that id (never made, or deleted)."""

    def __init__(self, tour_id: str) -> None:
        super().__init__(f"no tour with id {tour_id!r}")
        self.tour_id = tour_id


class PartOutOfOrder(StorageError):
    """A part whose number is not the next one (a gap), or whose frames do not follow the
    tour's frames in time."""

    def __init__(self, tour_id: str, part: int, reason: str) -> None:
        super().__init__(f"tour {tour_id!r}, part {part}: {reason}")
        self.tour_id, self.part, self.reason = tour_id, part, reason


class PartConflict(StorageError):
    """A part number already stored with other content (a stored part never changes)."""

    def __init__(self, tour_id: str, part: int, stored_sha256: str, sent_sha256: str) -> None:
        super().__init__(
            f"tour {tour_id!r} already has part {part} with other content "
            f"(stored sha256 {stored_sha256[:16]}..., sent {sent_sha256[:16]}...); "
            "a stored part never changes"
        )
        self.tour_id, self.part = tour_id, part


class PartTooLarge(StorageError):
    """A part larger than the store accepts."""

    def __init__(self, limit_bytes: int, got_bytes: int | None = None) -> None:
        got = f" (at least {got_bytes} bytes sent)" if got_bytes is not None else ""
        super().__init__(f"a part may hold at most {limit_bytes} bytes{got}")
        self.limit_bytes, self.got_bytes = limit_bytes, got_bytes


class SourceConflict(StorageError):
    """A part sent with other reading options than those its tour was started with."""

    def __init__(self, tour_id: str, stored: dict[str, str], sent: dict[str, str]) -> None:
        super().__init__(
            f"tour {tour_id!r} reads its recording with {_options(stored)} (set with its first "
            f"part); this part asks for {_options(sent)}. Send later parts with the same "
            "options or none"
        )
        self.tour_id, self.stored, self.sent = tour_id, stored, sent


def _options(d: dict[str, str]) -> str:
    return ", ".join(f"{k}={v}" for k, v in sorted(d.items())) or "the defaults"


class UpNotFound(InvalidTour, ValueError):
    """``up=auto`` found no floor it can trust (too small, none below the cameras, or evidence
    that disagrees); the reason names the candidates (422 in the HTTP layer, exit 2 in the CLI,
    which treats it as the bad input it is)."""
