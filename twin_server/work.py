"""Where CPU work runs: a plan build (and later other kinds) submitted by kind and id.

A work item is a stored row (a plan, ...) whose id is all a worker needs: the worker reads its
inputs from the database and writes progress and result back. :class:`ThreadDispatcher` runs
items in threads of this process (the single-server default); a fleet replaces it with a
dispatcher over a PostgreSQL queue, so any replica with a free worker can claim an item.
"""

from __future__ import annotations

import logging
import threading
from collections.abc import Callable
from enum import StrEnum
from typing import Protocol

log = logging.getLogger(__name__)


class WorkKind(StrEnum):
    """The kinds of CPU work a dispatcher runs."""

    PLAN = "plan"


WorkRunner = Callable[[str], None]
"""Runs one stored item given its id; reports its own failures in the item's row."""


class WorkDispatcher(Protocol):
    """Runs submitted items, each once, with the runner registered for its kind."""

    def register(self, kind: WorkKind, run: WorkRunner) -> None: ...

    def submit(self, kind: WorkKind, item_id: str) -> None: ...


class ThreadDispatcher:
    """Each submitted item in a daemon thread of this process."""

    def __init__(self) -> None:
        self._runners: dict[WorkKind, WorkRunner] = {}

    def register(self, kind: WorkKind, run: WorkRunner) -> None:
        self._runners[kind] = run

    def submit(self, kind: WorkKind, item_id: str) -> None:
        run = self._runners[kind]
        threading.Thread(
            target=self._guarded, args=(run, kind, item_id), daemon=True,
            name=f"{kind}-{item_id[:8]}",
        ).start()  # fmt: skip

    @staticmethod
    def _guarded(run: WorkRunner, kind: WorkKind, item_id: str) -> None:
        try:
            run(item_id)
        except Exception:  # a runner reports in its row; this is the last line of defence
            log.exception("%s %s failed outside its runner", kind, item_id)
