"""The service: ``uvicorn nr3d_serve.app:app``. Wires settings, the ONNX runtime, Zenoh, routes and metrics.

Settings are read when the app starts (the lifespan), not at import, so importing this module is cheap and
never fails; a bad setting or a missing model stops start-up with a ConfigError / CheckpointError naming it.
"""

from __future__ import annotations

import logging
from collections.abc import AsyncIterator
from contextlib import asynccontextmanager
from dataclasses import dataclass, field
from typing import Any

from fastapi import FastAPI, Request
from fastapi.openapi.utils import get_openapi
from fastapi.responses import JSONResponse

from nr3d_serve import __version__
from nr3d_serve.http import ACT_PATH, ApiError, act_router, error_response, ops, v1
from nr3d_serve.malloc import tune_malloc
from nr3d_serve.metrics import Metrics
from nr3d_serve.runtime import OnnxPolicy
from nr3d_serve.settings import Settings, load_settings
from nr3d_serve.zenoh_node import ZenohNode

log = logging.getLogger("nr3d.serve")


class AnsweredActFilter(logging.Filter):
    """Drops uvicorn's access-log records of answered ``POST /v1/act`` requests (status below 400).

    uvicorn logs ``'%s - "%s %s HTTP/%s" %d'`` with args (client, method, path, http version, status). A robot
    posts 30 frames a second: one line each drowns every other line and, formatted and written, costs about
    1 ms a request (measured on 2 cores: HTTP overhead 7.65 -> 6.65 ms p50 without them). Refusals still
    appear, and ``nr3d_requests_total`` counts every request.
    """

    def filter(self, record: logging.LogRecord) -> bool:
        a = record.args
        if isinstance(a, tuple) and len(a) == 5 and a[1] == "POST" and str(a[2]).split("?")[0] == "/v1/act":
            return not (isinstance(a[4], int) and a[4] < 400)
        return True


@dataclass
class Service:
    """What the routes need: read-only after start-up."""

    settings: Settings
    metrics: Metrics = field(default_factory=Metrics)
    policy: OnnxPolicy | None = None
    zenoh: ZenohNode | None = None


def _count(request: Request, outcome: str) -> None:
    service = getattr(request.app.state, "service", None)
    if service is not None:
        service.metrics.requests.labels("http", outcome).inc()


def create_app(settings: Settings | None = None) -> FastAPI:
    """A fresh app; ``settings=None`` reads ``NR3D_*`` from the environment at start-up."""

    @asynccontextmanager
    async def lifespan(app: FastAPI) -> AsyncIterator[None]:
        s = settings if settings is not None else load_settings()
        if s.malloc_tuning:
            tune_malloc()
        service = Service(settings=s)
        m = service.metrics
        service.policy = OnnxPolicy(
            s.model_path(),
            threads=s.threads,
            max_batch=s.max_batch,
            batch_window_ms=s.batch_window_ms,
            seed=s.seed,
            max_image_pixels=s.max_image_pixels,
            on_batch=m.observe_batch,
            providers=s.providers,
            concurrent_runs=s.concurrent_runs,
            jpeg_reduced_decode=s.jpeg_reduced_decode,
        )
        m.model_loaded.set(1)
        log.info("policy %s loaded from %s", service.policy.spec.model_id, service.policy.path)
        app.state.service = service
        access = logging.getLogger("uvicorn.access")
        quiet = None if s.access_log_act else AnsweredActFilter()
        if quiet is not None:
            access.addFilter(quiet)
        try:
            if s.zenoh_enabled:
                service.zenoh = ZenohNode(service.policy, s, m)
                service.zenoh.start()
            yield
        finally:
            if service.zenoh is not None:
                service.zenoh.close()
            service.policy.close()
            m.model_loaded.set(0)
            if quiet is not None:
                access.removeFilter(quiet)

    app = FastAPI(
        title="nr3d policy service",
        version=__version__,
        description="NoReal3D policy inference over HTTP (this API) and Zenoh (docs/protocol.md).",
        lifespan=lifespan,
    )
    app.include_router(ops)
    app.include_router(v1)
    app.include_router(act_router)

    @app.exception_handler(ApiError)
    async def _api_error(request: Request, exc: ApiError) -> JSONResponse:
        if request.url.path == ACT_PATH:  # every refusal of /v1/act, wherever it was raised, by outcome
            _count(request, exc.code)
        return error_response(exc.status_code, exc.code, str(exc.detail), exc.headers)

    @app.exception_handler(Exception)
    async def _internal_error(request: Request, exc: Exception) -> JSONResponse:
        # a bug: answered 500 and counted; uvicorn still logs the traceback (Starlette re-raises it)
        if request.url.path == ACT_PATH:
            _count(request, "internal")
        return error_response(500, "internal", f"internal error ({type(exc).__name__}); see the service log")

    def openapi() -> dict[str, Any]:
        # name the loaded policy's cameras as the multipart parts of /v1/act
        if app.openapi_schema is None:
            schema = get_openapi(
                title=app.title, version=app.version, description=app.description, routes=app.routes
            )
            service = getattr(app.state, "service", None)
            if service is not None and service.policy is not None:
                body = schema["paths"]["/v1/act"]["post"]["requestBody"]["content"]["multipart/form-data"][
                    "schema"
                ]
                for cam in service.policy.spec.camera_names:
                    body["properties"][cam] = {
                        "type": "string",
                        "format": "binary",
                        "description": "JPEG or PNG",
                    }
                state = ["state"] if service.policy.spec.state_dim else []
                body["required"] = [*service.policy.spec.camera_names, *state]
                app.openapi_schema = schema
            return schema
        return app.openapi_schema

    app.openapi = openapi  # type: ignore[method-assign]
    return app


app = create_app()
