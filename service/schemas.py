"""Request and response bodies (pydantic, strict: ``1.0`` or ``false`` is no integer)."""

from __future__ import annotations

from typing import Any

from pydantic import BaseModel, ConfigDict, Field

from models.pipeline import OutputSpace
from models.question import QuestionType
from storage.tours import TourStatus

__all__ = [
    "AskRequest",
    "AskResponse",
    "EgocentricMask",
    "ErrorBody",
    "FrameRef",
    "Health",
    "IngestProgress",
    "Instance",
    "MapPlacement",
    "Parsed",
    "PartAck",
    "TopdownMask",
    "TourCreate",
    "TourOut",
    "TourPage",
    "UploadStatus",
]


class _Strict(BaseModel):
    model_config = ConfigDict(strict=True, extra="forbid")


class TourCreate(_Strict):
    name: str | None = Field(default=None, max_length=200, examples=["kitchen walk, Tuesday"])


class MapPlacement(_Strict):
    """A top-down grid in the world: ``origin_m`` is the world (x, y) of the outer corner of
    cell (0, 0); rows run along +y, columns along +x (the tour's ``emqa.map`` convention)."""

    origin_m: tuple[float, float]
    cell_m: float
    rows: int
    cols: int


class IngestProgress(_Strict):
    parts_stored: int
    parts_in_memory: int
    frames_stored: int
    frames_in_memory: int
    running: bool


class SourceOut(_Strict):
    """How the tour's recording is read (resolved by its first part)."""

    color_topic: str
    depth_topic: str
    calibration_topic: str
    pose_topics: list[str] = Field(description="moving, then static (tf_static) pose topics")
    camera_frame: str | None
    up: str = Field(description="z, y, -y or auto")
    up_rotation: list[float] = Field(description="row-major 3x3 world rotation making +z up")


class TourOut(_Strict):
    id: str = Field(examples=["3f9c0a1b2c3d4e5f"])
    name: str | None
    status: TourStatus
    frames: int = Field(description="frames stored")
    frames_in_memory: int
    parts: int
    map: MapPlacement | None = Field(description="the memory's grid; null before any frame")
    model: str = Field(description="version of the model serving this tour")
    ingest: IngestProgress
    last_error: str | None
    source: SourceOut | None = Field(
        default=None, description="how the recording is read; null before the first part"
    )


class TourPage(_Strict):
    tours: list[TourOut]
    total: int
    offset: int
    limit: int


class PartAck(_Strict):
    part: int
    frames: int
    first_frame: int = Field(description="tour-wide index of the part's first frame")
    sha256: str
    created: bool = Field(description="false when this part was already stored (no change)")
    tour: TourOut


class UploadStatus(_Strict):
    part: int
    offset: int = Field(description="bytes the server holds: where the next chunk starts")
    length: int | None = Field(description="the part's declared size; null before any chunk")
    complete: bool = Field(description="the part is stored")
    ack: PartAck | None = Field(default=None, description="the stored part, on completion")


class AskRequest(_Strict):
    model_config = ConfigDict(
        strict=True,
        extra="forbid",
        json_schema_extra={
            "examples": [
                {"question": "where did you last see the couch?", "output": "topdown"},
                {"question": "where is my pillow?", "output": "egocentric", "frames": [0, 12]},
            ]
        },
    )

    question: str = Field(min_length=1, max_length=500)
    output: OutputSpace = Field(default=OutputSpace.TOPDOWN, strict=False)  # a JSON string
    frames: list[int] | None = Field(
        default=None, description="egocentric: frames to draw the answer in (default: where "
        "the answer was seen, a bounded number)")  # fmt: skip


class Parsed(_Strict):
    type: QuestionType
    category: str


class TopdownMask(MapPlacement):
    png_base64: str = Field(description="PNG, 0/255, row r = map row r (+y downwards)")
    threshold: float


class FrameRef(_Strict):
    index: int
    stamp_ns: int | None


class Instance(_Strict):
    centroid_m: tuple[float, float] = Field(description="world x, y in metres")
    area_m2: float
    first_seen: FrameRef | None
    last_seen: FrameRef | None


class EgocentricMask(_Strict):
    frame: FrameRef
    width: int
    height: int
    png_base64: str


class AskResponse(_Strict):
    question: str
    parsed: Parsed
    frames_in_memory: int
    topdown: TopdownMask
    instances: list[Instance]
    egocentric: list[EgocentricMask] | None
    # the answer probability at which a cell's pixels are in the egocentric masks
    egocentric_threshold: float | None = None
    model: str
    elapsed_ms: float


class ErrorBody(_Strict):
    error: str = Field(examples=["TourNotFound"])
    message: str = Field(examples=["no tour with id '0123456789abcdef'"])
    detail: Any = None


class Health(_Strict):
    status: str
    version: str
    model: str
