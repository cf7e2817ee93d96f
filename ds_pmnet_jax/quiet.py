"""Silence the library warnings a user of the command-line tools cannot act on.

Orbax logs, through absl, a warning on every checkpoint save of a manager that keeps a best
step (``Requested `tracked_metric`; did not provide metrics.``), one when it reads a checkpoint
without a metadata file, and one when the checkpoint folder is read-only (every shipped or
shared checkpoint). None of them says anything about the user's run. Every other message
passes.
"""

from __future__ import annotations

import logging

UNACTIONABLE = (
    "Requested `tracked_metric`; did not provide metrics",
    "Metadata file does not exist",
    "Given directory is read only",
)


class UnactionableFilter(logging.Filter):
    """Drops records whose message contains one of :data:`UNACTIONABLE`."""

    def filter(self, record: logging.LogRecord) -> bool:
        message = record.getMessage()
        return not any(text in message for text in UNACTIONABLE)


def silence_unactionable_warnings() -> None:
    """Install :class:`UnactionableFilter` on the absl logger (idempotent)."""
    logger = logging.getLogger("absl")
    if not any(isinstance(f, UnactionableFilter) for f in logger.filters):
        logger.addFilter(UnactionableFilter())
