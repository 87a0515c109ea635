"""Toolpath use cases: import and store, list, get, interpolate. Endpoints and CLI call these."""

from __future__ import annotations

import uuid
from dataclasses import replace
from datetime import UTC, datetime

from shared.machine import Machine
from twin_server.interpolation import Interpolation
from twin_server.repositories.toolpaths import ToolpathRecord, ToolpathRepository
from twin_server.services.errors import NotFoundError
from twin_server.services.interpolation import check_cycles, interpolate_toolpath
from twin_server.toolpath.gcode import GcodeOptions
from twin_server.toolpath.loader import ToolpathFormat, detect_format, parse_toolpath
from twin_server.toolpath.model import Toolpath, summarize
from twin_server.toolpath.schema import (
    ToolpathDocument,
    fit_to_document,
    summary_to_document,
    toolpath_from_document,
    toolpath_to_document,
)


class ToolpathService:
    """Toolpaths of one server: parsed with the server machine's kinematics, kept in a repository.

    Parameters
    ----------
    repository : ToolpathRepository
    machine : Machine
        Its kinematics convert A/C in G-code to orientations; interpolation runs on it.
    max_interpolation_cycles : int
        Longest interpolation this service runs.
    """

    def __init__(
        self, repository: ToolpathRepository, machine: Machine, max_interpolation_cycles: int
    ) -> None:
        self._repository = repository
        self._machine = machine
        self._max_cycles = max_interpolation_cycles

    @property
    def machine(self) -> Machine:
        return self._machine

    def create(
        self,
        text: str,
        format: ToolpathFormat = ToolpathFormat.AUTO,
        *,
        name: str | None = None,
        options: GcodeOptions | None = None,
    ) -> ToolpathRecord:
        """Parse ``text`` and store the toolpath; nothing is stored if parsing fails.

        G-code options without kinematics get the server machine's (its a0, c0 turn A/C into
        orientations).

        Raises
        ------
        ToolpathError
            The text breaks a rule (field path or line in ``where``).
        StorageFullError
            The repository is full.
        """
        fmt = detect_format(text) if format is ToolpathFormat.AUTO else format
        opts = options or GcodeOptions()
        if opts.kinematics is None:
            opts = replace(opts, kinematics=self._machine.kinematics)
        toolpath = parse_toolpath(text, fmt, name=name, options=opts)
        record = ToolpathRecord(
            id=uuid.uuid4().hex,
            name=toolpath.name,
            created_at=datetime.now(UTC).isoformat(),
            source_format=fmt.value,
            toolpath=toolpath_to_document(toolpath).model_dump(mode="json"),
            summary=summary_to_document(summarize(toolpath)).model_dump(mode="json"),
            fit=None
            if toolpath.fit is None
            else fit_to_document(toolpath.fit).model_dump(mode="json"),
        )
        self._repository.add(record)
        return record

    def list(self) -> list[ToolpathRecord]:
        """Every stored toolpath, oldest first."""
        return self._repository.list()

    def get(self, toolpath_id: str) -> ToolpathRecord:
        """The stored toolpath ``toolpath_id``; raises :class:`NotFoundError`."""
        record = self._repository.get(toolpath_id)
        if record is None:
            raise NotFoundError(f"no toolpath with id {toolpath_id!r}")
        return record

    def toolpath(self, toolpath_id: str) -> Toolpath:
        """The domain object of a stored toolpath."""
        doc = ToolpathDocument.model_validate(self.get(toolpath_id)["toolpath"])
        return toolpath_from_document(doc)

    def interpolate(self, toolpath_id: str, *, feed_override: float = 1.0) -> Interpolation:
        """Interpolate a stored toolpath on the server's machine; raises
        :class:`LimitExceededError` before interpolating when it needs more cycles than the
        limit."""
        toolpath = self.toolpath(toolpath_id)
        check_cycles(toolpath, self._machine, self._max_cycles, feed_override=feed_override)
        return interpolate_toolpath(
            toolpath,
            self._machine,
            feed_override=feed_override,
            max_cycles=self._max_cycles,
        )
