"""The service's typed requests and answers (pydantic): what /openapi.json documents.

The ``pose`` block is shaped like ROS 2 ``geometry_msgs/PoseWithCovarianceStamped``, so a ROS bridge
copies it field by field.
"""

from __future__ import annotations

from typing import Literal

from pydantic import BaseModel, ConfigDict, Field

from textinplace.config import RerankConfig

STREAM_ID = r"^[A-Za-z0-9_.-]{1,64}$"
IMAGE_NAME = r"^[A-Za-z0-9_-][A-Za-z0-9_.-]{0,79}$"
RERANK = RerankConfig()


class LocalizeOptions(BaseModel):
    """Query parameters of POST /v1/localize."""

    model_config = ConfigDict(extra="forbid")

    top: int = Field(5, ge=1, le=100, description="answers returned (the pose's covariance uses them)")
    k: int = Field(RERANK.top_k, ge=1, le=1000, description="VPR candidates re-ranked by text")
    filters: Literal["digits", "idf", "digits,idf", "idf,digits", "none"] = Field(
        ",".join(RERANK.filters), description="text filters, in order ('none': every text takes part)"
    )
    score: Literal["paper", "chars", "fuzzy"] = Field(RERANK.score, description="text score")
    stream: str | None = Field(
        None,
        pattern=STREAM_ID,
        description="a stream id (one camera's frames, in time order): the floor belief and the texts of the "
        "last seconds carry over; re-ranking then uses the service's filters, score and k",
    )
    timestamp: float | None = Field(
        None, ge=0, le=1e11, description="the frame's time (s): the pose's stamp and, in a stream, the fusion's clock"
    )
    height: float | None = Field(
        None,
        ge=-1e4,
        le=1e4,
        description="in a stream, the camera's height (m, any fixed origin: a robot's odometry z, a barometer): "
        "a change of a storey or more moves the floor belief to the floor the ride reached",
    )

    def rerank(self) -> RerankConfig:
        filters = () if self.filters == "none" else tuple(self.filters.split(","))
        return RerankConfig(top_k=self.k, filters=filters, score=self.score)


class AddImageOptions(BaseModel):
    """Query parameters of POST /v1/images: the pose as fields, or a name ``@x@y@floor@heading@name@.jpg``."""

    model_config = ConfigDict(extra="forbid")

    name: str | None = Field(
        None,
        max_length=200,
        description="the image's name ([A-Za-z0-9_.-]), or '@x@y@floor@heading@name@.jpg' carrying the pose; "
        "default: the uploaded file's name",
    )
    x: float | None = Field(None, ge=-1e6, le=1e6, description="metres")
    y: float | None = Field(None, ge=-1e6, le=1e6, description="metres")
    floor: int | None = Field(None, ge=-1000, le=1000)
    heading: float | None = Field(None, ge=-360, le=360, description="degrees")
    building: str | None = Field(
        None, max_length=64, description="the image's building: needed in a map of several buildings"
    )


class TextBoxOut(BaseModel):
    text: str
    score: float = Field(description="the recogniser's confidence")
    quad: list[tuple[float, float]] = Field(description="four corners [x, y] in the image's pixels")


class CandidateOut(BaseModel):
    rank: int
    vpr_rank: int
    key: str = Field(description="the map key; GET /v1/thumbnails/{key} shows it")
    x: float
    y: float
    building: str | None = Field(None, description="the image's building in a map of several buildings")
    floor: int
    heading: float | None
    distance: float = Field(description="squared L2 distance of the global descriptors")
    text_score: float
    matched_texts: list[str] = Field(description="the query's texts this image shares")
    matched_boxes: list[TextBoxOut] = Field(description="where the matched texts are in the map image")


class Time(BaseModel):
    sec: int
    nanosec: int


class Header(BaseModel):
    stamp: Time
    frame_id: str = Field("map", description="the building's map frame: BUILDING/map (map: one unnamed map)")


class Point(BaseModel):
    x: float
    y: float
    z: float


class Quaternion(BaseModel):
    x: float
    y: float
    z: float
    w: float


class Pose(BaseModel):
    position: Point
    orientation: Quaternion


class PoseWithCovariance(BaseModel):
    pose: Pose
    covariance: list[float] = Field(
        min_length=36, max_length=36, description="row-major 6x6 over (x, y, z, roll, pitch, yaw)"
    )


class PoseWithCovarianceStamped(BaseModel):
    header: Header
    pose: PoseWithCovariance


class LocalizeAnswer(BaseModel):
    query_texts: list[str] = Field(description="the query's normalised, filtered texts used for re-ranking")
    text_boxes: list[TextBoxOut] = Field(description="every text read in the query, with its box")
    building: str | None = Field(None, description="the answered building in a map of several buildings")
    floor: int | None = Field(description="the answered floor")
    confidence: float = Field(ge=0, le=1)
    floor_posterior: dict[str, float] = Field(
        description="floor -> belief; BUILDING/FLOOR -> belief in a map of several buildings"
    )
    candidates: list[CandidateOut]
    pose: PoseWithCovarianceStamped | None = Field(description="None when the map has no candidate")
    seconds: dict[str, float] = Field(description="seconds per stage")
    stream: str | None = None
    support: list[dict] = Field(description="in a stream: earlier frames whose texts support the answer")


class AddedImage(BaseModel):
    key: str
    x: float
    y: float
    floor: int
    heading: float | None
    texts: list[TextBoxOut]
    images: int = Field(description="images in the map after this one")


class RemovedImage(BaseModel):
    key: str
    images: int = Field(description="images in the map after the removal")


class MapInfo(BaseModel):
    name: str = Field(description="the name the map is served under: its building, else its folder's name")
    building: str | None = Field(description="the building the map is of (textinplace map building)")
    buildings: list[str] = Field([], description="the buildings its images are of (several: a merged campus)")
    frame_id: str = Field(description="the map frame of this map's poses")
    fingerprint: str
    model: dict = Field(description="the model configuration the map was built with")
    rerank: dict = Field(description="the default re-ranking configuration")
    images: int
    images_per_floor: dict[str, int] = Field(description='images per floor: "3", or "BUILDING/3" in a map of several')


class Health(BaseModel):
    status: Literal["ok"] = "ok"


class Problem(BaseModel):
    detail: str


ERRORS = {
    401: {"model": Problem, "description": "no or a wrong bearer token"},
    413: {"model": Problem, "description": "the upload or its pixel count is over the limit"},
    415: {"model": Problem, "description": "not an image"},
    422: {"model": Problem, "description": "a damaged image or a bad parameter"},
    503: {"model": Problem, "description": "the queue is full; retry after Retry-After seconds"},
}
