"""The app factory and the ``serve`` entry point: FastAPI on uvicorn, a Localizer per map loaded in the lifespan."""

from __future__ import annotations

import faulthandler
import signal
from collections.abc import Sequence
from contextlib import asynccontextmanager
from pathlib import Path

from fastapi import FastAPI, Request, status
from fastapi.responses import JSONResponse
from fastapi.staticfiles import StaticFiles
from PIL import Image

from textinplace.config import ServiceConfig
from textinplace.service.auth import check_binding
from textinplace.service.metrics import Metrics, RequestMetrics
from textinplace.service.routes import STATIC, api, per_map, protected, public
from textinplace.service.runtime import served_maps, start, stop
from textinplace.service.uploads import BodySizeLimit
from textinplace.service.workers import Busy

DESCRIPTION = """Indoor localisation from one photo, re-ranked by the scene text it shares with the map.

Every endpoint but `/healthz` (and the page at `/`) needs `Authorization: Bearer <token>` when the service
has a token. Images go as the multipart field `image` or as a raw `image/jpeg` / `image/png` body."""


def create_app(
    maps: str | Path | Sequence[str | Path], config: ServiceConfig | None = None, token: str | None = None
) -> FastAPI:
    """The service over ``maps`` (a map folder, several, or one folder of maps: one per building; the
    first is also served under the plain /v1 routes); networks and maps load once, at start-up.

    Raises:
        MapError: as :func:`~textinplace.service.runtime.served_maps`.
    """
    config = config or ServiceConfig()
    served = served_maps([maps] if isinstance(maps, str | Path) else maps)
    Image.MAX_IMAGE_PIXELS = config.max_pixels  # PIL's decompression-bomb guard, set explicitly

    metrics = Metrics()

    @asynccontextmanager
    async def lifespan(app: FastAPI):
        runtimes = await start(served, config, metrics)
        app.state.runtimes, app.state.runtime = runtimes, next(iter(runtimes.values()))
        yield
        await stop(runtimes)

    app = FastAPI(
        title="textinplace",
        version="1",
        description=DESCRIPTION,
        lifespan=lifespan,
        openapi_url=None,  # served by routes.protected, behind the token
        docs_url=None,
        redoc_url=None,
    )
    app.state.token = token
    app.state.config = config
    app.include_router(api)
    app.include_router(per_map)
    app.include_router(protected)
    app.include_router(public)
    app.mount("/static", StaticFiles(directory=STATIC), name="static")
    app.add_exception_handler(Busy, busy_handler)
    app.add_middleware(RequestMetrics, metrics=metrics)
    app.add_middleware(BodySizeLimit, max_bytes=config.max_upload_bytes)
    return app


async def busy_handler(request: Request, error: Busy) -> JSONResponse:
    request.app.state.runtime.metrics.rejected.labels(error.pool).inc()
    retry = request.app.state.config.retry_after_s
    return JSONResponse(
        {"detail": str(error)}, status.HTTP_503_SERVICE_UNAVAILABLE, headers={"Retry-After": str(retry)}
    )


def serve(
    maps: str | Path | Sequence[str | Path], config: ServiceConfig | None = None, token: str | None = None
) -> None:
    """Run the service until interrupted (uvicorn; the access log shows paths, never headers). SIGUSR1
    prints every thread's stack to stderr (where a request that does not answer is waiting), and the
    service goes on.

    Raises:
        ValueError: a non-loopback host without a token, or no usable map.
    """
    import uvicorn

    faulthandler.register(signal.SIGUSR1, all_threads=True)
    config = config or ServiceConfig()
    check_binding(config.host, token)
    app = create_app(maps, config, token)
    uvicorn.run(app, host=config.host, port=config.port, log_level="info", server_header=False)
