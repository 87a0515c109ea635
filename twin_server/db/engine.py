"""Engine construction and the schema-version check the app runs at start-up."""

from __future__ import annotations

from pathlib import Path
from typing import Any

from alembic.config import Config
from alembic.runtime.migration import MigrationContext
from alembic.script import ScriptDirectory
from sqlalchemy import Engine, create_engine, event
from sqlalchemy.engine import make_url

from shared.errors import ContourTwinError
from shared.resources import data_dir

PACKAGE_DATA = Path(__file__).resolve().parents[1] / "_data"
"""The wheel's copy of ``migrations/`` (setup.py); a checkout uses its top-level folder."""


def migrations_dir() -> Path:
    """The Alembic script directory: the installed package's copy or the checkout's."""
    return data_dir("migrations", PACKAGE_DATA)


class SchemaError(ContourTwinError, RuntimeError):
    """The database schema is missing or behind the code's migrations."""


def make_engine(
    url: str,
    *,
    connect_timeout_s: int = 5,
    statement_timeout_s: float = 30.0,
    pool_timeout_s: float = 10.0,
) -> Engine:
    """An engine for ``url``; SQLite gets WAL, foreign keys and a busy timeout.

    On PostgreSQL every connection has a connect timeout (psycopg ``connect_timeout``, whole
    seconds, at least 2 as libpq requires) and a server-side ``statement_timeout``, and taking a
    connection from the pool waits at most ``pool_timeout_s``: a database that stops answering
    makes calls fail instead of hanging, except a statement already sent to a server whose
    processes are stopped, which returns when they resume (the server's timers are stopped too).
    Nothing on the streaming path waits on the database (docs/robustness-recovery.md).
    """
    parsed = make_url(url)
    kwargs: dict[str, Any] = {"future": True}
    if parsed.get_backend_name() == "sqlite":
        kwargs["connect_args"] = {"timeout": 30, "check_same_thread": False}
        if parsed.database and parsed.database != ":memory:":
            Path(parsed.database).parent.mkdir(parents=True, exist_ok=True)
    else:
        kwargs["pool_pre_ping"] = True
        kwargs["pool_timeout"] = pool_timeout_s
        if parsed.get_backend_name() == "postgresql":
            kwargs["connect_args"] = {
                "connect_timeout": max(2, connect_timeout_s),
                "options": f"-c statement_timeout={round(statement_timeout_s * 1000)}",
            }
    engine = create_engine(url, **kwargs)
    if parsed.get_backend_name() == "sqlite":

        @event.listens_for(engine, "connect")
        def _sqlite_pragmas(dbapi_conn: Any, _record: Any) -> None:
            cur = dbapi_conn.cursor()
            cur.execute("PRAGMA journal_mode=WAL")
            cur.execute("PRAGMA synchronous=NORMAL")
            cur.execute("PRAGMA foreign_keys=ON")
            cur.close()

    return engine


def alembic_config(url: str) -> Config:
    """Alembic configuration pointing at the project's migrations and ``url``."""
    cfg = Config()
    cfg.set_main_option("script_location", str(migrations_dir()))
    cfg.set_main_option("sqlalchemy.url", url.replace("%", "%%"))
    return cfg


def upgrade(url: str, revision: str = "head") -> None:
    """``alembic upgrade head`` programmatically."""
    from alembic import command

    command.upgrade(alembic_config(url), revision)


def schema_revisions(engine: Engine) -> tuple[set[str], set[str]]:
    """The database's current Alembic revisions and the code's heads."""
    url = engine.url.render_as_string(hide_password=False)
    script = ScriptDirectory.from_config(alembic_config(url))
    with engine.connect() as conn:
        current = set(MigrationContext.configure(conn).get_current_heads())
    return current, set(script.get_heads())


def is_new_sqlite(url: str) -> bool:
    """``url`` is a SQLite database without any table yet (no file, or an empty one)."""
    if make_url(url).get_backend_name() != "sqlite":
        return False
    engine = make_engine(url)
    try:
        with engine.connect() as conn:
            count = conn.exec_driver_sql("SELECT count(*) FROM sqlite_master").scalar()
    finally:
        engine.dispose()
    return not count


def check_schema(engine: Engine) -> None:
    """Raise :class:`SchemaError` unless the database is at the migrations' head; the message
    gives the exact command for this database."""
    current, heads = schema_revisions(engine)
    if current != heads:
        have = ", ".join(sorted(current)) or "empty"
        url = engine.url.render_as_string(hide_password=True)
        raise SchemaError(
            f"database schema is at {have}, the code needs {', '.join(sorted(heads))}: run "
            f"`twin-server --migrate` once with the same settings (database {url}), or "
            f"`TWIN_DATABASE_URL='{url}' alembic upgrade head` from a checkout"
        )
