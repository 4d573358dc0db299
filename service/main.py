"""The FastAPI app factory: settings, store, storage, executor and supervisor wired per app."""

from __future__ import annotations

import logging
from collections.abc import AsyncIterator
from contextlib import asynccontextmanager

from fastapi import FastAPI

from service import body_limit, errors, head, pagination
from service.routers import algorithms, datasets, health, jobs, uploads
from workers.settings import Settings
from workers.storage import Storage
from workers.store import Store

log = logging.getLogger(__name__)


def create_app(settings: Settings | None = None) -> FastAPI:
    """A new app; the executor (local pool or Celery) starts with the app's lifespan."""
    settings = settings or Settings()
    settings.check_deployable()
    settings.data_dir.mkdir(parents=True, exist_ok=True)

    @asynccontextmanager
    async def lifespan(app: FastAPI) -> AsyncIterator[None]:
        from workers.executors import LocalExecutor, make_executor
        from workers.supervisor import Supervisor, recover_on_start

        executor = make_executor(settings)
        app.state.executor = executor
        if isinstance(executor, LocalExecutor):
            resent = recover_on_start(app.state.store, executor, settings.retention_days)
            if resent:
                log.info("resubmitted %d queued jobs after a restart", resent)
        supervisor = Supervisor(settings, executor)
        supervisor.start()
        try:
            yield
        finally:
            supervisor.stop()
            executor.shutdown()

    app = FastAPI(
        title="Tomoseg",
        version="0.1.0",
        summary="Tomographic reconstruction and segmentation from limited projection data.",
        lifespan=lifespan,
    )
    app.state.settings = settings
    app.state.store = Store(settings.store_url)
    app.state.storage = Storage(settings.data_dir)
    errors.install(app)
    body_limit.install(app, settings.max_json_bytes, settings.upload_idle_timeout_s)
    head.install(app)
    for module in (health, algorithms, datasets, uploads, jobs):
        app.include_router(module.router)
    pagination.document_page_size(app, settings.max_page_size)
    return app
