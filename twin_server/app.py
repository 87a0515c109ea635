"""The twin's REST application: ``create_app(settings)`` wires settings, storage, machines, jobs.

Run it with ``twin-server`` (or ``uvicorn --factory twin_server.app:create_app``); settings from
``TWIN_*`` or the file named by ``TWIN_CONFIG_FILE``.
"""

from __future__ import annotations

import logging
import secrets
from collections.abc import AsyncIterator
from contextlib import asynccontextmanager

from fastapi import FastAPI
from sqlalchemy import Engine
from sqlalchemy.orm import Session

from shared.machine_file import load_machine
from twin_server.api.errors import install_error_handlers
from twin_server.api.guard import RequestGuard, allowed_host_names
from twin_server.api.openapi import install_openapi
from twin_server.api.routers import dashboard, jobs, machines, models, plans, system, toolpaths
from twin_server.controller.link import set_local_net_id
from twin_server.db.engine import check_schema, is_new_sqlite, make_engine, upgrade
from twin_server.db.models import MachineRow
from twin_server.history import HistoryWriter, plan_store, sample_store
from twin_server.planning import PlanService, ToolpathLoader
from twin_server.repositories.toolpaths import SqlToolpathRepository
from twin_server.services.health import HealthService, package_version
from twin_server.services.jobs import JobService
from twin_server.services.machines import MachineRegistry
from twin_server.services.models import ImproveService, ModelService
from twin_server.settings import TwinSettings, load_settings

API_PREFIX = "/api/v1"
log = logging.getLogger(__name__)


def resolve_api_token(settings: TwinSettings) -> str | None:
    """The token state-changing requests need: the setting; beyond loopback without a setting,
    one generated at first start (kept in ``token_file``, mode 600); on loopback, none.

    The log names the file, never the token: logs are read by more people than the operator.
    """
    if settings.api_token is not None:
        return settings.api_token.get_secret_value()
    if not settings.binds_beyond_loopback:
        return None
    path = settings.token_file
    if path.is_file():
        return path.read_text(encoding="utf-8").strip()
    token = secrets.token_urlsafe(32)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(token + "\n", encoding="utf-8")
    path.chmod(0o600)
    log.warning("generated an API token, kept in %s (mode 600): read it there", path)
    return token


def sync_machine_rows(engine: Engine, settings: TwinSettings) -> None:
    """Insert or update a ``machines`` row for every configured machine (jobs refer to them)."""
    with Session(engine) as session, session.begin():
        for cfg in settings.machines:
            session.merge(
                MachineRow(
                    id=cfg.id, name=cfg.id, machine_file=str(cfg.machine_file),
                    ams_net_id=cfg.ams_net_id, host=cfg.host, tcp_port=cfg.tcp_port,
                )
            )  # fmt: skip


def create_app(settings: TwinSettings | None = None, *, migrate: bool = False) -> FastAPI:
    """A new application with its own settings, database, machines and services.

    ``migrate`` upgrades the database schema first; otherwise a schema that is behind stops
    start-up with :class:`~twin_server.db.engine.SchemaError` saying what to run.

    Raises
    ------
    ConfigError
        A machine file is invalid.
    SchemaError
        The database schema is not at the migrations' head.
    """
    settings = settings if settings is not None else load_settings()
    if settings.local_ams_net_id is not None:
        set_local_net_id(settings.local_ams_net_id)
    url = settings.effective_database_url
    if migrate or is_new_sqlite(url):
        # A new SQLite database gets its schema by itself (zero set-up); anything else only
        # on request, since migrating a shared server's schema is the operator's decision.
        upgrade(url)
    engine = make_engine(
        url,
        connect_timeout_s=settings.db_connect_timeout_s,
        statement_timeout_s=settings.db_statement_timeout_s,
        pool_timeout_s=settings.db_pool_timeout_s,
    )
    check_schema(engine)
    registry = MachineRegistry(
        settings.machines,
        settings.status_poll_s,
        settings.status_stale_s,
        settings.ads_timeout_ms,
        settings.link_retry_max_s,
    )
    sync_machine_rows(engine, settings)
    toolpath_repo = SqlToolpathRepository(engine, settings.max_stored_toolpaths)
    plan_service = PlanService(
        engine, registry, ToolpathLoader(toolpath_repo), plan_store(engine),
        max_cycles=settings.max_interpolation_cycles,
    )  # fmt: skip
    writer = HistoryWriter(sample_store(engine), settings.max_pending_cycles)
    job_service = JobService(
        engine, registry, plan_service, sample_store(engine), writer,
        watchdog_s=settings.watchdog_s, ads_timeout_ms=settings.ads_timeout_ms,
        flush_s=settings.history_flush_s, retry_max_s=settings.storage_retry_max_s,
        final_state_wait_s=settings.final_state_wait_s,
        shutdown_flush_s=settings.shutdown_flush_s,
    )  # fmt: skip

    @asynccontextmanager
    async def lifespan(_app: FastAPI) -> AsyncIterator[None]:
        registry.start()
        job_service.start()
        try:
            yield
        finally:
            job_service.stop()
            registry.stop()
            engine.dispose()

    app = FastAPI(
        title="contour-twin",
        summary="Digital twin for five-axis machine tools: toolpaths, plans, jobs, history",
        version=package_version(),
        lifespan=lifespan,
        docs_url=None,  # served by the dashboard router from local assets (no CDN)
        redoc_url=None,
    )
    app.state.settings = settings
    app.state.machine = load_machine(settings.machine_file)
    app.state.engine = engine
    app.state.toolpath_repository = toolpath_repo
    app.state.machines = registry
    app.state.plans = plan_service
    app.state.jobs = job_service
    app.state.history_writer = writer
    app.state.api_token = resolve_api_token(settings)
    # Model versions: the promoted one of each machine is what its new plans use from now on.
    app.state.models = ModelService(
        engine, registry, plan_service, job_service, sample_store(engine)
    )
    app.state.models.load_promoted()
    app.state.improve = ImproveService(app.state.models)
    app.state.health = HealthService(engine, registry)
    install_error_handlers(app)
    install_openapi(app, [m.id for m in settings.machines])
    app.add_middleware(
        RequestGuard,
        allowed_hosts=allowed_host_names(settings),
        allowed_origins=settings.allowed_origins,
        api_prefix=API_PREFIX + "/",
    )
    for module in (toolpaths, plans, machines, jobs):
        app.include_router(module.router, prefix=API_PREFIX)
    app.include_router(models.router, prefix=API_PREFIX)
    app.include_router(system.router, prefix=API_PREFIX)
    app.include_router(dashboard.router)  # the web dashboard at / (twin_server/dashboard)
    return app
