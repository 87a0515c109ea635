"""Is this server able to work: its database answers and its machines' links are up."""

from __future__ import annotations

from dataclasses import dataclass
from importlib.metadata import PackageNotFoundError, version

from sqlalchemy import Engine, text

from twin_server.services.machines import MachineRegistry


def package_version() -> str:
    try:
        return version("contour-twin")
    except PackageNotFoundError:  # pragma: no cover - a checkout without install
        return "unknown"


@dataclass(frozen=True, slots=True)
class Health:
    """The answer of a health check (the database answered, or the check raised)."""

    version: str
    machines: int
    links_up: int


class HealthService:
    """Checks the database with one trivial statement; a database error propagates (the API
    maps it to 503, so a container healthcheck sees the outage)."""

    def __init__(self, engine: Engine, registry: MachineRegistry) -> None:
        self._engine = engine
        self._registry = registry

    def check(self) -> Health:
        with self._engine.connect() as conn:
            conn.execute(text("SELECT 1"))
        ids = self._registry.ids()
        up = sum(1 for m in ids if self._registry.status(m).get("link", {}).get("ok"))
        return Health(package_version(), len(ids), up)
