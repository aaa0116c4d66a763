"""The HTTP service: ``create_app(settings, engine=None)`` -> a FastAPI app serving one vanp model.

Routes (see docs/api.md): ``POST /predict`` (JSON with base64 frames, or multipart/form-data),
``GET /healthz``, ``GET /readyz``, ``GET /metadata``, ``GET /metrics`` (:mod:`service.routes`), OpenAPI
at ``/docs``, the Open Inference Protocol v2 (:mod:`service.oip`) and ``POST /admin/reload``
(:mod:`service.admin`). This module only wires them:
the state and its background model loading (:mod:`service.state`), the body-limit and metrics
middleware (:mod:`service.middleware`), the error renderers (:mod:`service.errors`) and the OpenAPI
schema, which describes the loaded model's frame count once it is known.

Under load inference never runs on the event loop: decoding goes to the threadpool and model runs go
through the micro-batcher's worker threads (:mod:`service.predict`). A lone request to a fast model is
the exception (:mod:`service.inline`).
"""

from __future__ import annotations

import logging
from collections.abc import AsyncIterator
from contextlib import asynccontextmanager
from typing import Any

from fastapi import FastAPI

from service import admin, oip, routes
from service.engine import Engine
from service.errors import ApiError, install_error_handlers
from service.metrics import ServiceMetrics
from service.middleware import LimitAndObserve
from service.openapi import predict_openapi
from service.settings import Settings
from service.state import ReadyHook, ServiceState

log = logging.getLogger(__name__)


def create_app(
    settings: Settings | None = None, engine: Engine | None = None, *, on_ready: list[ReadyHook] | None = None
) -> FastAPI:
    """The FastAPI app; loads ``settings.model`` in the background unless an ``engine`` is given.

    ``on_ready`` hooks get the app's :class:`~service.reload.PredictorSlot` once the model is ready.
    """
    settings = settings or Settings()
    state = ServiceState(settings=settings, metrics=ServiceMetrics())
    hooks = list(on_ready or [])

    @asynccontextmanager
    async def lifespan(app: FastAPI) -> AsyncIterator[None]:
        state.start_loading(engine, hooks)
        yield
        state.close()

    app = FastAPI(
        title="vanp",
        summary="VANP visual navigation policy: six camera frames + a local goal -> 20 velocity commands.",
        version=oip.package_version(),
        lifespan=lifespan,
    )
    app.state.vanp = state
    app.add_middleware(LimitAndObserve, settings=settings, metrics=state.metrics)
    install_error_handlers(app)
    app.include_router(routes.router)
    app.include_router(oip.router)
    app.include_router(admin.router)
    given = engine.contract.input.n_frames if engine is not None else None
    built_for: list[int | None] = [None]  # the τP the cached schema describes

    def openapi() -> dict[str, Any]:
        """The schema, rebuilt once the loaded model's τP is known (before that: any count)."""
        n_frames = state.engine.contract.input.n_frames if state.engine is not None else given
        if app.openapi_schema is None or built_for[0] != n_frames:
            app.openapi_schema = predict_openapi(app, n_frames, settings)
            built_for[0] = n_frames
        return app.openapi_schema

    app.openapi = openapi  # type: ignore[method-assign]
    return app


__all__ = ["ApiError", "ReadyHook", "ServiceState", "create_app"]
