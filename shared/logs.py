"""Logging set-up of every process of the project, in one place: one line per record on stderr
with time, level and logger name, the level a setting. Each entry point calls
:func:`configure_logging` once; library code only gets loggers."""

from __future__ import annotations

import logging
import sys

LOG_FORMAT = "%(asctime)s %(levelname)s %(name)s: %(message)s"


def configure_logging(level: str | int = "INFO") -> None:
    """Root logging to stderr at ``level`` (a name such as ``"INFO"`` or a number). Like
    :func:`logging.basicConfig`, it leaves a configuration alone that the embedding program
    already made (a server started inside a test or another tool)."""
    if isinstance(level, str):
        level = level.upper()
    logging.basicConfig(level=level, stream=sys.stderr, format=LOG_FORMAT)
