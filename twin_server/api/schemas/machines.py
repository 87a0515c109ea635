"""Bodies of ``/machines``: a configured machine (its status documents are pre-serialised by
the machine registry, see ``GET /machines/{id}/status``)."""

from __future__ import annotations

from pydantic import Field

from twin_server.api.schemas.common import Body


class MachineBody(Body):
    """A configured controller: its machine file and ADS address."""

    id: str
    name: str = Field(description="the machine file's name")
    description: str | None
    machine_file: str
    ams_net_id: str
    host: str
    tcp_port: int
    cycle_time_s: float
