"""The HTTP endpoints: versioned JSON under /v1, health, metrics, and the page's static files.

Each map route is served twice: under ``/v1`` for the first map served, and under ``/v1/maps/{name}``
for the map of that name (``GET /v1/maps`` lists them)."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

from fastapi import APIRouter, Depends, HTTPException, Query, Request, Response, status
from fastapi import Path as PathParam
from fastapi.openapi.docs import get_swagger_ui_html
from fastapi.responses import FileResponse, JSONResponse
from prometheus_client import CONTENT_TYPE_LATEST, generate_latest

from textinplace.mapstore import BUILDING_NAME
from textinplace.service.auth import require_token
from textinplace.service.models import (
    ERRORS,
    STREAM_ID,
    AddedImage,
    AddImageOptions,
    Health,
    LocalizeAnswer,
    LocalizeOptions,
    MapInfo,
    Problem,
    RemovedImage,
)
from textinplace.service.runtime import Runtime
from textinplace.service.uploads import IMAGE_BODY, read_upload

STATIC = Path(__file__).parent / "static"


def get_runtime(request: Request) -> Runtime:
    """The runtime of the map the path names (``/v1/maps/{name}/...``), else of the first map.

    Raises:
        HTTPException: 404 for a name no served map has.
    """
    name = request.path_params.get("name")
    if name is None:
        return request.app.state.runtime
    runtime = request.app.state.runtimes.get(name)
    if runtime is None:
        raise HTTPException(status.HTTP_404_NOT_FOUND, f"no map named {name!r} is served; GET /v1/maps lists them")
    return runtime


def map_name(name: Annotated[str, PathParam(pattern=f"^{BUILDING_NAME}$", description="a served map")]) -> str:
    return name


RuntimeDep = Annotated[Runtime, Depends(get_runtime)]
NO_MAP = {404: {"model": Problem, "description": "no served map of this name"}}
api = APIRouter(prefix="/v1", dependencies=[Depends(require_token)], responses={401: ERRORS[401]})
per_map = APIRouter(
    prefix="/v1/maps/{name}",
    dependencies=[Depends(require_token), Depends(map_name)],
    responses={401: ERRORS[401], **NO_MAP},
)
protected = APIRouter(dependencies=[Depends(require_token)])
public = APIRouter()


LOCALIZE = {
    "response_model": LocalizeAnswer,
    "openapi_extra": {"requestBody": IMAGE_BODY},
    "responses": {code: ERRORS[code] for code in (413, 415, 422, 503)},
    "summary": "Where was this photo taken?",
}


@api.post("/localize", **LOCALIZE)
@per_map.post("/localize", **LOCALIZE)
async def localize(
    request: Request, options: Annotated[LocalizeOptions, Query()], runtime: RuntimeDep
) -> LocalizeAnswer:
    """The photo (multipart field ``image`` or a raw image body) against the map: the candidates best
    first, the query's texts with boxes, the floor, a confidence and a ROS-shaped pose with covariance."""
    return await runtime.localize(await read_upload(request), options)


ADD = {
    "response_model": AddedImage,
    "status_code": status.HTTP_201_CREATED,
    "openapi_extra": {"requestBody": IMAGE_BODY},
    "responses": {
        409: {"model": Problem, "description": "an image of this name and pose is already in the map"},
        **{code: ERRORS[code] for code in (413, 415, 422, 503)},
    },
    "summary": "Add a mapping image with its pose",
}


@api.post("/images", **ADD)
@per_map.post("/images", **ADD)
async def add_image(request: Request, options: Annotated[AddImageOptions, Query()], runtime: RuntimeDep) -> AddedImage:
    """Answers once the image is durably in the map and every later search can retrieve it."""
    return await runtime.add(await read_upload(request), options)


REMOVE = {
    "response_model": RemovedImage,
    "responses": {404: {"model": Problem, "description": "no image with this key in the map"}, 503: ERRORS[503]},
    "summary": "Remove a map image by its key",
}


@api.delete("/images/{key:path}", **REMOVE)
@per_map.delete("/images/{key:path}", **REMOVE)
async def remove_image(key: str, runtime: RuntimeDep) -> RemovedImage:
    """Answers once the image is durably out of the map and no later search can retrieve it; the
    map-learned text statistics no longer count it."""
    return await runtime.remove(key)


MAP_INFO = {"response_model": MapInfo, "summary": "The map: configuration, fingerprint, images per floor"}


@api.get("/map", **MAP_INFO)
@per_map.get("", **MAP_INFO)
def map_info(runtime: RuntimeDep) -> MapInfo:
    return runtime.map_info()


@api.get("/maps", response_model=list[MapInfo], summary="The maps served (one per building), first the default")
def maps(request: Request) -> list[MapInfo]:
    return [runtime.map_info() for runtime in request.app.state.runtimes.values()]


STREAM = {
    "status_code": status.HTTP_204_NO_CONTENT,
    "responses": {404: {"model": Problem, "description": "no such stream"}},
    "summary": "Forget a stream's state",
}


@api.delete("/streams/{stream_id}", **STREAM)
@per_map.delete("/streams/{stream_id}", **STREAM)
def drop_stream(stream_id: Annotated[str, PathParam(pattern=STREAM_ID)], runtime: RuntimeDep) -> Response:
    if not runtime.drop_stream(stream_id):
        raise HTTPException(status.HTTP_404_NOT_FOUND, "no such stream")
    return Response(status_code=status.HTTP_204_NO_CONTENT)


THUMBNAIL = {
    "response_class": Response,
    "responses": {200: {"content": {"image/jpeg": {}}}, 404: {"model": Problem, "description": "no such key"}},
    "summary": "A small JPEG of a map image, by its map key",
}


@api.get("/thumbnails/{key:path}", **THUMBNAIL)
@per_map.get("/thumbnails/{key:path}", **THUMBNAIL)
def thumbnail(key: str, runtime: RuntimeDep) -> Response:
    """``X-Scale`` is the thumbnail's width over the image's: multiply box corners by it."""
    data, scale = runtime.thumbnail(key)
    return Response(data, media_type="image/jpeg", headers={"X-Scale": f"{scale:.6f}"})


@public.get("/healthz", response_model=Health, summary="Liveness (no token needed)")
def healthz() -> Health:
    return Health()


@protected.get("/metrics", response_class=Response, summary="Prometheus metrics")
def metrics(runtime: RuntimeDep) -> Response:
    return Response(generate_latest(runtime.metrics.registry), media_type=CONTENT_TYPE_LATEST)


@protected.get("/openapi.json", include_in_schema=False)
def openapi(request: Request) -> JSONResponse:
    return JSONResponse(request.app.openapi())


@protected.get("/docs", include_in_schema=False)
def docs() -> Response:
    return get_swagger_ui_html(openapi_url="/openapi.json", title="textinplace")


@public.get("/", include_in_schema=False)
def page() -> FileResponse:
    """The page for a person (static; every call it makes carries the token typed into it)."""
    return FileResponse(STATIC / "index.html")
