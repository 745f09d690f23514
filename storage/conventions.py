"""The conventions every part of emqa shares, written once.

Frames and units
----------------
- **World frame**: right-handed, metres, **z up** (REP 103); the floor is the plane z = 0 in the
  synthetic world. A recording may declare y-up in its metadata; readers convert it to z-up.
- **Camera optical frame** (OpenCV): x right, y down, z forward, metres.
- **Pose**: ``c2w``, a 4x4 float64 matrix taking camera-optical-frame points to world points
  (``p_world = c2w @ p_cam``). In MCAP it is a foxglove.FrameTransform with parent ``world`` and
  child ``camera``.
- **Intrinsics**: pinhole ``K = [[fx, 0, cx], [0, fy, cy], [0, 0, 1]]`` in pixels, as OpenCV:
  the centre of pixel (u, v) is at continuous coordinate (u, v), so a centred principal point is
  cx = (W - 1) / 2.
- **Depth**: ``depth_m`` float32 metres along the optical axis (z, not ray length); 0 = invalid.
  On the wire: ``16UC1`` millimetres or ``32FC1`` metres.
- **Top-down map**: cells of ``cell_m`` (default 0.02 m). ``origin_x, origin_y`` are the world x, y
  of the outer corner of cell (0, 0). **Rows run along world +y, columns along world +x**:
  cell (row, col) covers x in [origin_x + col*cell_m, origin_x + (col+1)*cell_m) and y likewise with
  row. An image of the map drawn with row 0 at the top therefore shows the world mirrored in y;
  ``map_to_image`` flips it for display (north up).
- **Classes**: 0 = void, then ``CATEGORIES`` in order: ids 1..12 are the paper's 12 categories
  (``PAPER_CATEGORIES``: desks are tables, armchairs and stools chairs, bookcases shelving,
  wardrobes cabinets), ids 13..30 the 18 added after it (lamp ... clock). A model or a map of
  ``num_classes`` classes knows the first ``num_classes - 1`` categories (``categories_for``):
  the shipped weights know the paper's 12 (``PAPER_NUM_CLASSES`` = 13).
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass
from enum import StrEnum

import numpy as np

__all__ = [
    "CATEGORIES",
    "CELL_M",
    "NUM_CLASSES",
    "PAPER_CATEGORIES",
    "PAPER_NUM_CLASSES",
    "ROOMS",
    "ROOM_SYNONYMS",
    "SEEN_FRACTION",
    "SYNONYMS",
    "VOID",
    "CategorySet",
    "Intrinsics",
    "MapGeometry",
    "backproject",
    "categories_for",
    "category_id",
    "intervals",
    "map_to_image",
]

VOID = 0
CATEGORIES: tuple[str, ...] = (
    # the paper's 12 (ids 1..12)
    "shelving",
    "drawers",
    "bed",
    "cushion",
    "fireplace",
    "sofa",
    "table",
    "chair",
    "cabinet",
    "plant",
    "counter",
    "sink",
    # the 18 added after it (ids 13..30)
    "lamp",
    "tv",
    "fridge",
    "oven",
    "washing_machine",
    "toilet",
    "bathtub",
    "shower",
    "piano",
    "mirror",
    "picture",
    "rug",
    "radiator",
    "computer",
    "door",
    "window",
    "bin",
    "clock",
)
PAPER_CATEGORIES: tuple[str, ...] = CATEGORIES[:12]
NUM_CLASSES = len(CATEGORIES) + 1  # void + 30
PAPER_NUM_CLASSES = len(PAPER_CATEGORIES) + 1  # void + 12: the shipped weights' classes
CELL_M = 0.02


class CategorySet(StrEnum):
    """Which categories a synthetic world places and labels (``sim.world.WorldConfig``)."""

    PAPER = "paper"  # the paper's 12: the default world, the one the shipped weights know
    ALL = "all"  # all 30

    @property
    def categories(self) -> tuple[str, ...]:
        return PAPER_CATEGORIES if self is CategorySet.PAPER else CATEGORIES


def category_id(name: str) -> int:
    """Class id (1..30) of a category name; raises KeyError for an unknown one."""
    try:
        return CATEGORIES.index(name) + 1
    except ValueError:
        raise KeyError(f"unknown category {name!r}; known: {', '.join(CATEGORIES)}") from None


def categories_for(num_classes: int) -> tuple[str, ...]:
    """The categories a model or map of ``num_classes`` classes (void included) knows: the first
    ``num_classes - 1`` of ``CATEGORIES``; raises ValueError outside 2..NUM_CLASSES."""
    if not 2 <= num_classes <= NUM_CLASSES:
        raise ValueError(f"num_classes must be in 2..{NUM_CLASSES} (void + categories), "
                         f"got {num_classes}")  # fmt: skip
    return CATEGORIES[: num_classes - 1]


# -- words for the categories and the rooms (`models.phrasing` reads them) ---------------------
# Everyday British and American words (singular; the parser adds the regular plurals) onto the
# categories; a category's own name (underscores as spaces) needs no entry.
SYNONYMS: dict[str, str] = {
    "shelf": "shelving", "shelves": "shelving", "bookcase": "shelving", "bookshelf": "shelving",
    "bookshelves": "shelving", "shelving unit": "shelving", "book shelf": "shelving",
    "drawer": "drawers", "dresser": "drawers", "chest of drawers": "drawers",
    "chests of drawers": "drawers", "tallboy": "drawers",
    "mattress": "bed", "double bed": "bed", "single bed": "bed", "bunk bed": "bed",
    "pillow": "cushion", "throw pillow": "cushion", "scatter cushion": "cushion",
    "hearth": "fireplace", "fire place": "fireplace", "log burner": "fireplace",
    "wood burner": "fireplace", "woodburner": "fireplace", "wood stove": "fireplace",
    "couch": "sofa", "settee": "sofa", "loveseat": "sofa", "love seat": "sofa",
    "desk": "table", "dining table": "table", "coffee table": "table", "side table": "table",
    "kitchen table": "table", "writing desk": "table",
    "armchair": "chair", "stool": "chair", "seat": "chair", "recliner": "chair",
    "office chair": "chair", "dining chair": "chair", "bar stool": "chair",
    "cupboard": "cabinet", "wardrobe": "cabinet", "closet": "cabinet", "sideboard": "cabinet",
    "armoire": "cabinet",
    "flower": "plant", "houseplant": "plant", "house plant": "plant", "pot plant": "plant",
    "potted plant": "plant", "plant pot": "plant",
    "countertop": "counter", "kitchen counter": "counter", "worktop": "counter",
    "work surface": "counter",
    "washbasin": "sink", "wash basin": "sink", "basin": "sink", "kitchen sink": "sink",
    "bathroom sink": "sink",
    "light": "lamp", "floor lamp": "lamp", "table lamp": "lamp", "standard lamp": "lamp",
    "reading lamp": "lamp", "desk lamp": "lamp",
    "television": "tv", "telly": "tv", "tv set": "tv", "television set": "tv", "screen": "tv",
    "refrigerator": "fridge", "fridge freezer": "fridge", "icebox": "fridge",
    "cooker": "oven", "stove": "oven", "hob": "oven", "range": "oven", "stovetop": "oven",
    "washer": "washing_machine", "laundry machine": "washing_machine",
    "loo": "toilet", "wc": "toilet", "lavatory": "toilet", "commode": "toilet",
    "bath": "bathtub", "tub": "bathtub", "bath tub": "bathtub",
    "shower stall": "shower", "shower cubicle": "shower", "shower cabin": "shower",
    "grand piano": "piano", "upright piano": "piano",
    "looking glass": "mirror",
    "painting": "picture", "photo": "picture", "photograph": "picture", "poster": "picture",
    "picture frame": "picture", "artwork": "picture",
    "carpet": "rug", "mat": "rug",
    "heater": "radiator",
    "pc": "computer", "laptop": "computer", "desktop computer": "computer", "monitor": "computer",
    "front door": "door", "doorway": "door",
    "trash can": "bin", "garbage can": "bin", "rubbish bin": "bin", "dustbin": "bin",
    "wastebasket": "bin", "waste bin": "bin", "trash": "bin", "garbage": "bin",
    "rubbish": "bin", "wastepaper basket": "bin", "recycling bin": "bin", "pedal bin": "bin",
    "wall clock": "clock", "alarm clock": "clock",
}  # fmt: skip
# The rooms of a house (the values of `sim.house.RoomType`) and the words for them.
ROOMS: tuple[str, ...] = ("living_room", "bedroom", "kitchen", "bathroom", "office", "hall")
ROOM_SYNONYMS: dict[str, str] = {
    "lounge": "living_room", "sitting room": "living_room", "front room": "living_room",
    "family room": "living_room", "living area": "living_room", "bed room": "bedroom",
    "guest room": "bedroom", "spare room": "bedroom", "master bedroom": "bedroom",
    "bath room": "bathroom", "washroom": "bathroom", "study": "office",
    "home office": "office", "hallway": "hall", "corridor": "hall", "entrance hall": "hall",
    "entryway": "hall", "foyer": "hall", "landing": "hall",
}  # fmt: skip


@dataclass(frozen=True)
class Intrinsics:
    """Pinhole intrinsics in pixels for an image of ``width`` x ``height``."""

    fx: float
    fy: float
    cx: float
    cy: float
    width: int
    height: int

    @classmethod
    def from_hfov(cls, width: int, height: int, hfov_deg: float = 90.0) -> Intrinsics:
        """Square pixels, centred principal point, the given horizontal field of view."""
        f = (width / 2.0) / math.tan(math.radians(hfov_deg) / 2.0)
        return cls(f, f, (width - 1) / 2.0, (height - 1) / 2.0, width, height)

    @property
    def K(self) -> np.ndarray:
        """(3, 3) float64 camera matrix."""
        return np.array([[self.fx, 0, self.cx], [0, self.fy, self.cy], [0, 0, 1]], np.float64)

    def scaled(self, width: int, height: int) -> Intrinsics:
        """The same camera at another resolution."""
        sx, sy = width / self.width, height / self.height
        return Intrinsics(
            self.fx * sx,
            self.fy * sy,
            (self.cx + 0.5) * sx - 0.5,
            (self.cy + 0.5) * sy - 0.5,
            width,
            height,
        )


@dataclass(frozen=True)
class MapGeometry:
    """Placement of a top-down grid in the world (see the module docstring)."""

    origin_x: float
    origin_y: float
    cell_m: float
    rows: int
    cols: int

    def cells_of(self, x: np.ndarray, y: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Integer (row, col) of world points; may fall outside the grid."""
        col = np.floor((np.asarray(x) - self.origin_x) / self.cell_m).astype(np.int64)
        row = np.floor((np.asarray(y) - self.origin_y) / self.cell_m).astype(np.int64)
        return row, col

    def inside(self, row: np.ndarray, col: np.ndarray) -> np.ndarray:
        return (row >= 0) & (row < self.rows) & (col >= 0) & (col < self.cols)

    def cell_centre(self, row: np.ndarray, col: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """World (x, y) of cell centres."""
        x = self.origin_x + (np.asarray(col) + 0.5) * self.cell_m
        y = self.origin_y + (np.asarray(row) + 0.5) * self.cell_m
        return x, y

    def to_dict(self) -> dict:
        return asdict(self)

    @classmethod
    def covering(
        cls, xmin: float, ymin: float, xmax: float, ymax: float, cell_m: float = CELL_M
    ) -> MapGeometry:
        """The smallest grid of ``cell_m`` cells covering a world rectangle."""
        cols = int(math.ceil((xmax - xmin) / cell_m))
        rows = int(math.ceil((ymax - ymin) / cell_m))
        return cls(float(xmin), float(ymin), float(cell_m), rows, cols)


def backproject(depth_m: np.ndarray, intr: Intrinsics, c2w: np.ndarray) -> np.ndarray:
    """World points of every pixel.

    depth_m: (H, W) float32 metres (0 = invalid); c2w: (4, 4).
    Returns (H, W, 3) float64 world points (invalid pixels give the camera centre's ray at z=0).
    """
    h, w = depth_m.shape
    u, v = np.meshgrid(np.arange(w, dtype=np.float64), np.arange(h, dtype=np.float64))
    z = depth_m.astype(np.float64)
    x = (u - intr.cx) / intr.fx * z
    y = (v - intr.cy) / intr.fy * z
    pts = np.stack([x, y, z], axis=-1)  # (H, W, 3) in the optical frame
    return pts @ c2w[:3, :3].T + c2w[:3, 3]


def map_to_image(grid: np.ndarray) -> np.ndarray:
    """A (rows, cols, ...) map as an image with world +y up (rows flipped)."""
    return np.ascontiguousarray(grid[::-1])


# an instance is seen in a frame (or a time bin of the memory) when more than this share of its
# cells is observed there: the questions' ground truth (`sim.questions`) and the answers'
# sightings (`models.instances`) count alike
SEEN_FRACTION = 0.10


def intervals(steps: np.ndarray) -> list[list[int]]:
    """Sorted steps as inclusive runs [[start, end], ...]: how sightings are written, in the
    questions' ground truth and in the answers alike."""
    if len(steps) == 0:
        return []
    breaks = np.nonzero(np.diff(steps) != 1)[0]
    starts = np.concatenate([[steps[0]], steps[breaks + 1]])
    ends = np.concatenate([steps[breaks], [steps[-1]]])
    return [[int(a), int(b)] for a, b in zip(starts, ends, strict=True)]
