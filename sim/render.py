"""Headless rasteriser for the synthetic houses: RGB, metric depth and instance ids.

OpenGL 3.3 through moderngl on a standalone EGL context (Mesa llvmpipe when there is no GPU).
The scene is static, so ``set_scene`` bakes every object into world space once and packs all of it
into one vertex buffer with one texture array; ``render`` then frustum-culls whole objects by their
bounding boxes and draws the visible ranges of that buffer.

Conventions (``storage/conventions.py``): world z up, metres; camera optical frame x right, y down,
z forward; ``c2w`` camera-to-world; OpenCV pixel centres at integer coordinates. The projection is
built so that GL's bottom-up read-back order yields image rows top-down without a flip: image row
``v`` is GL window row ``v``, whose centre is at window y = v + 0.5.

Shading: Lambert with ambient, a sun and point lights (1 / (1 + k d^2) falloff), two-sided
(|N.L|, no back-face culling, because meshes come with inconsistent normals and windings), no
shadows; optionally (``LightConfig``) screen-space ambient occlusion darkens creases, corners
and the floor under furniture, and extra lamps stand in the rooms. Albedo is the texture where
a material has one (``Material.color`` is then ignored), else ``Material.color``; both are read
as sRGB, lit in linear space and written back as sRGB.
"""

from __future__ import annotations

import hashlib
import logging
import math
from dataclasses import dataclass

import cv2
import moderngl
import numpy as np

from sim.mesh import MeshPart, SceneObject
from storage.conventions import Intrinsics, MapGeometry

__all__ = [
    "EGLUnavailable",
    "Frame",
    "LightConfig",
    "Lighting",
    "PointLight",
    "RenderError",
    "Renderer",
    "ambient_occlusion",
]

log = logging.getLogger(__name__)

MAX_POINT_LIGHTS = 32
TOPDOWN_TILE = 4096  # largest top-down framebuffer side, cells
_EMPTY_Z = -1.0e30  # cleared top-down height, replaced by -inf on read-back
_FLOATS_PER_VERTEX = 13  # pos 3, normal 3, uv 2, rgb + texture layer 4, instance id 1

_VERTEX = """
#version 330
uniform mat4 u_mvp;   // world -> clip
uniform vec4 u_zrow;  // third row of w2c: optical z of a world point
in vec3 in_pos;
in vec3 in_nrm;
in vec2 in_uv;
in vec4 in_mat;       // sRGB colour, texture layer (-1 = none)
in float in_id;
out vec3 v_pos;
out vec3 v_nrm;
out vec2 v_uv;
out float v_z;
flat out vec4 v_mat;
flat out float v_id;
void main() {
    vec4 p = vec4(in_pos, 1.0);
    gl_Position = u_mvp * p;
    v_z = dot(u_zrow, p);
    v_pos = in_pos;
    v_nrm = in_nrm;
    v_uv = in_uv;
    v_mat = in_mat;
    v_id = in_id;
}
"""

_FRAGMENT = f"""
#version 330
uniform sampler2DArray u_tex;
uniform vec3 u_ambient;
uniform vec3 u_sun_dir;
uniform vec3 u_sun_col;
uniform int u_n_points;
uniform vec3 u_pt_pos[{MAX_POINT_LIGHTS}];
uniform vec3 u_pt_col[{MAX_POINT_LIGHTS}];   // colour * intensity
uniform float u_pt_k[{MAX_POINT_LIGHTS}];
in vec3 v_pos;
in vec3 v_nrm;
in vec2 v_uv;
in float v_z;
flat in vec4 v_mat;
flat in float v_id;
layout(location = 0) out vec4 f_rgb;
layout(location = 1) out vec2 f_zid;
void main() {{
    vec3 albedo = v_mat.w < 0.0 ? v_mat.rgb : texture(u_tex, vec3(v_uv, v_mat.w)).rgb;
    albedo = pow(albedo, vec3(2.2));
    float len_n = length(v_nrm);
    vec3 n = len_n > 1e-12 ? v_nrm / len_n : vec3(0.0, 0.0, 1.0);
    vec3 light = u_ambient + u_sun_col * abs(dot(n, u_sun_dir));
    for (int i = 0; i < u_n_points; ++i) {{
        vec3 d = u_pt_pos[i] - v_pos;
        float d2 = dot(d, d);
        light += u_pt_col[i] * abs(dot(n, d)) * inversesqrt(max(d2, 1e-8)) / (1.0 + u_pt_k[i] * d2);
    }}
    f_rgb = vec4(pow(clamp(albedo * light, 0.0, 1.0), vec3(1.0 / 2.2)), 1.0);
    f_zid = vec2(v_z, v_id);
}}
"""

_TOPDOWN_VERTEX = """
#version 330
uniform vec4 u_xy;  // ndc = world xy * u_xy.xy + u_xy.zw
uniform vec2 u_z;   // ndc z = world z * u_z.x + u_z.y (z_max -> -1, the near plane)
in vec3 in_pos;
in float in_id;
out float v_z;
flat out float v_id;
void main() {
    gl_Position = vec4(in_pos.xy * u_xy.xy + u_xy.zw, in_pos.z * u_z.x + u_z.y, 1.0);
    v_z = in_pos.z;
    v_id = in_id;
}
"""

_TOPDOWN_FRAGMENT = """
#version 330
in float v_z;
flat in float v_id;
layout(location = 0) out vec2 f_zid;
void main() { f_zid = vec2(v_z, v_id); }
"""


class RenderError(RuntimeError):
    """Base of the renderer's errors."""


class EGLUnavailable(RenderError):
    """No headless OpenGL context could be created."""


@dataclass(frozen=True)
class PointLight:
    """A point light; its contribution falls off as intensity / (1 + falloff_k d^2), d in metres."""

    position: tuple[float, float, float]
    color: tuple[float, float, float]
    intensity: float
    falloff_k: float = 0.4


@dataclass(frozen=True)
class Lighting:
    """Ambient light, a directional sun (direction it shines along; sign irrelevant) and points.

    Colours are linear RGB multipliers of the albedo (1.0 = full).
    """

    ambient: tuple[float, float, float]
    sun_direction: tuple[float, float, float]
    sun_color: tuple[float, float, float]
    points: tuple[PointLight, ...] = ()

    @classmethod
    def random(
        cls, rng: np.random.Generator, room_centres: list[tuple[float, float]], ceiling_m: float
    ) -> Lighting:
        """Varied lighting: warm to cool, dim to bright, one light per room just under the ceiling.

        room_centres: world (x, y) metres of each room; ceiling_m: ceiling height in metres.
        """
        warm, cool = np.array([1.0, 0.80, 0.62]), np.array([0.82, 0.90, 1.0])
        t = rng.uniform()
        tint = (1 - t) * warm + t * cool
        bright = rng.uniform(0.65, 1.25)
        ambient = tint * rng.uniform(0.18, 0.32) * bright
        az, tilt = rng.uniform(0, 2 * math.pi), rng.uniform(0.3, 1.5)
        sun = np.array([math.cos(az) * tilt, math.sin(az) * tilt, -1.0])
        sun /= np.linalg.norm(sun)
        sun_color = (0.5 * tint + 0.5 * np.array([1.0, 0.97, 0.92])) * rng.uniform(0.15, 0.4)
        sun_color = sun_color * bright
        points = []
        for x, y in room_centres:
            jitter = np.clip(tint + rng.normal(0, 0.04, 3), 0.5, 1.0)
            pos = (
                float(x + rng.uniform(-0.3, 0.3)),
                float(y + rng.uniform(-0.3, 0.3)),
                float(ceiling_m - rng.uniform(0.15, 0.35)),
            )
            inten = float(rng.uniform(0.6, 1.2) * bright)
            points.append(PointLight(pos, _tup(jitter), inten))
        return cls(_tup(ambient), _tup(sun), _tup(sun_color), tuple(points))

    def with_lamps(
        self, rng: np.random.Generator, rooms: list[tuple[float, float, float, float]], n: int
    ) -> Lighting:
        """These lights plus ``n`` warm lamps per room (x0, y0, x1, y1 metres) at 0.5-1.7 m,
        anywhere 0.3 m inside its walls, drawn from ``rng``; at most MAX_POINT_LIGHTS in all."""
        lamps = []
        for x0, y0, x1, y1 in rooms:
            for _ in range(n):
                pos = (
                    float(rng.uniform(x0 + 0.3, max(x0 + 0.3, x1 - 0.3))),
                    float(rng.uniform(y0 + 0.3, max(y0 + 0.3, y1 - 0.3))),
                    float(rng.uniform(0.5, 1.7)),
                )
                colour = _tup(np.array([1.0, 0.78, 0.55]) + rng.uniform(-0.05, 0.05, 3))
                lamps.append(PointLight(pos, colour, float(rng.uniform(0.2, 0.5)), 1.5))
        points = (self.points + tuple(lamps))[:MAX_POINT_LIGHTS]
        return Lighting(self.ambient, self.sun_direction, self.sun_color, points)


@dataclass(frozen=True)
class LightConfig:
    """Light beyond ``Lighting.random``: ``lamps_per_room`` extra lamps (sim.world), and
    ``ambient_occlusion`` the strength (0 = off, 1 = fully occluded creases black) of the
    screen-space ambient occlusion within ``ao_radius_m``."""

    lamps_per_room: int = 0
    ambient_occlusion: float = 0.0
    ao_radius_m: float = 0.3

    def __post_init__(self) -> None:
        if self.lamps_per_room < 0 or not 0.0 <= self.ambient_occlusion <= 1.0:
            raise ValueError(
                f"need lamps_per_room >= 0 and 0 <= ambient_occlusion <= 1, got "
                f"{self.lamps_per_room}, {self.ambient_occlusion}"
            )
        if self.ao_radius_m <= 0:
            raise ValueError(f"ao_radius_m must be > 0, got {self.ao_radius_m}")


def ambient_occlusion(depth_m: np.ndarray, intr: Intrinsics, radius_m: float) -> np.ndarray:
    """(H, W) float32 occlusion in [0, 1] of each pixel's surface by the surfaces within
    ``radius_m`` in front of it (screen-space, 16 samples at half resolution; 0 = open).

    For each sample around a pixel (8 directions at 0.5 and 1 radius, the radius projected at
    the pixel's depth), occlusion is the cosine between the surface normal and the direction
    to the sampled point, less 0.1, fading to nothing at twice the radius."""
    h, w = depth_m.shape
    d = depth_m[::2, ::2].astype(np.float32)  # (h2, w2) half resolution
    h2, w2 = d.shape
    vs, us = np.mgrid[0:h2, 0:w2].astype(np.float32)
    fx, fy = intr.fx / 2, intr.fy / 2
    cx, cy = (intr.cx - 0.5) / 2, (intr.cy - 0.5) / 2
    pts = np.stack([(us - cx) / fx * d, (vs - cy) / fy * d, d], -1)  # (h2, w2, 3) optical
    n = np.cross(np.gradient(pts, axis=1), np.gradient(pts, axis=0))
    n /= np.linalg.norm(n, axis=-1, keepdims=True) + 1e-9
    n *= -np.sign((n * pts).sum(-1, keepdims=True) + 1e-12)  # toward the camera
    px, py, pz = cv2.split(pts)  # planar (h2, w2) each: fast element-wise work below
    nx, ny, nz = cv2.split(np.ascontiguousarray(n, np.float32))
    r_px = np.clip(radius_m * fx / np.maximum(d, 1e-3), 1.0, 16.0)
    occ = np.zeros((h2, w2), np.float32)
    for k in range(8):
        a = (k + 0.5) * math.pi / 4
        for s in (0.5, 1.0):
            mu = us + np.float32(s * math.cos(a)) * r_px
            mv = vs + np.float32(s * math.sin(a)) * r_px
            q = cv2.remap(pts, mu, mv, cv2.INTER_NEAREST, borderMode=cv2.BORDER_REPLICATE)
            qx, qy, qz = cv2.split(q)
            vx, vy, vz = qx - px, qy - py, qz - pz
            dist = np.sqrt(vx * vx + vy * vy + vz * vz) + 1e-6
            cos = (vx * nx + vy * ny + vz * nz) / dist
            fade = np.clip(2.0 - dist / radius_m, 0.0, 1.0)
            occ += np.where(qz > 0, np.maximum(cos - 0.1, 0.0) * fade, 0.0)
    occ = np.where(d > 0, occ / 16.0, 0.0).astype(np.float32)
    return cv2.resize(occ, (w, h), interpolation=cv2.INTER_LINEAR)


def _tup(a: np.ndarray) -> tuple[float, float, float]:
    return (float(a[0]), float(a[1]), float(a[2]))


@dataclass
class Frame:
    """One rendered view.

    rgb: (H, W, 3) uint8; depth_m: (H, W) float32 optical z in metres, 0 where nothing was hit;
    instance: (H, W) uint16 ``SceneObject.instance_id``, 0 for structure and background.
    """

    rgb: np.ndarray
    depth_m: np.ndarray
    instance: np.ndarray


def projection_matrix(intr: Intrinsics, near_m: float, far_m: float) -> np.ndarray:
    """(4, 4) float64 optical frame -> GL clip space, rows top-down in GL window coordinates.

    Pixel (u, v) of the OpenCV image (centre at integer u, v) is GL window pixel (u, v) with centre
    (u + 0.5, v + 0.5): x_ndc = 2 (u + 0.5) / W - 1 with u = fx x / z + cx, likewise y; w = z.
    """
    w, h = intr.width, intr.height
    p = np.zeros((4, 4), np.float64)
    p[0, 0] = 2.0 * intr.fx / w
    p[0, 2] = 2.0 * (intr.cx + 0.5) / w - 1.0
    p[1, 1] = 2.0 * intr.fy / h
    p[1, 2] = 2.0 * (intr.cy + 0.5) / h - 1.0
    p[2, 2] = (far_m + near_m) / (far_m - near_m)
    p[2, 3] = -2.0 * far_m * near_m / (far_m - near_m)
    p[3, 2] = 1.0
    return p


def _create_context() -> moderngl.Context:
    try:
        return moderngl.create_standalone_context(backend="egl", require=330)
    except Exception as exc:
        raise EGLUnavailable(
            f"cannot create a headless EGL OpenGL 3.3 context ({exc}); on Debian/Ubuntu install "
            "libegl1 libegl-mesa0 libgl1-mesa-dri (Mesa llvmpipe needs no GPU)"
        ) from exc


def _bake(part: MeshPart, transform: np.ndarray, layer: int, instance_id: int) -> np.ndarray:
    """(N, 13) float32 interleaved world-space vertices: pos, normal, uv, rgb, layer, id."""
    tf = np.asarray(transform, np.float64)
    rot, shift = tf[:3, :3], tf[:3, 3]
    v = np.empty((len(part.positions), _FLOATS_PER_VERTEX), np.float32)
    v[:, 0:3] = np.asarray(part.positions, np.float64) @ rot.T + shift
    v[:, 3:6] = np.asarray(part.normals, np.float64) @ np.linalg.inv(rot)  # (R^-T n) as rows
    v[:, 6:8] = part.uvs
    v[:, 8:11] = np.clip(part.material.color, 0.0, 1.0)
    v[:, 11] = layer
    v[:, 12] = instance_id
    return v


def _weld(v: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Merge bit-identical vertices: (V, 13) unique in first-use order and (N,) uint32 indices.

    Indexed drawing lets the rasteriser's vertex cache shade a shared vertex once.
    """
    rows = np.ascontiguousarray(v).view(np.dtype((np.void, v.dtype.itemsize * v.shape[1])))
    _, first, inverse = np.unique(rows.ravel(), return_index=True, return_inverse=True)
    order = np.argsort(first, kind="stable")  # unique ids -> first-use order
    rank = np.empty_like(order)
    rank[order] = np.arange(len(order))
    return v[first[order]], rank[inverse.ravel()].astype(np.uint32)


def _texture_layer(tex: np.ndarray, size: int) -> np.ndarray:
    """(size, size, 3) uint8 of an (H, W, 3|4) or (H, W) texture, resampled with wrap-around."""
    tex = np.asarray(tex)
    if tex.ndim == 2:
        tex = np.repeat(tex[:, :, None], 3, axis=2)  # (H, W) -> (H, W, 3)
    tex = np.ascontiguousarray(tex[:, :, :3])
    if tex.dtype != np.uint8:
        tex = np.clip(tex * (255.0 if tex.dtype.kind == "f" else 1.0), 0, 255).astype(np.uint8)
    h, w = tex.shape[:2]
    if h > size or w > size:  # area-average down the axes that are too large
        tex = cv2.resize(tex, (min(w, size), min(h, size)), interpolation=cv2.INTER_AREA)
        h, w = tex.shape[:2]
    if (h, w) == (size, size):
        return tex
    # Upsampling: remap with wrap-around so the seams of repeating textures stay seamless.
    j = ((np.arange(size, dtype=np.float32) + 0.5) * (w / size) - 0.5)[None, :].repeat(size, 0)
    i = ((np.arange(size, dtype=np.float32) + 0.5) * (h / size) - 0.5)[:, None].repeat(size, 1)
    return cv2.remap(tex, j, i, cv2.INTER_CUBIC, borderMode=cv2.BORDER_WRAP)


class Renderer:
    """Renders a static scene from pinhole cameras and as a top-down orthographic map.

    One GL context per renderer; not thread-safe. Use as a context manager or call ``close``.
    ``max_texture`` caps the side of the (square) texture array layers every texture is
    resampled to; the layers are the smallest power of two >= the largest texture, up to that cap.
    ``topdown_tile`` is the largest top-down framebuffer side; bigger maps are rendered in tiles.
    """

    def __init__(
        self,
        intr: Intrinsics,
        near_m: float = 0.05,
        far_m: float = 30.0,
        max_texture: int = 512,
        topdown_tile: int = TOPDOWN_TILE,
        light: LightConfig | None = None,
    ) -> None:
        if not 0 < near_m < far_m:
            raise ValueError(f"need 0 < near_m < far_m, got {near_m}, {far_m}")
        self.intr = intr
        self.near_m, self.far_m = near_m, far_m
        self.max_texture = max_texture
        self.topdown_tile = topdown_tile
        self.light = light or LightConfig()
        self._ctx = _create_context()
        ctx = self._ctx
        self._max_fb = min(
            int(ctx.info["GL_MAX_RENDERBUFFER_SIZE"]), int(ctx.info["GL_MAX_TEXTURE_SIZE"])
        )
        if intr.width > self._max_fb or intr.height > self._max_fb:
            raise ValueError(f"image {intr.width}x{intr.height} exceeds GL limit {self._max_fb}")
        self._prog = ctx.program(vertex_shader=_VERTEX, fragment_shader=_FRAGMENT)
        self._td_prog = ctx.program(
            vertex_shader=_TOPDOWN_VERTEX, fragment_shader=_TOPDOWN_FRAGMENT
        )
        size = (intr.width, intr.height)
        self._rgb_rb = ctx.renderbuffer(size, 4)
        self._zid_rb = ctx.renderbuffer(size, 2, dtype="f4")
        self._depth_rb = ctx.depth_renderbuffer(size)
        self._fbo = ctx.framebuffer([self._rgb_rb, self._zid_rb], self._depth_rb)
        self._proj = projection_matrix(intr, near_m, far_m)
        self._td_fbo: moderngl.Framebuffer | None = None
        self._td_atts: tuple[moderngl.Renderbuffer, ...] = ()
        self._td_size = (0, 0)
        self._scene: list[moderngl.Buffer | moderngl.VertexArray | moderngl.TextureArray] = []
        self._vao: moderngl.VertexArray | None = None
        self._td_vao: moderngl.VertexArray | None = None
        self._ranges = np.zeros((0, 2), np.int64)  # (n_objects, [first, count]) in indices
        self._lo = np.zeros((0, 3))  # (n_objects, 3) world AABB min, metres
        self._hi = np.zeros((0, 3))
        self._top_down = np.zeros(0, bool)
        self._z_min = 0.0
        self._closed = False

    # ------------------------------------------------------------------ scene
    def set_scene(self, objects: list[SceneObject], lighting: Lighting) -> None:
        """Upload the objects (baked to world space) and lighting, replacing any earlier scene."""
        self._release_scene()
        ctx = self._ctx
        objects = sorted(objects, key=lambda o: not o.top_down)  # top-down ones first: fewer draws
        layers: dict[bytes, int] = {}
        textures: list[np.ndarray] = []
        verts: list[np.ndarray] = []  # per part (V, 13) float32
        indices: list[np.ndarray] = []  # per part (3T,) uint32 into the whole vertex buffer
        ranges, lo, hi, top = [], [], [], []
        first, n_verts = 0, 0
        for obj in objects:
            if not 0 <= obj.instance_id <= 65535:
                raise ValueError(f"instance_id {obj.instance_id} of {obj.name!r} not in 0..65535")
            count, k0 = 0, len(verts)
            for part in obj.mesh.parts:
                n = len(part.positions)
                if n % 3:
                    raise ValueError(f"{obj.name!r}: {n} vertices is not a multiple of 3")
                if n == 0:
                    continue
                layer = -1
                if part.material.texture is not None:
                    tex = np.ascontiguousarray(part.material.texture)
                    key = hashlib.blake2b(tex.tobytes(), digest_size=16).digest()
                    key += repr((tex.shape, tex.dtype.str)).encode()
                    layer = layers.setdefault(key, len(textures))
                    if layer == len(textures):
                        textures.append(tex)
                v, idx = _weld(_bake(part, obj.transform, layer, obj.instance_id))
                verts.append(v)
                indices.append(idx + np.uint32(n_verts))
                n_verts += len(v)
                count += n
            if count == 0:
                continue
            ranges.append((first, count))
            lo.append(np.min([c[:, :3].min(axis=0) for c in verts[k0:]], axis=0))
            hi.append(np.max([c[:, :3].max(axis=0) for c in verts[k0:]], axis=0))
            top.append(obj.top_down)
            first += count
        if not verts:
            verts.append(np.zeros((3, _FLOATS_PER_VERTEX), np.float32))
            indices.append(np.arange(3, dtype=np.uint32))
        vbo = ctx.buffer(np.concatenate(verts).tobytes())
        ibo = ctx.buffer(np.concatenate(indices).tobytes())
        tex_arr = self._texture_array(textures)
        self._scene = [vbo, ibo, tex_arr]
        fmt = "3f 3f 2f 4f 1f"
        self._vao = ctx.vertex_array(
            self._prog,
            [(vbo, fmt, "in_pos", "in_nrm", "in_uv", "in_mat", "in_id")],
            index_buffer=ibo,
            index_element_size=4,
        )
        self._td_vao = ctx.vertex_array(
            self._td_prog,
            [(vbo, "3f 5x4 4x4 1f", "in_pos", "in_id")],
            index_buffer=ibo,
            index_element_size=4,
        )
        self._scene += [self._vao, self._td_vao]
        self._ranges = np.array(ranges, np.int64).reshape(-1, 2)
        self._lo = np.array(lo, np.float64).reshape(-1, 3)
        self._hi = np.array(hi, np.float64).reshape(-1, 3)
        self._top_down = np.array(top, bool)
        self._z_min = float(self._lo[:, 2].min()) if len(lo) else 0.0
        tex_arr.use(0)
        self._prog["u_tex"].value = 0
        self._set_lighting(lighting)
        log.info(
            "scene: %d objects, %d triangles, %d textures of %dpx",
            len(ranges),
            first // 3,
            len(textures),
            tex_arr.width,
        )

    def _texture_array(self, textures: list[np.ndarray]) -> moderngl.TextureArray:
        """All textures as layers of one mipmapped, repeating, trilinear texture array."""
        biggest = max((max(t.shape[:2]) for t in textures), default=1)
        size = 1 << max(0, math.ceil(math.log2(biggest)))
        size = max(1, min(size, self.max_texture, int(self._ctx.info["GL_MAX_TEXTURE_SIZE"])))
        data = np.zeros((max(1, len(textures)), size, size, 3), np.uint8)  # (L, S, S, 3)
        for i, t in enumerate(textures):
            # Material textures have row 0 at v = 1; GL puts the first row uploaded at t = 0.
            data[i] = _texture_layer(t, size)[::-1]
        arr = self._ctx.texture_array((size, size, len(data)), 3, data.tobytes(), alignment=1)
        arr.repeat_x = arr.repeat_y = True
        arr.build_mipmaps()
        arr.filter = (moderngl.LINEAR_MIPMAP_LINEAR, moderngl.LINEAR)
        return arr

    def _set_lighting(self, lighting: Lighting) -> None:
        prog = self._prog
        if len(lighting.points) > MAX_POINT_LIGHTS:
            raise ValueError(f"{len(lighting.points)} point lights; at most {MAX_POINT_LIGHTS}")
        sun = np.asarray(lighting.sun_direction, np.float64)
        norm = float(np.linalg.norm(sun))
        prog["u_ambient"].value = tuple(lighting.ambient)
        prog["u_sun_dir"].value = _tup(sun / norm) if norm > 0 else (0.0, 0.0, 0.0)
        prog["u_sun_col"].value = tuple(lighting.sun_color)
        prog["u_n_points"].value = len(lighting.points)
        pos = np.zeros((MAX_POINT_LIGHTS, 3), np.float32)
        col = np.zeros((MAX_POINT_LIGHTS, 3), np.float32)
        k = np.zeros(MAX_POINT_LIGHTS, np.float32)
        for i, p in enumerate(lighting.points):
            pos[i], col[i], k[i] = p.position, np.asarray(p.color) * p.intensity, p.falloff_k
        prog["u_pt_pos"].write(pos.tobytes())
        prog["u_pt_col"].write(col.tobytes())
        prog["u_pt_k"].write(k.tobytes())

    # ------------------------------------------------------------------ views
    def _draw(self, vao: moderngl.VertexArray, order: np.ndarray) -> None:
        """Draw objects in the order of ``order`` (k,) int, merging runs of adjacent ranges."""
        if len(order) == 0:
            return
        starts = np.flatnonzero(np.diff(order, prepend=-2) != 1)  # runs of consecutive objects
        ends = np.append(starts[1:], len(order)) - 1
        for s, e in zip(order[starts], order[ends], strict=True):
            first = int(self._ranges[s, 0])
            count = int(self._ranges[e, 0] + self._ranges[e, 1]) - first
            vao.render(moderngl.TRIANGLES, vertices=count, first=first)

    def _in_frustum(self, mvp: np.ndarray) -> np.ndarray:
        """(n_objects,) bool: bounding box not entirely outside one clip plane."""
        corners = np.stack(
            [
                np.where(np.array([(i >> b) & 1 for b in range(3)], bool), self._hi, self._lo)
                for i in range(8)
            ],
            axis=1,
        )  # (n, 8, 3)
        clip = corners @ mvp[:3, :3].T + mvp[:3, 3]  # (n, 8, 3) x, y, z of clip coords
        w = (corners @ mvp[3, :3] + mvp[3, 3])[..., None]  # (n, 8, 1)
        outside = np.concatenate([clip < -w, clip > w], axis=2).all(axis=1)  # (n, 6)
        return ~outside.any(axis=1)

    def render(self, c2w: np.ndarray) -> Frame:
        """Render the scene from a camera; c2w: (4, 4) camera-optical-frame to world."""
        self._check_scene()
        assert self._vao is not None
        c2w = np.asarray(c2w, np.float64)
        w2c = np.linalg.inv(c2w)
        mvp = self._proj @ w2c
        ctx = self._ctx
        self._fbo.use()
        self._fbo.clear(0.0, 0.0, 0.0, 0.0, depth=1.0)
        ctx.enable_only(moderngl.DEPTH_TEST)
        self._prog["u_mvp"].write(mvp.T.astype(np.float32).tobytes())  # GL is column-major
        self._prog["u_zrow"].value = tuple(float(x) for x in w2c[2])
        # Visible objects front to back (distance to the box) so early depth tests skip shading.
        visible = np.flatnonzero(self._in_frustum(mvp))
        eye = c2w[:3, 3]
        gap = np.maximum(self._lo[visible] - eye, 0) + np.maximum(eye - self._hi[visible], 0)
        self._draw(self._vao, visible[np.argsort((gap**2).sum(axis=1), kind="stable")])
        w, h = self.intr.width, self.intr.height
        rgb = np.frombuffer(self._fbo.read(components=3, alignment=1), np.uint8)
        zid = np.frombuffer(self._fbo.read(components=2, attachment=1, dtype="f4"), np.float32)
        rgb = rgb.reshape(h, w, 3).copy()  # GL row 0 is image row 0 (see projection_matrix)
        zid = zid.reshape(h, w, 2)
        depth = zid[:, :, 0].copy()
        if self.light.ambient_occlusion > 0:
            occ = ambient_occlusion(depth, self.intr, self.light.ao_radius_m)
            shade = (1.0 - self.light.ambient_occlusion * np.clip(occ, 0.0, 1.0)) ** (1 / 2.2)
            rgb = np.clip(rgb * shade[..., None] + 0.5, 0, 255).astype(np.uint8)  # sRGB
        return Frame(rgb, depth, zid[:, :, 1].astype(np.uint16))

    def render_topdown(self, geom: MapGeometry, z_max_m: float) -> tuple[np.ndarray, np.ndarray]:
        """Orthographic map from above of the ``top_down`` objects, cut away above ``z_max_m``.

        Cell (r, c) is sampled at its centre; the highest surface below z_max_m wins. Returns
        (instance (rows, cols) uint16, top height (rows, cols) float32 metres, -inf where empty).
        """
        self._check_scene()
        assert self._td_vao is not None
        tile = min(self._max_fb, self.topdown_tile)
        tw, th = min(geom.cols, tile), min(geom.rows, tile)
        if (tw, th) != self._td_size:
            if self._td_fbo is not None:
                self._td_fbo.release()
                for a in self._td_atts:
                    a.release()
            self._td_atts = (
                self._ctx.renderbuffer((tw, th), 2, dtype="f4"),
                self._ctx.depth_renderbuffer((tw, th)),
            )
            self._td_fbo = self._ctx.framebuffer([self._td_atts[0]], self._td_atts[1])
            self._td_size = (tw, th)
        assert self._td_fbo is not None
        inst = np.zeros((geom.rows, geom.cols), np.uint16)
        top = np.full((geom.rows, geom.cols), -np.inf, np.float32)
        z_lo = min(self._z_min, z_max_m) - 1.0
        z_scale = 2.0 / (z_lo - z_max_m)
        self._td_prog["u_z"].value = (z_scale, -1.0 - z_max_m * z_scale)
        self._ctx.enable_only(moderngl.DEPTH_TEST)
        for r0 in range(0, geom.rows, tile):
            for c0 in range(0, geom.cols, tile):
                nr, nc = min(tile, geom.rows - r0), min(tile, geom.cols - c0)
                x0 = geom.origin_x + c0 * geom.cell_m
                y0 = geom.origin_y + r0 * geom.cell_m
                sx, sy = 2.0 / (nc * geom.cell_m), 2.0 / (nr * geom.cell_m)
                self._td_prog["u_xy"].value = (sx, sy, -1.0 - x0 * sx, -1.0 - y0 * sy)
                self._td_fbo.use()
                self._td_fbo.viewport = (0, 0, nc, nr)
                self._td_fbo.clear(_EMPTY_Z, 0.0, 0.0, 0.0, depth=1.0, viewport=(0, 0, nc, nr))
                self._draw(self._td_vao, np.flatnonzero(self._top_down))
                raw = self._td_fbo.read(viewport=(0, 0, nc, nr), components=2, dtype="f4")
                zid = np.frombuffer(raw, np.float32).reshape(nr, nc, 2)  # GL row 0 = map row r0
                inst[r0 : r0 + nr, c0 : c0 + nc] = zid[:, :, 1].astype(np.uint16)
                z = zid[:, :, 0]
                top[r0 : r0 + nr, c0 : c0 + nc] = np.where(z <= _EMPTY_Z * 0.5, -np.inf, z)
        return inst, top

    # ------------------------------------------------------------------ lifetime
    def _check_scene(self) -> None:
        if self._closed:
            raise RenderError("renderer is closed")
        if self._vao is None:
            raise RenderError("call set_scene before rendering")

    def _release_scene(self) -> None:
        for res in reversed(self._scene):
            res.release()
        self._scene = []
        self._vao = self._td_vao = None

    def close(self) -> None:
        """Release every GL resource and the context; idempotent."""
        if self._closed:
            return
        self._release_scene()
        self._ctx.release()
        self._closed = True

    def __enter__(self) -> Renderer:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
