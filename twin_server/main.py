"""``twin-server [--host H] [--port P] [--migrate]``: run the twin's REST server.

Everything else comes from settings (``TWIN_*`` environment variables or ``TWIN_CONFIG_FILE``).
"""

from __future__ import annotations

import argparse
import logging
import sys
from collections.abc import Sequence
from typing import Any

import uvicorn

from shared.errors import ContourTwinError
from twin_server.app import create_app
from twin_server.settings import load_settings


class _Server(uvicorn.Server):
    """Logs one ready line once the socket listens (after the app's start-up)."""

    ready_line = ""

    async def startup(self, sockets: list[Any] | None = None) -> None:
        await super().startup(sockets)
        if self.started:
            logging.getLogger("twin_server").info(self.ready_line)


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="twin-server", description=__doc__.splitlines()[0])
    parser.add_argument("--host", help="bind address (setting TWIN_HOST, default 127.0.0.1)")
    parser.add_argument("--port", type=int, help="TCP port (setting TWIN_PORT, default 8000)")
    parser.add_argument("--migrate", action="store_true", help="upgrade the database schema first")
    args = parser.parse_args(argv)
    logging.basicConfig(
        level=logging.INFO, format="%(asctime)s %(levelname)s %(name)s: %(message)s"
    )
    overrides = {k: v for k, v in (("host", args.host), ("port", args.port)) if v is not None}
    try:
        settings = load_settings(**overrides)
        app = create_app(settings, migrate=args.migrate)
    except ContourTwinError as exc:
        print(f"twin-server: {exc}", file=sys.stderr)
        return 2
    except ValueError as exc:  # pydantic's ValidationError of a setting
        print(f"twin-server: invalid settings: {exc}", file=sys.stderr)
        return 2
    config = uvicorn.Config(
        app, host=settings.host, port=settings.port, log_level="warning", server_header=False
    )
    server = _Server(config)
    server.ready_line = (
        f"twin-server ready: http://{settings.host}:{settings.port} "
        f"(database {settings.effective_database_url.split('@')[-1]}, "
        f"{len(settings.machines)} machine(s))"
    )
    server.run()
    return 0


if __name__ == "__main__":
    sys.exit(main())
