"""``twin-server [--host H] [--port P] [--migrate] [--log-level L]``: run the twin's REST server.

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
from shared.logs import configure_logging
from twin_server.app import create_app
from twin_server.services.health import package_version
from twin_server.settings import load_settings


class _Server(uvicorn.Server):
    """Logs one ready line once the socket listens (after the app's start-up)."""

    ready_line = ""

    async def startup(self, sockets: list[Any] | None = None) -> None:
        await super().startup(sockets)
        if self.started:  # printed at any log level: scripts and supervisors wait for it
            print(self.ready_line, file=sys.stderr, flush=True)


class _QuietPolls(logging.Filter):
    """Drops the access-log lines of successful status polls and dashboard assets (a dashboard
    polls 10 times a second); everything else, and every error, is logged."""

    def filter(self, record: logging.LogRecord) -> bool:
        args = record.args
        if isinstance(args, tuple) and len(args) >= 5:
            method, path, status = args[1], str(args[2]), args[4]
            if method == "GET" and status in (200, 304):
                return not (path.endswith("/status") or path.startswith("/static/"))
        return True


GIL_SWITCH_INTERVAL_S = 0.001
"""How long a thread holding the GIL runs before a waiting one gets it (CPython's default is
5 ms): the event loop answering status polls waits behind job, storage and plan threads, and
each handover it needs can cost a full interval."""

DESCRIPTION = (
    "The twin's REST server and dashboard. Settings come from TWIN_* environment variables or "
    "the TOML file named by TWIN_CONFIG_FILE (README, Configuration); the options below "
    "override them. A new SQLite database gets its schema by itself; use --migrate to upgrade "
    "an existing database (PostgreSQL)."
)


def _parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="twin-server", description=DESCRIPTION)
    parser.add_argument("--host", help="bind address (TWIN_HOST, default 127.0.0.1)")
    parser.add_argument("--port", type=int, help="TCP port (TWIN_PORT, default 8000)")
    parser.add_argument("--migrate", action="store_true", help="upgrade the database schema first")
    parser.add_argument(
        "--log-level",
        type=str.upper,
        choices=("DEBUG", "INFO", "WARNING", "ERROR"),
        help="logging level (TWIN_LOG_LEVEL, default INFO)",
    )
    parser.add_argument(
        "--no-access-log", action="store_true", help="no line per request (TWIN_ACCESS_LOG=false)"
    )
    parser.add_argument("--version", action="version", version=f"%(prog)s {package_version()}")
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    args = _parser().parse_args(argv)
    given = (
        ("host", args.host),
        ("port", args.port),
        ("log_level", args.log_level),
        ("access_log", False if args.no_access_log else None),
    )
    overrides = {k: v for k, v in given if v is not None}
    try:
        settings = load_settings(**overrides)
    except ContourTwinError as exc:
        print(f"twin-server: {exc}", file=sys.stderr)
        return 2
    configure_logging(settings.log_level)
    sys.setswitchinterval(GIL_SWITCH_INTERVAL_S)
    try:
        app = create_app(settings, migrate=args.migrate)
    except ContourTwinError as exc:
        print(f"twin-server: {exc}", file=sys.stderr)
        return 2
    config = uvicorn.Config(
        app,
        host=settings.host,
        port=settings.port,
        log_level=settings.log_level.lower(),
        access_log=settings.access_log,
        server_header=False,
    )
    logging.getLogger("uvicorn.access").addFilter(_QuietPolls())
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
