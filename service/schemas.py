"""Request and response bodies (pydantic, strict: ``1.0`` or ``false`` is no integer)."""

from __future__ import annotations

from typing import Any

from pydantic import BaseModel, ConfigDict, Field

from models.pipeline import OutputSpace
from models.question import QuestionKind, QuestionType
from storage.tours import TourStatus

__all__ = [
    "AskRequest",
    "AskResponse",
    "CellBox",
    "CountAnswer",
    "CountedInstance",
    "EgocentricMask",
    "ErrorBody",
    "FrameRef",
    "FrameSpan",
    "Health",
    "IngestProgress",
    "Instance",
    "MapPlacement",
    "ObjectAnswer",
    "Parsed",
    "PartAck",
    "RoomAnswer",
    "RoomOut",
    "TopdownMask",
    "TourCreate",
    "TourOut",
    "TourPage",
    "UploadStatus",
    "WhenAnswer",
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
                {"question": "how many chairs did you see?"},
                {"question": "when did you last see the settee?"},
                {"question": "show me the table and the chairs"},
                {"question": "which room is the bed in?"},
                {"question": "what is in the kitchen?"},
                {"question": "where is the sink in the bathroom?"},
            ]
        },
    )

    question: str = Field(
        min_length=1, max_length=500,
        description="free phrasing about where things are (docs/api.md, 'Questions'): where "
        "is X, show me / find X, is there an X, how many Xs, when did you (first|last) see X, "
        "where are X and Y, which room is X in, what is in the ROOM, where is X in the "
        "ROOM")  # fmt: skip
    output: OutputSpace = Field(default=OutputSpace.TOPDOWN, strict=False)  # a JSON string
    frames: list[int] | None = Field(
        default=None, description="egocentric: frames to draw the answer in (default: where "
        "the answer was seen, a bounded number)")  # fmt: skip


class Parsed(_Strict):
    type: QuestionType
    category: str | None = Field(description="the (first) object; null for 'what is in the "
                                 "kitchen?' (the room it names is in rooms.room)")  # fmt: skip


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


class CellBox(_Strict):
    """A box of map cells: rows ``row0 <= r < row1``, columns ``col0 <= c < col1``, and its
    world corners in metres."""

    row0: int
    row1: int
    col0: int
    col1: int
    min_m: tuple[float, float] = Field(description="world x, y of the box's outer corner")
    max_m: tuple[float, float] = Field(description="world x, y of the opposite corner")


class CountedInstance(_Strict):
    centroid_m: tuple[float, float] = Field(description="world x, y in metres")
    area_m2: float
    box: CellBox
    png_base64: str = Field(description="PNG, 0/255, of the instance's cells in its box "
                            "(row r = map row box.row0 + r)")  # fmt: skip
    first_seen: FrameRef | None
    last_seen: FrameRef | None


class CountAnswer(_Strict):
    count: int = Field(description="instances of the object in the answer mask")
    min_area_m2: float = Field(description="smaller connected regions are not counted")
    instances: list[CountedInstance]


class FrameSpan(_Strict):
    first: FrameRef
    last: FrameRef


class WhenAnswer(_Strict):
    answer: FrameRef | None = Field(
        description="the sighting asked about: the last one (the first for 'first' questions)")
    first_seen: FrameRef | None
    last_seen: FrameRef | None
    spans: list[FrameSpan] = Field(
        description="runs of frames in which more than 10% of the answer's cells were observed "
        "(any of its cells, when no frame observed that many)")  # fmt: skip
    frame_step: int = Field(
        description="the memory's time resolution in frames (1 while the tour has at most 256 "
        "frames): frame indices are exact to this many frames")  # fmt: skip
    source: str = Field(description="where the times come from: 'memory' (each map cell's "
                        "observation bits, models.temporal)")  # fmt: skip


class RoomOut(_Strict):
    """A room of the memory's map (models.rooms: free space cut at door-wide constrictions,
    typed from the categories decoded in it)."""

    name: str = Field(examples=["bedroom 2"], description="its type, numbered when the map "
                      "has several of that type; 'room N' when untyped")  # fmt: skip
    type: str | None = Field(description="living_room, bedroom, kitchen, bathroom, office or "
                             "hall; null when nothing in it tells")  # fmt: skip
    area_m2: float
    centroid_m: tuple[float, float] = Field(description="world x, y in metres")
    box: CellBox
    png_base64: str = Field(description="PNG, 0/255, of the room's cells in its box "
                            "(row r = map row box.row0 + r)")  # fmt: skip
    contents: list[str] = Field(description="the categories decoded in the room, largest "
                                "area first")  # fmt: skip
    share: float | None = Field(
        default=None, description="room_of: the share of the object's answer cells in this "
        "room (or within 0.6 m of it); the shares sum to less than 1 when some lie in no "
        "room")  # fmt: skip


class RoomAnswer(_Strict):
    room: str | None = Field(description="the room type asked about (room_contents, or a "
                             "where-question narrowed to a room); null for room_of")  # fmt: skip
    rooms: list[RoomOut] = Field(description="room_of: the rooms the object's answer lies "
                                 "in, largest share first; otherwise the rooms of the type "
                                 "asked about")  # fmt: skip
    contents: list[str] = Field(description="room_contents: the categories decoded in those "
                                "rooms; room_of: those of the object's first room")  # fmt: skip
    found_types: list[str] = Field(description="the room types the memory's map has")
    reason: str | None = Field(
        default=None, description="why the answer is empty (a 200, as a where-question "
        "about something not seen): no_rooms (no room in the map yet), room_type_not_found "
        "(no room of the type asked about), object_not_found (room_of: an empty answer "
        "mask), outside_rooms (room_of: the answer lies in none of the map's rooms, e.g. in "
        "one seen only through a door)")  # fmt: skip


class ObjectAnswer(_Strict):
    category: str
    template: str = Field(description="the question the model answered for this object")
    topdown: TopdownMask
    instances: list[Instance]
    egocentric: list[EgocentricMask] | None


class AskResponse(_Strict):
    question: str
    parsed: Parsed
    frames_in_memory: int
    topdown: TopdownMask = Field(description="the answer mask (the first object's, for "
                                 "several objects: each one's is in objects)")  # fmt: skip
    instances: list[Instance]
    egocentric: list[EgocentricMask] | None
    # the answer probability at which a cell's pixels are in the egocentric masks
    egocentric_threshold: float | None = None
    model: str
    elapsed_ms: float
    kind: QuestionKind = Field(
        default=QuestionKind.WHERE,
        description="what the question asks: where (a mask), count, when, several (one mask "
        "per object), room_of (which room an object is in), room_contents (what a room "
        "holds; topdown is the rooms' cells)")  # fmt: skip
    categories: list[str] = Field(default_factory=list,
                                  description="every object asked about, in order")  # fmt: skip
    templates: list[str] = Field(
        default_factory=list,
        description="the question engine's templates the model answered, one per object")
    count: CountAnswer | None = Field(default=None, description="kind count: how many")
    when: WhenAnswer | None = Field(default=None, description="kind when: the frames and time "
                                    "stamps at which the answer was seen")  # fmt: skip
    objects: list[ObjectAnswer] | None = Field(
        default=None, description="kind several: each object's answer, in order")
    rooms: RoomAnswer | None = Field(
        default=None, description="room_of, room_contents, and any question naming a room "
        "('the sink in the bathroom': the answer masks keep only the cells in rooms of "
        "that type)")  # fmt: skip


class ErrorBody(_Strict):
    error: str = Field(examples=["TourNotFound"])
    message: str = Field(examples=["no tour with id '0123456789abcdef'"])
    detail: Any = None


class Health(_Strict):
    status: str
    version: str
    model: str
    device: str = "cpu"  # where the models run: cpu or cuda:N (`--device`)
    gpu: str | None = None  # the GPU's name on CUDA
