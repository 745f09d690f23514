"""Furniture for the synthetic houses: a curated allow-list of Sweet Home 3D models, their
train/val/test pools, a mesh loader, and procedural cushions and kitchen counters (and, in
``sim.standins``, the stand-ins for the categories the catalog lacks: showers, bathtubs,
pianos, mirrors, wall pictures and clocks, door leaves, windows).

Besides the 30 categories the list holds **clutter** (``CLUTTER``: books, cups, keyboards,
bowls, ... on tables, desks and counters), which ground truth labels void. Each model has a
``Mount``: where the placer puts it (on the floor, on a wall, on a host's top surface, ...).

The models come from Debian's ``sweethome3d-furniture`` package (five ``.sh3f`` zip libraries,
CC0 / CC-BY 3.0; see ``docs/assets.md``). The library's room categories ("Living room", ...) are
not our classes, so ``_ALLOW`` names each model we use and the class it stands for.

Local frame of every returned ``Mesh`` (as ``sim.mesh`` says): metres, z up, footprint centred on
the origin (x = width, y = depth), base at z = 0 (``elevation_m`` is the placer's to apply), and
the **front** of the piece (sofa seat, cabinet doors, bed foot) facing **-y**, back at +y (the side
the placer puts against a wall). Sweet Home 3D models are y-up with the front facing +z and are
stretched to the catalog's width x depth x height; ``load_mesh`` does the same.
"""

from __future__ import annotations

import functools
import hashlib
import logging
import zipfile
from dataclasses import dataclass, replace
from enum import StrEnum
from pathlib import Path
from typing import NamedTuple

import cv2
import numpy as np

from sim._obj import MtlMaterial, ObjData, parse_mtl, parse_obj, resolve
from sim.mesh import Material, Mesh, MeshPart
from storage.conventions import CATEGORIES

__all__ = [
    "CLUTTER",
    "DEFAULT_FURNITURE_DIR",
    "POOLS",
    "FurnitureModel",
    "Mount",
    "catalog",
    "load_mesh",
    "make_counter",
    "make_cushion",
    "models_for",
    "split_pools",
]

log = logging.getLogger(__name__)

DEFAULT_FURNITURE_DIR = "/usr/share/sweethome3d/furniture"
POOLS: tuple[str, ...] = ("train", "val", "test")
PROCEDURAL = "procedural"
CLUTTER = "clutter"  # small things on surfaces that are none of the categories: labelled void


class Mount(StrEnum):
    """Where a model goes (``sim.placement``)."""

    FLOOR = "floor"  # stands on the floor (``against_wall`` or free)
    WALL = "wall"  # hangs on a wall, its back (+y) on it, at a height the placer picks
    SURFACE = "surface"  # stands on a host's top (a table, desk, counter, chest, cabinet)
    RUG = "rug"  # lies on the floor, under whatever stands there
    DOOR = "door"  # an open leaf at a door opening
    WINDOW = "window"  # on an outside wall

MAX_TEXTURE_PX = 512
GLASS_OPACITY = 0.5  # materials less opaque than this are drawn opaque with a glass tint
_GLASS_RGB = (0.72, 0.80, 0.84)

# Classes whose pieces stand with their back to a wall (tables, chairs, plants, cushions do not).
_AGAINST_WALL = frozenset(
    {"bed", "sofa", "shelving", "drawers", "cabinet", "fireplace", "counter", "sink"}
    | {"fridge", "oven", "washing_machine", "toilet", "bathtub", "shower", "piano", "radiator"}
    | {"bin", "tv", "mirror", "picture", "clock", "window"}
)
# the mount of a category's models unless its pick says otherwise
_MOUNTS = {"rug": Mount.RUG, "door": Mount.DOOR, "window": Mount.WINDOW, "mirror": Mount.WALL,
           "computer": Mount.SURFACE, CLUTTER: Mount.SURFACE}  # fmt: skip

# Library file stem -> (library name, licence); the licence texts are each zip's LICENSE.TXT.
_LIBRARIES: dict[str, tuple[str, str]] = {
    "BlendSwap-CC-0": ("Blend Swap CC-0", "CC0-1.0"),
    "BlendSwap-CC-BY": ("Blend Swap CC-BY", "CC-BY-3.0"),
    "KatorLegaz": ("Kator Legaz", "CC-BY-3.0-US"),
    "Reallusion": ("Reallusion", "CC-BY-3.0-US"),
    "Scopia": ("Scopia", "CC-BY-3.0"),
}


@dataclass(frozen=True)
class FurnitureModel:
    """One piece of furniture we may place: a catalog model or a seeded procedural variant.

    Sizes are the catalog's, in metres (cm / 100): width along local x, depth along y, height
    along z. ``elevation_m`` is the height of its base above the floor (wall cabinets, washbasins).
    ``against_wall``: it stands with its back (+y) to a wall. ``pool``: "train" | "val" | "test".
    Procedural variants have ``library == "procedural"`` and keys like ``"procedural#cushion-03"``.
    """

    key: str
    name: str
    category: str
    width_m: float
    depth_m: float
    height_m: float
    elevation_m: float
    against_wall: bool
    library: str
    creator: str
    license: str
    pool: str
    mount: Mount = Mount.FLOOR


class _Pick(NamedTuple):
    """An allow-list entry: catalog id, our class, optional fixes."""

    key: str
    category: str
    ignore_rotation: bool = False  # the catalog's modelRotation distorts the model (see _ALLOW)
    against_wall: bool | None = None  # None: the class default
    mount: Mount | None = None  # None: the class default (`_MOUNTS`, else the floor)


# The curated allow-list, chosen by reading names and sizes and checking renders of each model
# (front at -y, sane size, <= 40k triangles, proportions close to the catalog size: no entry has
# width and depth swapped; two tables whose modelRotation would stretch them 2-3x ignore it).
# Left out on purpose: toys, outdoor and exterior pieces, models over 40k triangles (Blend Swap
# bed1, bedWithTexture, lettoCloud, bunkBed, L_shaped_sofa, washbasin, decorativePlant, orchids;
# spider plant, tulips, white lily, Scopia ficus, calla lilies), composites that are not one class
# (vanities with mirrors, loft bed with desk, wall units, dressing table, corner units, classroom
# seat, armchair with ottoman), bean bags, benches, tiny plants, a shelf unit with no MTL.
# Bedside tables count as drawers (mpcat40 files nightstands under chest_of_drawers); kitchen base
# units with a worktop count as counters; wood stoves as fireplaces. Desks stand against a wall.
_B, _Y, _K, _S = "Blend Swap CC-0#", "Blend Swap CC-BY#", "Kator Legaz#", "Scopia#"
_ALLOW: tuple[_Pick, ...] = (
    # shelving
    _Pick(_B + "bookcase", "shelving"),
    _Pick(_B + "shelves", "shelving"),
    _Pick(_B + "verticalShelves", "shelving"),
    _Pick(_Y + "bookcase", "shelving"),
    _Pick(_K + "utility-shelving", "shelving"),
    _Pick(_K + "full-bookcase", "shelving"),
    _Pick(_S + "dining_room", "shelving"),
    # drawers
    _Pick(_Y + "chest", "drawers"),
    _Pick(_Y + "dresserWithDrawers", "drawers"),
    _Pick(_S + "changing-table", "drawers"),
    _Pick(_B + "bedsideTable2", "drawers"),
    _Pick(_Y + "bedsideTable", "drawers"),
    _Pick(_K + "filing-cabinet", "drawers"),
    # bed
    _Pick(_B + "bed2", "bed"),
    _Pick(_B + "bed3", "bed"),
    _Pick(_Y + "juniorBed", "bed"),
    _Pick(_S + "bed1", "bed"),
    _Pick(_S + "iron_bed", "bed"),
    _Pick(_S + "children_bed", "bed"),
    _Pick(_S + "captains-bed", "bed"),
    _Pick(_S + "day_bed_frame", "bed"),
    _Pick(_S + "futon", "bed"),
    # fireplace
    _Pick(_S + "fireplace1", "fireplace"),
    _Pick(_S + "fireplace2", "fireplace"),
    _Pick(_S + "furnace", "fireplace"),
    # sofa
    _Pick(_B + "sofa", "sofa"),
    _Pick(_B + "winchesterSofa", "sofa"),
    _Pick(_B + "couch", "sofa"),
    _Pick(_B + "couch2", "sofa"),
    _Pick(_B + "sofa2", "sofa"),
    _Pick(_Y + "cornerSofa", "sofa"),
    _Pick(_Y + "sofa2", "sofa"),
    _Pick(_Y + "sofa3", "sofa"),
    _Pick(_Y + "couch3", "sofa"),
    _Pick(_K + "futon-couch", "sofa"),
    _Pick(_K + "mid-century-bench-sofa", "sofa"),
    _Pick(_K + "mid-century-sofa", "sofa"),
    _Pick(_S + "clear_sofa", "sofa"),
    _Pick(_S + "simple_sofa", "sofa"),
    _Pick(_S + "beige_sofa_2seats", "sofa"),
    _Pick(_S + "beige_sofa", "sofa"),
    _Pick(_S + "burlap_sofa", "sofa"),
    _Pick(_S + "leather_sofa", "sofa"),
    _Pick(_S + "sofa_white_beige", "sofa"),
    _Pick(_S + "convertible-sofa-BZ-closed", "sofa"),
    # table
    _Pick(_B + "oakTable", "table"),
    _Pick(_B + "tableWithTablecloth", "table"),
    _Pick(_B + "table", "table"),
    _Pick(_B + "desk", "table", against_wall=True),
    _Pick(_B + "lbDesk", "table", against_wall=True),
    _Pick(_Y + "biurko3", "table", against_wall=True),
    _Pick(_Y + "cafe_set_mota_table", "table"),
    _Pick(_Y + "cafe_set_tonon_table", "table"),
    _Pick(_Y + "coffeeTable", "table"),
    _Pick(_Y + "simpleDesk", "table", against_wall=True),
    _Pick(_Y + "table", "table"),
    _Pick(_Y + "officeTable", "table"),
    _Pick(_K + "folding-table", "table"),
    _Pick(_K + "glass-dining-table", "table"),
    _Pick(_S + "black_table", "table", ignore_rotation=True),
    _Pick(_S + "saloon_table", "table"),
    _Pick(_S + "coffee_table", "table"),
    _Pick(_S + "table3", "table"),
    _Pick(_S + "table4", "table", ignore_rotation=True),
    _Pick(_S + "wooden_table_office", "table"),
    _Pick(_S + "metal_glass_table", "table"),
    _Pick(_S + "glass_table_office", "table"),
    _Pick(_S + "desk_table", "table"),
    _Pick(_S + "bar_table", "table"),
    _Pick(_S + "kids_desk_table", "table", against_wall=True),
    _Pick(_S + "kids_wooden_desk", "table", against_wall=True),
    _Pick(_S + "living_room_table", "table"),
    _Pick(_S + "table_wood_and_iron", "table"),
    _Pick(_S + "wooden_office_alder_table", "table"),
    _Pick(_S + "wooden_office_pear_table_rect", "table"),
    _Pick(_S + "wooden_office_pear_table", "table"),
    _Pick(_S + "wooden_office_teak_table", "table"),
    _Pick(_S + "white_kitchen_table", "table"),
    _Pick(_S + "coffee-table2", "table"),
    _Pick(_S + "table-on-trestles", "table"),
    _Pick(_S + "table-with-leaning-feet", "table"),
    _Pick(_S + "round-table", "table"),
    # chair
    _Pick(_B + "armchair", "chair"),
    _Pick(_B + "oakChair", "chair"),
    _Pick(_B + "plasticChair", "chair"),
    _Pick(_B + "silla2", "chair"),
    _Pick(_B + "stool", "chair"),
    _Pick(_B + "sillaBlanca", "chair"),
    _Pick(_B + "armchair2", "chair"),
    _Pick(_B + "chair", "chair"),
    _Pick(_B + "modernArmchair", "chair"),
    _Pick(_B + "antiqueChair", "chair"),
    _Pick(_B + "chairWithCushion", "chair"),
    _Pick(_B + "chair2", "chair"),
    _Pick(_B + "osakaChair", "chair"),
    _Pick(_B + "winchesterArmchair", "chair"),
    _Pick(_B + "designChair", "chair"),
    _Pick(_B + "stool2", "chair"),
    _Pick(_B + "thonet", "chair"),
    _Pick(_Y + "cafe_set_mota_chair", "chair"),
    _Pick(_Y + "cafe_set_tonon_chair", "chair"),
    _Pick(_Y + "chairWithCushion", "chair"),
    _Pick(_Y + "ella_chair_f", "chair"),
    _Pick(_Y + "green_stool", "chair"),
    _Pick(_Y + "leaf_chair", "chair"),
    _Pick(_Y + "armchair1", "chair"),
    _Pick(_Y + "fotel", "chair"),
    _Pick(_Y + "foldingChair", "chair"),
    _Pick(_Y + "plaidChair", "chair"),
    _Pick(_Y + "armChair2", "chair"),
    _Pick(_Y + "kitchenChair", "chair"),
    _Pick(_Y + "chair3", "chair"),
    _Pick(_Y + "chair4", "chair"),
    _Pick(_K + "mid-century-chair", "chair"),
    _Pick(_K + "bar-stool", "chair"),
    _Pick(_K + "dining-chair", "chair"),
    _Pick(_K + "office-chair", "chair"),
    _Pick(_S + "armchair3", "chair"),
    _Pick(_S + "armchair", "chair"),
    _Pick(_S + "armchair1", "chair"),
    _Pick(_S + "chair3", "chair"),
    _Pick(_S + "chair4", "chair"),
    _Pick(_S + "chair", "chair"),
    _Pick(_S + "office_chair", "chair"),
    _Pick(_S + "tubular_chair", "chair"),
    _Pick(_S + "armchair2", "chair"),
    _Pick(_S + "bar_chair", "chair"),
    _Pick(_S + "kids_desk_chair", "chair"),
    _Pick(_S + "kitchen_stool", "chair"),
    _Pick(_S + "modern_armchair", "chair"),
    _Pick(_S + "plastic_chair", "chair"),
    _Pick(_S + "white_kitchen_chair", "chair"),
    _Pick(_S + "ryokanChair", "chair"),
    # cabinet
    _Pick(_B + "televisionCabinet", "cabinet"),
    _Pick(_Y + "tvStand", "cabinet"),
    _Pick(_B + "wardrobeWithSlidingDoors", "cabinet"),
    _Pick(_B + "cupboard", "cabinet"),
    _Pick(_Y + "wardrobe", "cabinet"),
    _Pick(_Y + "wardrobe2", "cabinet"),
    _Pick(_S + "wardrobe1", "cabinet"),
    _Pick(_S + "office_furniture1", "cabinet"),
    _Pick(_B + "highCabinet", "cabinet"),
    _Pick(_B + "glassDoorCabinet", "cabinet"),
    _Pick(_B + "upperCabinet", "cabinet"),
    _Pick(_B + "smallUpperCabinet", "cabinet"),
    _Pick(_Y + "kitchenUpperCabinet", "cabinet"),
    _Pick(_Y + "kitchenSmallUpperCabinet", "cabinet"),
    _Pick(_Y + "kitchenGlassDoorCabinet", "cabinet"),
    # plant
    _Pick(_B + "littlePlant", "plant"),
    _Pick(_B + "augalas", "plant"),
    _Pick(_B + "plant", "plant"),
    _Pick(_Y + "luckyBamboo", "plant"),
    _Pick(_Y + "mediumIndoorPlant", "plant"),
    _Pick(_Y + "yuccaPlant", "plant"),
    _Pick(_Y + "decorativePlant", "plant"),
    _Pick(_S + "maceta", "plant"),
    _Pick(_S + "bonsai-tree", "plant"),
    # counter
    _Pick(_Y + "kitchenIsland", "counter", against_wall=False),
    _Pick(_B + "lowerCabinet", "counter"),
    _Pick(_B + "drawersCabinet", "counter"),
    _Pick(_Y + "kitchenDrawersCabinet", "counter"),
    _Pick(_Y + "kitchenLowerCabinet", "counter"),
    _Pick(_Y + "kitchenSmallLowerCabinet", "counter"),
    # sink
    _Pick(_B + "sinkCabinet", "sink"),
    _Pick(_Y + "kitchenSink", "sink"),
    _Pick(_Y + "washbasin_jay_hardy", "sink"),
    _Pick(_S + "bathroom3", "sink"),
    _Pick(_S + "bathroom4", "sink"),
    _Pick(_S + "small_lavatory", "sink"),
    _Pick(_B + "modernVanity", "sink"),
)

# The 18 categories added after the paper's 12 (and the clutter), chosen by name, size and
# triangle count (<= 40k; left out: the Blend Swap CC-BY bath (61k), large stove (79k), radio
# (44k), cuckoo clock (40.4k); hanging and ceiling lights, which would cover tables in the
# top-down map; doors and windows made to be cut into walls). Table lamps, TVs on a stand,
# computers, photo frames and the alarm clock stand on a host's top; a dryer counts as a
# washing machine (the same box from above and in front).
_F, _W = Mount.FLOOR, Mount.WALL
_U = Mount.SURFACE
_ALLOW_MORE: tuple[_Pick, ...] = (
    # lamp
    _Pick(_K + "pedestal-vase-lamp", "lamp", mount=_F),
    _Pick(_S + "little_lamp3", "lamp", mount=_F),
    _Pick(_S + "livingroom_lamp1", "lamp", mount=_F),
    _Pick(_S + "living_lamp", "lamp", mount=_F),
    _Pick(_B + "desklamp", "lamp", mount=_U),
    _Pick(_Y + "lamp", "lamp", mount=_U),
    _Pick(_Y + "campingLamp", "lamp", mount=_U),
    _Pick(_S + "desk_lamp1", "lamp", mount=_U),
    _Pick(_S + "desk_lamp2", "lamp", mount=_U),
    _Pick(_S + "little_lamp1", "lamp", mount=_U),
    _Pick(_S + "little_lamp2", "lamp", mount=_U),
    _Pick(_S + "table_lamp", "lamp", mount=_U),
    # tv
    _Pick(_B + "led_tv", "tv", mount=_U),
    _Pick(_S + "tv", "tv", mount=_U),
    _Pick(_S + "wall-flat-tv", "tv", mount=_W),
    # fridge
    _Pick(_B + "refrigerator", "fridge"),
    _Pick(_B + "largeFridge", "fridge"),
    _Pick(_K + "fridge", "fridge"),
    _Pick(_S + "chest-freezer", "fridge"),
    # oven
    _Pick(_B + "doubleOven", "oven"),
    _Pick(_B + "oven", "oven"),
    _Pick(_K + "propane-stove", "oven"),
    _Pick(_S + "small-oven", "oven", mount=_U),
    # washing_machine
    _Pick(_Y + "washing_machine", "washing_machine"),
    _Pick(_S + "clothes_washing_machine", "washing_machine"),
    _Pick(_S + "dryer_machine", "washing_machine"),
    # toilet
    _Pick(_B + "toiletsUnit", "toilet"),
    _Pick(_Y + "toilets_unit_jay_hardy", "toilet"),
    _Pick(_Y + "modernToilet", "toilet"),
    # bathtub
    _Pick(_S + "corner_bathtub", "bathtub"),
    _Pick(_S + "islandBath", "bathtub"),
    # shower
    _Pick(_B + "showerStall", "shower"),
    # piano
    _Pick(_B + "pianoAQueue", "piano", against_wall=False),
    _Pick(_Y + "piano", "piano"),
    # picture
    _Pick(_S + "frame1", "picture", mount=_U),
    _Pick(_S + "frame2", "picture", mount=_U),
    # rug
    _Pick(_K + "oriental-rug", "rug"),
    _Pick(_S + "round-carpet", "rug"),
    _Pick(_K + "bathmat", "rug"),
    _Pick(_S + "doormat", "rug"),
    # radiator
    _Pick(_B + "radiator1", "radiator"),
    _Pick(_B + "radiator2", "radiator"),
    _Pick(_B + "radiator", "radiator"),
    _Pick(_B + "radiator3", "radiator"),
    _Pick(_Y + "bathroomRadiator", "radiator"),
    _Pick(_Y + "modernRadiator", "radiator"),
    _Pick(_Y + "radiatorAndTowels", "radiator"),
    # computer
    _Pick(_Y + "laptop", "computer"),
    _Pick(_K + "apple-ibook-2001", "computer"),
    _Pick(_K + "apple-imac-1998", "computer"),
    _Pick(_S + "apple_pc", "computer"),
    _Pick(_S + "tablet", "computer"),
    # bin
    _Pick(_B + "dustbin", "bin"),
    _Pick(_K + "bullet-trash-can", "bin"),
    _Pick(_K + "recycling-bin", "bin"),
    _Pick(_K + "residential-trashcan", "bin"),
    # clock
    _Pick(_Y + "clock", "clock", mount=_U),
    # clutter (void)
    *(_Pick(k, CLUTTER) for k in (
        _Y + "book", _K + "newspaper", _B + "caffe_final", _Y + "coffee_cup", _K + "coffee-mug",
        _B + "plasticCup", _Y + "glass", _K + "12-oz-glass", _K + "MIDI-keyboard", _S + "phone",
        _S + "penbox", _S + "vase1", _S + "vase2", _S + "jar", _K + "bowl", _S + "bowl",
        _S + "bowlWithFruits", _K + "bread-plate", _K + "plate-and-ustensils", _S + "toaster",
        _Y + "coffeePress", _K + "coffee-maker", _Y + "breadBox", _S + "wine_bottle",
        _K + "red-wine-bottle-01", _Y + "utensilsPot", _S + "mini_stereo", _B + "speaker2",
        _S + "dvd", _S + "playstation4", _Y + "mp3Station", _S + "glasses", _S + "candle",
        _S + "pottery", _B + "tetrapak", _Y + "wirelessOfficePhone3",
        _S + "inkjet_and_scanner_printer", _Y + "boiler",
    )),
)  # fmt: skip
_ROTATION_IGNORED = frozenset(p.key for p in _ALLOW if p.ignore_rotation)
_N_CUSHIONS = 10
_N_COUNTERS = 5
_COUNTER_LENGTHS_M = (1.2, 1.8, 2.4, 3.0, 3.6)


def _stable_unit(key: str) -> float:
    """A number in [0, 1) from a key, the same on every run and machine (sha256, not ``hash``)."""
    return int.from_bytes(hashlib.sha256(key.encode()).digest()[:8], "big") / 2.0**64


def split_pools(keys: list[str] | tuple[str, ...]) -> dict[str, str]:
    """Pool of each key of one category: about 60/20/20 train/val/test by rank of a stable hash.

    Depends only on the set of keys, not their order. With n >= 3 keys each pool gets at least one;
    with fewer, all go to train (val and test then have none of that category).
    """
    ranked = sorted(set(keys), key=lambda k: (_stable_unit(k), k))
    n = len(ranked)
    if n < 3:
        return dict.fromkeys(ranked, "train")
    n_val = max(1, round(0.2 * n))
    n_test = max(1, round(0.2 * n))
    n_train = n - n_val - n_test
    pools = ["train"] * n_train + ["val"] * n_val + ["test"] * n_test
    return dict(zip(ranked, pools, strict=True))


def _read_properties(data: bytes) -> dict[str, str]:
    """A Java ``.properties`` file (ISO-8859-1, ``\\uXXXX`` escapes, ``\\`` line continuations)."""
    text = data.decode("latin-1").replace("\r\n", "\n").replace("\\\n", "")
    out: dict[str, str] = {}
    for line in text.splitlines():
        line = line.strip()
        if not line or line[0] in "#!":
            continue
        key, _, value = line.partition("=")
        value = value.strip().encode("latin-1", "backslashreplace").decode("unicode_escape")
        out[key.strip()] = value
    return out


class _Entry(NamedTuple):
    """What we read of one catalog entry."""

    key: str
    name: str
    zip_path: Path
    model: str  # path of the OBJ inside the zip, no leading slash
    size_cm: tuple[float, float, float]  # width, depth, height
    elevation_cm: float
    rotation: tuple[float, ...] | None  # 3x3 row-major, or None
    creator: str
    library: str
    license: str


@functools.lru_cache(maxsize=4)
def _entries(furniture_dir: str) -> dict[str, _Entry]:
    """Every entry of every installed library under ``furniture_dir``, by id."""
    root = Path(furniture_dir)
    zips = sorted(root.glob("*.sh3f")) if root.is_dir() else []
    if not zips:
        raise FileNotFoundError(
            f"no Sweet Home 3D furniture libraries (*.sh3f) in {root}; install the Debian package "
            "`sweethome3d-furniture` (apt-get install sweethome3d-furniture)"
        )
    out: dict[str, _Entry] = {}
    for path in zips:
        library, licence = _LIBRARIES.get(path.stem, (path.stem, "see LICENSE.TXT"))
        with zipfile.ZipFile(path) as zf:
            props = _read_properties(zf.read("PluginFurnitureCatalog.properties"))
        i = 1
        while f"id#{i}" in props:
            rot = props.get(f"modelRotation#{i}")
            out[props[f"id#{i}"]] = _Entry(
                key=props[f"id#{i}"],
                name=props.get(f"name#{i}", ""),
                zip_path=path,
                model=props[f"model#{i}"].lstrip("/"),
                size_cm=(
                    float(props[f"width#{i}"]),
                    float(props[f"depth#{i}"]),
                    float(props[f"height#{i}"]),
                ),
                elevation_cm=float(props.get(f"elevation#{i}", "0") or 0),
                rotation=tuple(float(x) for x in rot.split()) if rot else None,
                creator=props.get(f"creator#{i}", ""),
                library=library,
                license=licence,
            )
            i += 1
    return out


@functools.lru_cache(maxsize=4)
def _catalog(furniture_dir: str) -> tuple[FurnitureModel, ...]:
    """The allow-list resolved against the libraries, plus procedural variants, with pools."""
    entries = _entries(furniture_dir)
    models: list[FurnitureModel] = []
    missing = [p.key for p in _ALLOW + _ALLOW_MORE if p.key not in entries]
    if missing:
        log.warning("furniture allow-list entries not in %s: %s", furniture_dir, missing)
    for pick in _ALLOW + _ALLOW_MORE:
        e = entries.get(pick.key)
        if e is None:
            continue
        w, d, h = e.size_cm
        wall = _AGAINST_WALL.__contains__(pick.category)
        models.append(
            FurnitureModel(
                key=e.key,
                name=e.name,
                category=pick.category,
                width_m=w / 100.0,
                depth_m=d / 100.0,
                height_m=h / 100.0,
                elevation_m=e.elevation_cm / 100.0,
                against_wall=wall if pick.against_wall is None else pick.against_wall,
                library=e.library,
                creator=e.creator,
                license=e.license,
                pool="",
                mount=pick.mount or _MOUNTS.get(pick.category, Mount.FLOOR),
            )
        )
    models += _procedural_models()
    by_cat: dict[str, list[str]] = {}
    for m in models:
        by_cat.setdefault(m.category, []).append(m.key)
    pool_of: dict[str, str] = {}
    for keys in by_cat.values():
        pool_of |= split_pools(keys)
    return tuple(replace(m, pool=pool_of[m.key]) for m in models)


def catalog(furniture_dir: str | Path = DEFAULT_FURNITURE_DIR) -> list[FurnitureModel]:
    """Every model we may place (allow-list plus procedural variants), each with its pool.

    Raises FileNotFoundError naming the package ``sweethome3d-furniture`` when it is not installed.
    """
    return list(_catalog(str(furniture_dir)))


def models_for(
    category: str, pool: str, furniture_dir: str | Path = DEFAULT_FURNITURE_DIR
) -> list[FurnitureModel]:
    """The models of one class (or ``CLUTTER``) in one pool, in catalog order."""
    if category not in CATEGORIES and category != CLUTTER:
        raise KeyError(f"unknown category {category!r}; known: {', '.join(CATEGORIES)}")
    if pool not in POOLS:
        raise KeyError(f"unknown pool {pool!r}; known: {', '.join(POOLS)}")
    return [m for m in _catalog(str(furniture_dir)) if m.category == category and m.pool == pool]


# --- loading -----------------------------------------------------------------------------------

# Sweet Home 3D (y up, front +z) to ours (z up, front -y): (x, y, z)_ours = (x, -z, y)_sh3d.
_SH3D_TO_OURS = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, -1.0], [0.0, 1.0, 0.0]])


class _PartArrays(NamedTuple):
    """One material's triangles, read-only, in the final local frame."""

    positions: np.ndarray  # (N, 3) float32 metres
    normals: np.ndarray  # (N, 3) float32 unit
    uvs: np.ndarray  # (N, 2) float32
    color: tuple[float, float, float]
    texture: np.ndarray | None  # (H, W, 3) uint8 RGB
    name: str


def _read_texture(zf: zipfile.ZipFile, path: str) -> np.ndarray | None:
    """(H, W, 3) uint8 RGB, longest side at most MAX_TEXTURE_PX; None if missing or unreadable."""
    try:
        data = zf.read(path)
    except KeyError:
        log.debug("texture %s missing from %s", path, zf.filename)
        return None
    bgr = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR)
    if bgr is None:
        log.warning("texture %s in %s is not a readable image", path, zf.filename)
        return None
    h, w = bgr.shape[:2]
    if max(h, w) > MAX_TEXTURE_PX:
        s = MAX_TEXTURE_PX / max(h, w)
        bgr = cv2.resize(bgr, (max(1, round(w * s)), max(1, round(h * s))), cv2.INTER_AREA)
    return np.ascontiguousarray(cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB))


def _read_obj(zf: zipfile.ZipFile, obj_path: str) -> tuple[ObjData, dict[str, MtlMaterial]]:
    """The OBJ at ``obj_path`` and the materials of its MTL libraries."""
    obj = parse_obj(zf.read(obj_path).decode("latin-1"))
    mtls: dict[str, MtlMaterial] = {}
    for lib in obj.mtllibs:
        try:
            mtls |= parse_mtl(zf.read(resolve(obj_path, lib)).decode("latin-1"))
        except KeyError:
            log.warning("MTL %s of %s missing from %s", lib, obj_path, zf.filename)
    return obj, mtls


def _unit(v: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(unit rows of v, (N,) bool where the row had usable length)."""
    n = np.linalg.norm(v, axis=1)
    ok = np.isfinite(n) & (n > 1e-12)
    out = np.zeros_like(v)
    out[ok] = v[ok] / n[ok, None]
    return out, ok


@functools.lru_cache(maxsize=160)  # the models of a few houses with every category
def _load_parts(
    zip_path: str, obj_path: str, rotation: tuple[float, ...] | None, size_m: tuple[float, ...]
) -> tuple[_PartArrays, ...]:
    """Read, orient and stretch one model to ``size_m`` (width, depth, height); see module doc."""
    with zipfile.ZipFile(zip_path) as zf:
        obj, mtls = _read_obj(zf, obj_path)
        textures: dict[str, np.ndarray | None] = {}
        for m in mtls.values():
            if m.map_kd and m.map_kd not in textures:
                textures[m.map_kd] = _read_texture(zf, resolve(obj_path, m.map_kd))
    rot = np.eye(3) if rotation is None else np.asarray(rotation, dtype=np.float64).reshape(3, 3)
    lin = _SH3D_TO_OURS @ rot  # (3, 3) column-vector convention: p' = lin @ p
    used = np.unique(np.concatenate([f[:, :, 0].ravel() for f in obj.faces.values()]))
    q = obj.v[used] @ lin.T  # (U, 3) referenced vertices, rotated, our axes
    lo, hi = q.min(axis=0), q.max(axis=0)
    extent = hi - lo
    scale = np.where(extent > 1e-9, np.asarray(size_m) / np.maximum(extent, 1e-9), 1.0)
    offset = -np.array([(lo[0] + hi[0]) / 2, (lo[1] + hi[1]) / 2, lo[2]]) * scale
    full = np.diag(scale) @ lin  # (3, 3) file units -> metres, our axes
    normal_map = np.linalg.inv(full)  # row-vector normals: n' = n @ inv(full)
    flip = np.linalg.det(full) < 0
    parts: list[_PartArrays] = []
    for name, tri in obj.faces.items():
        m = mtls.get(name, MtlMaterial(name))
        if flip:
            tri = tri[:, ::-1]
        corners = tri.reshape(-1, 3)  # (N, 3) (v, vt, vn) per corner
        pos = obj.v[corners[:, 0]] @ full.T + offset  # (N, 3)
        e1 = pos[1::3] - pos[0::3]
        e2 = pos[2::3] - pos[0::3]
        flat, ok = _unit(np.cross(e1, e2))  # (T, 3)
        flat[~ok] = (0.0, 0.0, 1.0)  # degenerate triangles: any unit normal will do
        nrm = np.repeat(flat, 3, axis=0)  # (N, 3)
        has_n = corners[:, 2] >= 0
        if has_n.any() and len(obj.vn):
            given, ok = _unit(obj.vn[corners[has_n, 2]] @ normal_map)
            idx = np.flatnonzero(has_n)[ok]
            nrm[idx] = given[ok]
        uv = np.zeros((len(corners), 2))
        has_t = corners[:, 1] >= 0
        if has_t.any() and len(obj.vt):
            uv[has_t] = obj.vt[corners[has_t, 1]]
        color = np.clip(np.asarray(m.kd, dtype=np.float64), 0.0, 1.0)
        if m.opacity < GLASS_OPACITY:
            color = m.opacity * color + (1.0 - m.opacity) * np.asarray(_GLASS_RGB)
        tex = textures.get(m.map_kd) if m.map_kd else None
        arrays = [a.astype(np.float32) for a in (pos, nrm, uv)]
        for a in arrays:
            a.setflags(write=False)
        if tex is not None:
            tex.setflags(write=False)
        parts.append(
            _PartArrays(*arrays, (float(color[0]), float(color[1]), float(color[2])), tex, name)
        )
    return tuple(parts)


def load_mesh(model: FurnitureModel, furniture_dir: str | Path = DEFAULT_FURNITURE_DIR) -> Mesh:
    """The model's mesh in its local frame (see module doc), one part per material.

    Arrays are shared with an in-process cache and read-only; copy them before changing them.
    Procedural variants are rebuilt from the seed in their key.
    """
    if model.library == PROCEDURAL:
        return _procedural_mesh(model.key)
    entry = _entries(str(furniture_dir))[model.key]
    size = (model.width_m, model.depth_m, model.height_m)
    rotation = None if model.key in _ROTATION_IGNORED else entry.rotation
    parts = _load_parts(str(entry.zip_path), entry.model, rotation, size)
    return Mesh(
        [
            MeshPart(p.positions, p.normals, p.uvs, Material(p.color, p.texture, p.name))
            for p in parts
        ]
    )


# --- procedural stand-ins ----------------------------------------------------------------------

_FABRICS = (
    (0.62, 0.16, 0.14),
    (0.20, 0.32, 0.55),
    (0.85, 0.78, 0.62),
    (0.30, 0.45, 0.30),
    (0.75, 0.55, 0.20),
    (0.55, 0.55, 0.58),
    (0.45, 0.25, 0.40),
    (0.90, 0.90, 0.86),
)
_FRONTS = ((0.93, 0.93, 0.90), (0.62, 0.45, 0.30), (0.45, 0.47, 0.50), (0.20, 0.28, 0.40))
_WORKTOPS = ((0.15, 0.15, 0.16), (0.82, 0.80, 0.76), (0.55, 0.40, 0.26), (0.40, 0.40, 0.38))


def _jitter(rgb: tuple[float, float, float], rng: np.random.Generator, amount: float) -> tuple:
    """rgb with each channel moved by up to ``amount``, clipped to [0, 1]."""
    c = np.clip(np.asarray(rgb) + rng.uniform(-amount, amount, 3), 0.0, 1.0)
    return (float(c[0]), float(c[1]), float(c[2]))


def _part(pos: np.ndarray, nrm: np.ndarray, uv: np.ndarray, color: tuple, name: str) -> MeshPart:
    """A MeshPart from float arrays (cast to float32)."""
    return MeshPart(
        pos.astype(np.float32),
        nrm.astype(np.float32),
        uv.astype(np.float32),
        Material(color=color, name=name),
    )


def make_cushion(rng: np.random.Generator) -> Mesh:
    """A pillow-shaped cushion: 0.35-0.5 m square-ish, 0.10-0.18 m thick, one fabric colour.

    Top and bottom are the sheets z = +-t/2 * sqrt((1 - u^4)(1 - v^4)) over the rectangle, meeting
    at a thin seam, so the shape is closed and soft; base at z = 0, centred, front is any side.
    """
    side = rng.uniform(0.35, 0.5)
    a = side / 2
    b = a * rng.uniform(0.85, 1.0)
    t = rng.uniform(0.10, 0.18)
    n = 17
    u, v = np.meshgrid(np.linspace(-1, 1, n), np.linspace(-1, 1, n), indexing="xy")  # (n, n)
    bulge = np.sqrt(np.clip((1 - u**4) * (1 - v**4), 0.0, 1.0))  # (n, n) 0 at the seam
    tris: list[np.ndarray] = []
    for sign in (1.0, -1.0):
        grid = np.stack([a * u, b * v, t / 2 + sign * (t / 2) * bulge], axis=-1)  # (n, n, 3)
        q00, q10 = grid[:-1, :-1], grid[:-1, 1:]
        q01, q11 = grid[1:, :-1], grid[1:, 1:]
        quads = [(q00, q10, q11), (q00, q11, q01)]
        if sign < 0:  # bottom sheet faces down: reverse the winding
            quads = [(p, r, q) for p, q, r in quads]
        for p, q, r in quads:
            tris.append(np.stack([p, q, r], axis=2).reshape(-1, 3, 3))  # (cells, 3, 3)
    tri = np.concatenate(tris)  # (T, 3 corners, 3)
    pos = tri.reshape(-1, 3)  # (N, 3)
    centre = np.array([0.0, 0.0, t / 2])
    # smooth normals: a pillow is close to an ellipsoid, so use that ellipsoid's gradient
    nrm, _ = _unit((pos - centre) / np.array([a, b, t / 2]) ** 2)
    uv = np.stack([pos[:, 0] / (2 * a) + 0.5, pos[:, 1] / (2 * b) + 0.5], axis=1)
    fabric = _jitter(_FABRICS[rng.integers(len(_FABRICS))], rng, 0.06)
    return Mesh([_part(pos, nrm, uv, fabric, "cushion_fabric")])


_BOX_FACES = (  # (axis, sign): the six faces of an axis-aligned box
    (0, -1.0),
    (0, 1.0),
    (1, -1.0),
    (1, 1.0),
    (2, -1.0),
    (2, 1.0),
)


def _box(lo: tuple[float, float, float], hi: tuple[float, float, float]) -> np.ndarray:
    """(36, 6) the 12 triangles of a box, counter-clockwise seen from outside: xyz, normal."""
    lo_a, hi_a = np.asarray(lo, dtype=np.float64), np.asarray(hi, dtype=np.float64)
    rows = []
    for axis, sign in _BOX_FACES:
        a1, a2 = (axis + 1) % 3, (axis + 2) % 3
        if sign < 0:
            a1, a2 = a2, a1  # keep counter-clockwise seen from outside
        corner = np.where(np.arange(3) == axis, hi_a if sign > 0 else lo_a, lo_a)
        quad = []
        for s1, s2 in ((0, 0), (1, 0), (1, 1), (0, 1)):
            p = corner.copy()
            p[a1] = hi_a[a1] if s1 else lo_a[a1]
            p[a2] = hi_a[a2] if s2 else lo_a[a2]
            quad.append(p)
        normal = np.zeros(3)
        normal[axis] = sign
        for p in (quad[0], quad[1], quad[2], quad[0], quad[2], quad[3]):
            rows.append(np.concatenate([p, normal]))
    return np.asarray(rows)  # (36, 6)


def _boxes_part(boxes: list[tuple[tuple, tuple]], color: tuple, name: str) -> MeshPart:
    """One MeshPart of axis-aligned boxes [(lo, hi), ...], planar uvs in metres."""
    rows = np.concatenate([_box(lo, hi) for lo, hi in boxes])  # (36 * B, 6)
    pos, nrm = rows[:, :3], rows[:, 3:]
    # planar uvs: project along the face normal's axis
    axis = np.abs(nrm).argmax(axis=1)
    side = np.where(axis[:, None] == 0, pos[:, 1:], pos[:, ::2])
    uv = np.where(axis[:, None] == 2, pos[:, :2], side)
    return _part(pos, nrm, uv, color, name)


def make_counter(
    length_m: float, rng: np.random.Generator, depth_m: float = 0.6, height_m: float = 0.9
) -> Mesh:
    """A kitchen counter run: plinth, cabinet body with door gaps and handles, worktop on top.

    The worktop (3-4 cm) spans the full ``length_m`` x ``depth_m`` and overhangs the body's front
    (-y) by 2-3 cm; the plinth is recessed 5 cm. Doors are 0.4-0.6 m wide with a drawer row on
    top. Centred, base at z = 0, back at +y.
    """
    if length_m <= 0.1 or depth_m <= 0.1 or height_m <= 0.3:
        raise ValueError(f"counter too small: {length_m} x {depth_m} x {height_m} m")
    x0, x1 = -length_m / 2, length_m / 2
    y_front, y_back = -depth_m / 2, depth_m / 2
    top_t = rng.uniform(0.03, 0.04)
    overhang = rng.uniform(0.02, 0.03)
    plinth_h = min(0.1, 0.15 * height_m)
    body_front = y_front + overhang
    z_top = height_m - top_t
    n_doors = max(1, round(length_m / rng.uniform(0.4, 0.6)))
    door_w = length_m / n_doors
    drawer_z = z_top - min(0.16, 0.25 * (z_top - plinth_h))
    gap, proud = 0.004, 0.002  # door gap width, how far the gap strips stand out (m)
    lines: list[tuple[tuple, tuple]] = []
    handles: list[tuple[tuple, tuple]] = []
    yl = (body_front - proud, body_front)
    for i in range(1, n_doors):
        x = x0 + i * door_w
        lines.append(((x - gap / 2, yl[0], plinth_h), (x + gap / 2, yl[1], z_top)))
    lines.append(((x0, yl[0], drawer_z - gap / 2), (x1, yl[1], drawer_z + gap / 2)))
    hw = min(0.12, 0.4 * door_w)
    for i in range(n_doors):
        xc = x0 + (i + 0.5) * door_w
        zc = (drawer_z + z_top) / 2
        handles.append(((xc - hw / 2, yl[0] - 0.015, zc - 0.006), (xc + hw / 2, yl[0], zc + 0.006)))
        zd = drawer_z - 0.06
        handles.append(((xc - 0.006, yl[0] - 0.015, zd - hw / 2), (xc + 0.006, yl[0], zd + hw / 2)))
    front = _jitter(_FRONTS[rng.integers(len(_FRONTS))], rng, 0.04)
    worktop = _jitter(_WORKTOPS[rng.integers(len(_WORKTOPS))], rng, 0.04)
    return Mesh(
        [
            _boxes_part(
                [((x0, body_front + 0.05, 0.0), (x1, y_back, plinth_h))], (0.1,) * 3, "plinth"
            ),
            _boxes_part([((x0, body_front, plinth_h), (x1, y_back, z_top))], front, "counter_body"),
            _boxes_part(lines, (0.12, 0.12, 0.12), "door_gaps"),
            _boxes_part(handles, (0.7, 0.7, 0.72), "handles"),
            _boxes_part([((x0, y_front, z_top), (x1, y_back, height_m))], worktop, "worktop"),
        ]
    )


def _seed(key: str) -> int:
    """A stable 63-bit seed from a key."""
    return int.from_bytes(hashlib.sha256(key.encode()).digest()[:8], "big") >> 1


def _procedural_mesh(key: str) -> Mesh:
    """The mesh of a procedural variant from its key ("procedural#cushion-03", ...)."""
    kind, _, index = key.partition("#")[2].rpartition("-")
    rng = np.random.default_rng(_seed(key))
    if kind == "cushion":
        return make_cushion(rng)
    if kind == "counter":
        length = _COUNTER_LENGTHS_M[int(index) % len(_COUNTER_LENGTHS_M)]
        return make_counter(length, rng)
    from sim.standins import MAKERS

    if kind in MAKERS:
        return MAKERS[kind](rng)
    raise KeyError(f"unknown procedural furniture {key!r}")


def _procedural_models() -> list[FurnitureModel]:
    """The seeded cushion and counter variants, then the stand-ins of ``sim.standins``, sized
    from their meshes (pool set later)."""
    from sim.standins import KINDS

    kinds = [("cushion", "cushion", _N_CUSHIONS), ("counter", "counter", _N_COUNTERS), *KINDS]
    wall_kinds = {"mirror": Mount.WALL, "picture": Mount.WALL, "wallclock": Mount.WALL}
    out = []
    for kind, category, count in kinds:
        for i in range(count):
            key = f"{PROCEDURAL}#{kind}-{i:02d}"
            lo, hi = _procedural_mesh(key).bounds()
            size = hi - lo
            out.append(
                FurnitureModel(
                    key=key,
                    name=f"Procedural {kind}",
                    category=category,
                    width_m=float(size[0]),
                    depth_m=float(size[1]),
                    height_m=float(size[2]),
                    elevation_m=0.0,
                    against_wall=category in _AGAINST_WALL,
                    library=PROCEDURAL,
                    creator="emqa",
                    license="MIT",
                    pool="",
                    mount=wall_kinds.get(kind) or _MOUNTS.get(category, Mount.FLOOR),
                )
            )
    return out
