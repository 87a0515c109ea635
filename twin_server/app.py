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
from sqlalchemy.engine import make_url

from shared.errors import ConfigError
from shared.machine_file import load_machine
from twin_server.api.errors import install_error_handlers
from twin_server.api.guard import RequestGuard, allowed_host_names
from twin_server.api.openapi import install_openapi
from twin_server.api.routers import dashboard, jobs, machines, models, plans, system, toolpaths
from twin_server.api.routers.fleet import router as fleet_router
from twin_server.controller.link import set_local_net_id
from twin_server.db.engine import check_schema, is_new_sqlite, make_engine, upgrade
from twin_server.fleet import Fleet
from twin_server.history import HistoryMaintenance, HistoryWriter, plan_store, sample_store
from twin_server.planning import PlanService, ToolpathLoader
from twin_server.repositories.machines import MachineRepository
from twin_server.repositories.models import ModelRepository
from twin_server.repositories.plans import PlanRepository
from twin_server.repositories.toolpaths import SqlToolpathRepository
from twin_server.services.fleet import FleetService
from twin_server.services.health import HealthService, package_version
from twin_server.services.jobs import JobService
from twin_server.services.machines import MachineRegistry
from twin_server.services.models import ImproveService, ModelService
from twin_server.settings import TwinSettings, load_settings
from twin_server.work import ThreadDispatcher, WorkDispatcher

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


def check_fleet_database(settings: TwinSettings) -> None:
    """Fleet mode needs PostgreSQL (leases, the work queue and fencing use its clock and row
    locks); raise :class:`ConfigError` saying so otherwise."""
    url = settings.effective_database_url
    if settings.fleet and make_url(url).get_backend_name() != "postgresql":
        raise ConfigError(
            f"TWIN_FLEET=true needs a PostgreSQL database (TWIN_DATABASE_URL="
            f"postgresql+psycopg://...), not {make_url(url).get_backend_name()} ({url}): "
            "SQLite serves a single server only"
        )


def create_app(settings: TwinSettings | None = None, *, migrate: bool = False) -> FastAPI:
    """A new application with its own settings, database, machines and services.

    ``migrate`` upgrades the database schema first; otherwise a schema that is behind stops
    start-up with :class:`~twin_server.db.engine.SchemaError` saying what to run.

    Raises
    ------
    ConfigError
        A machine file is invalid, or fleet mode without PostgreSQL.
    SchemaError
        The database schema is not at the migrations' head.
    """
    settings = settings if settings is not None else load_settings()
    if settings.local_ams_net_id is not None:
        set_local_net_id(settings.local_ams_net_id)
    check_fleet_database(settings)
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
    MachineRepository(engine).sync(settings.machines)
    # Fleet mode: leases, hand-over and the shared work queue (twin_server/fleet); else None.
    fleet = Fleet(engine, settings, registry) if settings.fleet else None
    work: WorkDispatcher = fleet.work if fleet is not None else ThreadDispatcher()
    toolpath_repo = SqlToolpathRepository(engine, settings.max_stored_toolpaths)
    model_repo = ModelRepository(engine)
    plan_service = PlanService(
        PlanRepository(engine, plan_store(engine)), model_repo, registry,
        ToolpathLoader(toolpath_repo), dispatcher=work,
        max_cycles=settings.max_interpolation_cycles,
    )  # fmt: skip
    writer = HistoryWriter(sample_store(engine), settings.max_pending_cycles)
    history_maintenance = HistoryMaintenance(engine, settings.history_retention_days)
    job_service = JobService(
        engine, registry, plan_service, sample_store(engine), writer,
        watchdog_s=settings.watchdog_s, ads_timeout_ms=settings.ads_timeout_ms,
        flush_s=settings.history_flush_s, retry_max_s=settings.storage_retry_max_s,
        final_state_wait_s=settings.final_state_wait_s,
        shutdown_flush_s=settings.shutdown_flush_s,
        ownership=fleet.keeper if fleet is not None else None,
    )  # fmt: skip
    if fleet is not None:
        fleet.bind(job_service)

    @asynccontextmanager
    async def lifespan(_app: FastAPI) -> AsyncIterator[None]:
        history_maintenance.start()  # today's partitions before the first sample
        if fleet is None:
            registry.start()
        job_service.start()
        if fleet is not None:
            fleet.start()  # acquires machines, recovers each, then polls it
        try:
            yield
        finally:
            if fleet is not None:
                fleet.stop_intake()
            job_service.stop()
            if fleet is not None:
                fleet.stop()  # releases the leases once the jobs have stopped
            registry.stop()
            history_maintenance.stop()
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
    app.state.work = work
    app.state.fleet = FleetService(
        registry, settings.replica_id, settings.workers, ttl_s=settings.lease_ttl_s,
        leases=fleet.leases if fleet is not None else None,
        replicas=fleet.replicas if fleet is not None else None,
    )  # fmt: skip
    app.state.history_maintenance = history_maintenance
    app.state.api_token = resolve_api_token(settings)
    # Model versions: the promoted one of each machine is what its new plans use from now on.
    app.state.models = ModelService(
        model_repo, registry, plan_service, job_service, sample_store(engine)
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
    app.include_router(fleet_router, prefix=API_PREFIX)
    app.include_router(dashboard.router)  # the web dashboard at / (twin_server/dashboard)
    return app
