"""Floor and wall textures: GIMP's patterns (read from the installed ``gimp-data`` package, GPL,
credited in docs/assets.md, never copied into the repository) and procedural numpy ones.

A house's floors and walls draw from GIMP's patterns: where they are not installed,
`floor_texture` and `wall_texture` raise `TexturesMissing` (naming the package), since
procedural stand-ins would make other houses for the same seed. `PROCEDURAL_FALLBACK` is the
texture set that asks for those stand-ins explicitly.

Every texture is (H, W, 3) uint8 RGB with row 0 at the top (v = 1), seamless when repeated, and
comes with the size in metres one repetition should cover: the house generator sets
``uv = world metres / tile_m``.
"""

from __future__ import annotations

import struct
from dataclasses import dataclass
from pathlib import Path

import numpy as np

__all__ = [
    "GIMP_PATTERN_DIR",
    "PROCEDURAL_FALLBACK",
    "PROCEDURAL_KINDS",
    "ProceduralFallback",
    "TexturesMissing",
    "floor_texture",
    "gimp_patterns",
    "load_gimp_pattern",
    "pattern_tile_m",
    "procedural",
    "wall_texture",
]

GIMP_PATTERN_DIR = Path("/usr/share/gimp/2.0/patterns")
PROCEDURAL_KINDS = ("wood", "tiles", "plaster", "carpet", "fabric")
_SIZE = 256

# Curated GIMP patterns: path under GIMP_PATTERN_DIR -> (kinds, metres one repetition covers).
_GIMP: dict[str, tuple[tuple[str, ...], float]] = {
    "Wood/parque1.pat": (("floor", "parquet"), 0.5),
    "Wood/parque2.pat": (("floor", "parquet"), 0.5),
    "Wood/parque3.pat": (("floor", "parquet"), 0.4),
    "Wood/pine.pat": (("floor", "wood"), 0.25),
    "Wood/walnut.pat": (("floor", "wood"), 0.6),
    "Wood/wood1.pat": (("floor", "wood"), 0.5),
    "Wood/wood2.pat": (("floor", "wood"), 0.5),
    "Wood/wood3.pat": (("floor", "wood"), 0.3),
    "Wood/wood4.pat": (("floor", "wood"), 0.3),
    "Wood/wood5.pat": (("floor", "wood"), 0.5),
    "Wood/corkboard.pat": (("floor", "cork"), 0.5),
    "Stone/marble1.pat": (("floor", "marble"), 0.8),
    "Stone/marble2.pat": (("floor", "marble", "tiles"), 0.9),
    "Stone/marble3.pat": (("floor", "marble", "tiles"), 0.6),
    "Stone/pink_marble.pat": (("floor", "marble"), 0.8),
    "Stone/amethyst.pat": (("floor", "tiles"), 0.6),
    "Stone/slate.pat": (("floor", "stone"), 0.8),
    "Stone/granite1.pat": (("floor", "stone"), 0.6),
    "Stone/stone33.pat": (("floor", "stone"), 0.6),
    "Paper/paper.pat": (("wall", "plaster", "paper"), 0.6),
    "Paper/crinklepaper.pat": (("wall", "paper"), 0.8),
    "Stone/cracked.pat": (("wall", "plaster"), 0.8),
    "Stone/brick.pat": (("wall", "brick"), 0.3),
    "Fabric/burlap.pat": (("wall", "fabric"), 0.25),
    "Legacy/fibers.pat": (("wall", "fabric"), 0.4),
    "Legacy/recessed.pat": (("wall", "fabric"), 0.3),
}

# Paints for walls and base colours for floors, sRGB 0..1.
_WALL_PAINTS = (
    (0.93, 0.92, 0.88), (0.95, 0.93, 0.86), (0.88, 0.86, 0.80), (0.82, 0.84, 0.83),
    (0.80, 0.86, 0.90), (0.78, 0.84, 0.76), (0.92, 0.85, 0.76), (0.90, 0.80, 0.78),
    (0.70, 0.72, 0.75), (0.96, 0.96, 0.96), (0.85, 0.78, 0.66), (0.72, 0.80, 0.84),
)  # fmt: skip
_WOODS = ((0.62, 0.42, 0.24), (0.75, 0.56, 0.36), (0.45, 0.29, 0.17), (0.82, 0.68, 0.48))
_TILES = ((0.90, 0.90, 0.88), (0.75, 0.74, 0.72), (0.55, 0.56, 0.58), (0.80, 0.72, 0.62))
_CARPETS = ((0.55, 0.50, 0.45), (0.40, 0.42, 0.48), (0.62, 0.55, 0.42), (0.50, 0.36, 0.34))
_FLOOR_MIX: dict[str, tuple[tuple[str, float], ...]] = {  # room type -> (source, weight)
    "bathroom": (("tiles", 0.45), ("g:tiles", 0.25), ("g:marble", 0.2), ("g:stone", 0.1)),
    "kitchen": (("tiles", 0.35), ("g:tiles", 0.2), ("g:stone", 0.15), ("wood", 0.15),
                ("g:marble", 0.15)),
    "bedroom": (("carpet", 0.35), ("wood", 0.3), ("g:wood", 0.2), ("g:parquet", 0.15)),
    "living": (("wood", 0.3), ("g:wood", 0.25), ("g:parquet", 0.25), ("carpet", 0.2)),
}  # fmt: skip
_FLOOR_DEFAULT = (("wood", 0.3), ("g:wood", 0.2), ("g:parquet", 0.2), ("tiles", 0.1),
                  ("carpet", 0.1), ("g:cork", 0.05), ("g:stone", 0.05))  # fmt: skip
_ROOM_ALIASES = {"living room": "living", "livingroom": "living", "lounge": "living",
                 "bath": "bathroom", "toilet": "bathroom", "wc": "bathroom"}  # fmt: skip


def load_gimp_pattern(path: str | Path) -> np.ndarray:
    """Pixels of a GIMP .pat file as (H, W, 3) uint8 RGB (grey expanded, alpha dropped).

    Format: big-endian u32 header_size, version, width, height, bytes_per_pixel (1 grey,
    2 grey+alpha, 3 RGB, 4 RGBA), the magic ``GPAT``, a name; pixels start at header_size.
    """
    data = Path(path).read_bytes()
    if len(data) < 24 or data[20:24] != b"GPAT":
        raise ValueError(f"{path}: not a GIMP pattern (no GPAT magic)")
    header_size, version, width, height, bpp = struct.unpack(">5I", data[:20])
    if bpp not in (1, 2, 3, 4) or len(data) < header_size + width * height * bpp:
        raise ValueError(f"{path}: bad pattern (version {version}, {width}x{height}x{bpp})")
    px = np.frombuffer(data, np.uint8, width * height * bpp, header_size)
    px = px.reshape(height, width, bpp)  # (H, W, bpp)
    rgb = px[:, :, :3] if bpp >= 3 else np.repeat(px[:, :, :1], 3, axis=2)
    return np.ascontiguousarray(rgb)


def gimp_patterns(kind: str) -> list[Path]:
    """Installed curated GIMP patterns of a kind, sorted.

    kind: "floor" (wood, parquet, cork, marble, stone, tiles) or "wall" (plaster, paper, brick,
    fabric), or one of those sub-kinds. Empty when gimp-data is not installed.
    """
    return sorted(
        GIMP_PATTERN_DIR / rel
        for rel, (kinds, _) in _GIMP.items()
        if kind in kinds and (GIMP_PATTERN_DIR / rel).is_file()
    )


class TexturesMissing(FileNotFoundError):
    """GIMP's curated patterns of ``kind`` are not (all) installed under `GIMP_PATTERN_DIR`."""

    def __init__(self, kind: str, missing: list[str]) -> None:
        self.kind, self.missing = kind, missing
        super().__init__(
            f"GIMP's {kind} patterns are not installed ({', '.join(missing)} missing under "
            f"{GIMP_PATTERN_DIR}): install the Debian package gimp-data, or ask for procedural "
            "textures (sim.textures.PROCEDURAL_FALLBACK), which make other houses for the same seed"
        )


def _installed_patterns(kind: str, procedural_fallback: bool) -> list[Path]:
    """`gimp_patterns` of ``kind``; `TexturesMissing` where some of them are not installed,
    unless ``procedural_fallback`` (then those installed, maybe none)."""
    paths = gimp_patterns(kind)
    if not procedural_fallback:
        curated = sorted(rel for rel, (kinds, _) in _GIMP.items() if kind in kinds)
        missing = [rel for rel in curated if not (GIMP_PATTERN_DIR / rel).is_file()]
        if missing:
            raise TexturesMissing(kind, missing)
    return paths


def pattern_tile_m(path: str | Path) -> float:
    """Metres one repetition of a curated GIMP pattern covers (0.5 for one not curated)."""
    rel = Path(path).relative_to(GIMP_PATTERN_DIR).as_posix() if Path(path).is_absolute() else path
    return _GIMP.get(str(rel), ((), 0.5))[1]


def _noise(rng: np.random.Generator, size: int, scale_px: float, aniso: float = 1.0) -> np.ndarray:
    """(size, size) float64 seamless (periodic) noise, zero mean, unit std, features ~scale_px.

    aniso > 1 stretches features along x (columns).
    """
    white = rng.standard_normal((size, size))
    fy = np.fft.fftfreq(size)[:, None]
    fx = np.fft.fftfreq(size)[None, :] * aniso
    spectrum = np.fft.fft2(white) * np.exp(-((fx**2 + fy**2) * (scale_px**2) * 2.0))
    out = np.real(np.fft.ifft2(spectrum))
    return (out - out.mean()) / (out.std() + 1e-12)


def _to_rgb(lum: np.ndarray, color: tuple[float, float, float] | np.ndarray) -> np.ndarray:
    """(H, W) brightness around 1 times an sRGB colour -> (H, W, 3) uint8."""
    rgb = lum[:, :, None] * np.asarray(color, np.float64)[None, None, :]
    return np.clip(rgb * 255.0 + 0.5, 0, 255).astype(np.uint8)


def procedural(kind: str, rng: np.random.Generator) -> np.ndarray:
    """A seamless (256, 256, 3) uint8 texture of a kind in ``PROCEDURAL_KINDS``, random colours."""
    n = _SIZE
    yy, xx = np.mgrid[0:n, 0:n].astype(np.float64)  # (n, n) pixel rows, cols
    if kind == "wood":
        planks = int(rng.choice([4, 5, 8]))
        plank_h = n / planks
        row = np.floor(yy / plank_h).astype(int)  # plank index per pixel
        base = np.asarray(_WOODS[rng.integers(len(_WOODS))]) * rng.uniform(0.9, 1.1, 3)
        shade = 1.0 + rng.normal(0, 0.07, planks)[row]
        warp = _noise(rng, n, 12.0, aniso=0.15)
        cycles = int(rng.integers(6, 14)) * planks
        grain = np.sin(2 * np.pi * (cycles * yy / n + 0.6 * warp))
        lum = shade * (1.0 + 0.1 * grain + 0.04 * _noise(rng, n, 1.5, aniso=0.2))
        seam_y = (yy % plank_h) < 1.0
        joints = rng.uniform(0, n, planks)[row]  # one butt joint per plank, periodic in x
        seam_x = np.abs(((xx - joints + n / 2) % n) - n / 2) < 1.0
        lum = np.where(seam_y | seam_x, lum * 0.6, lum)
        return _to_rgb(lum, base)
    if kind == "tiles":
        per = int(rng.choice([2, 4]))
        tile = n / per
        grout = rng.uniform(2.0, 4.0)
        base = np.asarray(_TILES[rng.integers(len(_TILES))]) * rng.uniform(0.92, 1.05, 3)
        ti, tj = (yy // tile).astype(int), (xx // tile).astype(int)
        shade = 1.0 + rng.normal(0, 0.03, (per, per))[ti, tj]
        lum = shade * (1.0 + 0.03 * _noise(rng, n, 6.0) + 0.02 * _noise(rng, n, 1.0))
        is_grout = ((yy % tile) < grout) | ((xx % tile) < grout)
        grout_lum = rng.uniform(0.55, 0.8) if base.mean() > 0.6 else rng.uniform(0.9, 1.3)
        return _to_rgb(np.where(is_grout, grout_lum, lum), base)
    if kind == "plaster":
        base = np.asarray(_WALL_PAINTS[rng.integers(len(_WALL_PAINTS))])
        lum = 1.0 + 0.025 * _noise(rng, n, 20.0) + 0.02 * _noise(rng, n, 3.0)
        lum += 0.015 * _noise(rng, n, 0.8)
        return _to_rgb(lum, base)
    if kind == "carpet":
        base = np.asarray(_CARPETS[rng.integers(len(_CARPETS))]) * rng.uniform(0.9, 1.1, 3)
        lum = 1.0 + 0.12 * _noise(rng, n, 0.6) + 0.04 * _noise(rng, n, 16.0)
        return _to_rgb(lum, base)
    if kind == "fabric":
        base = rng.uniform(0.3, 0.85, 3)
        f = int(rng.choice([32, 48, 64]))  # threads per texture side: integer -> seamless
        warp_t = np.sin(2 * np.pi * f * xx / n) * np.sign(np.sin(np.pi * f * yy / n))
        lum = 1.0 + 0.08 * warp_t + 0.06 * _noise(rng, n, 0.7) + 0.03 * _noise(rng, n, 24.0)
        return _to_rgb(lum, base)
    raise ValueError(f"unknown procedural texture {kind!r}; known: {', '.join(PROCEDURAL_KINDS)}")


def _tint(tex: np.ndarray, rng: np.random.Generator, amount: float) -> np.ndarray:
    """Random colour cast (per-channel gain ~ 1 +- amount) and brightness change."""
    gain = (1.0 + rng.normal(0.0, amount, 3)) * rng.uniform(0.85, 1.1)
    return np.clip(tex * gain[None, None, :] + 0.5, 0, 255).astype(np.uint8)


def _paint(tex: np.ndarray, color: tuple[float, float, float], contrast: float) -> np.ndarray:
    """A pattern's luminance, contrast scaled, as brightness of a paint colour."""
    lum = tex.astype(np.float64).mean(axis=2) / 255.0
    lum = 1.0 + contrast * (lum / max(lum.mean(), 1e-6) - 1.0)
    return _to_rgb(lum, color)


def _choose(rng: np.random.Generator, mix: tuple[tuple[str, float], ...]) -> str:
    names = [m for m, _ in mix]
    w = np.array([p for _, p in mix])
    return names[int(rng.choice(len(names), p=w / w.sum()))]


def floor_texture(
    rng: np.random.Generator, room_type: str, procedural_fallback: bool = False
) -> tuple[np.ndarray, float]:
    """(texture (H, W, 3) uint8, tile size m) for a room's floor, e.g. tiles in a bathroom.

    room_type: e.g. "bathroom", "kitchen", "bedroom", "living", anything else gets a generic mix.
    A GIMP pattern drawn where gimp-data is not installed: `TexturesMissing`, or with
    ``procedural_fallback`` a procedural texture (one random draw fewer: another house).
    """
    key = room_type.lower().replace("_", " ").strip()
    mix = _FLOOR_MIX.get(_ROOM_ALIASES.get(key, key), _FLOOR_DEFAULT)
    source = _choose(rng, mix)
    if source.startswith("g:"):
        paths = _installed_patterns(source[2:], procedural_fallback)
        if paths:
            path = paths[int(rng.integers(len(paths)))]
            tex = load_gimp_pattern(path)
            return _tint(tex, rng, 0.06), pattern_tile_m(path) * rng.uniform(0.85, 1.2)
        source = "tiles" if source[2:] in ("tiles", "marble", "stone") else "wood"
    tile_m = {"wood": (1.0, 2.0), "tiles": (0.6, 1.2), "carpet": (0.8, 1.5)}[source]
    return _tint(procedural(source, rng), rng, 0.04), float(rng.uniform(*tile_m))


def wall_texture(
    rng: np.random.Generator, procedural_fallback: bool = False
) -> tuple[np.ndarray, float]:
    """(texture (H, W, 3) uint8, tile size m) for walls: mostly paint, sometimes paper or brick;
    GIMP's patterns missing: as `floor_texture`."""
    paint = _WALL_PAINTS[int(rng.integers(len(_WALL_PAINTS)))]
    source = _choose(rng, (("plaster", 0.5), ("g:plaster", 0.2), ("g:paper", 0.1),
                           ("g:brick", 0.08), ("g:fabric", 0.06), ("fabric", 0.06)))  # fmt: skip
    if source.startswith("g:"):
        paths = _installed_patterns(source[2:], procedural_fallback)
        if paths:
            path = paths[int(rng.integers(len(paths)))]
            tex, tile_m = load_gimp_pattern(path), pattern_tile_m(path) * rng.uniform(0.9, 1.2)
            if source == "g:brick":
                return _tint(tex, rng, 0.05), tile_m
            return _paint(tex, paint, rng.uniform(0.15, 0.4)), tile_m
        source = "plaster"
    if source == "fabric":
        return _paint(procedural("fabric", rng), paint, 0.6), float(rng.uniform(0.3, 0.6))
    return _paint(procedural("plaster", rng), paint, 1.0), float(rng.uniform(1.0, 2.0))


@dataclass(frozen=True)
class ProceduralFallback:
    """A texture set for `sim.house` (``textures=``) that makes procedural floors and walls
    where GIMP's patterns are not installed, instead of `TexturesMissing`: for the same seed,
    other houses than with the patterns."""

    def floor_texture(self, rng: np.random.Generator, room_type: str) -> tuple[np.ndarray, float]:
        return floor_texture(rng, room_type, procedural_fallback=True)

    def wall_texture(self, rng: np.random.Generator) -> tuple[np.ndarray, float]:
        return wall_texture(rng, procedural_fallback=True)


PROCEDURAL_FALLBACK = ProceduralFallback()
