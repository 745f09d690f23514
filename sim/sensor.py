"""A rendered frame as a real RGB-D sensor would have recorded it.

Depth like a structured-light sensor (Kinect v1): a working range, noise growing as z^2,
disparity quantised in sub-pixel steps, holes along depth edges and in the projector's shadow,
missing returns on dark, far and grazing surfaces, and colour and depth slightly misregistered.
Colour like a real camera: auto exposure that lags and drifts, a white balance that is off,
vignetting, shot and read noise, motion blur from the camera's own motion between two poses,
JPEG compression.

Each effect has its own switch in ``SensorConfig``; all are off by default, and a config with
none on returns the frame unchanged and draws nothing. ``SensorConfig.preset("kinect")`` turns
all on with published Kinect v1 characteristics, not fitted to any recording: range 0.4-5 m and
sigma_z = 1.5e-3 z^2 m with 1/8 px disparity steps at a 7.5 cm baseline and 580 px focal length
(Khoshelham and Elberink, Sensors 2012; Smisek et al., ICCV workshops 2011), holes at
discontinuities and in the projector's shadow (the projector to the IR camera's right, so shadows
fall left of near objects), a colour-depth offset of about a pixel (Herrera et al., PAMI 2012).
The colour parameters are generic consumer-camera values (a mid-grey exposure target, corners
at 75 % light, 1.5 DN read noise, shot noise of a 2,500-electron full well, 1/60 s
exposure, JPEG quality 80), chosen, not measured.

Frames: rgb (H, W, 3) uint8 sRGB; depth_m (H, W) float32 metres, 0 = no reading; c2w (4, 4)
camera-optical-to-world (``storage/conventions.py``). Pixel sizes in the config are the
sensor's (640 px wide at ``focal_px``) and scale to the render's focal length.
"""

from __future__ import annotations

import enum
import functools
import math
from dataclasses import dataclass, replace

import cv2
import numpy as np

from storage.conventions import Intrinsics

__all__ = [
    "EFFECTS",
    "SensorConfig",
    "SensorPreset",
    "SensorState",
    "colour_frame",
    "depth_frame",
    "edge_holes",
    "missing_returns",
    "motion_flow",
    "shadow_holes",
]

# SensorConfig's switches: depth, then colour
EFFECTS = (
    "range_cut", "depth_noise", "disparity_steps", "edge_holes", "shadow_holes",
    "missing_returns", "misregistration", "exposure", "white_balance", "vignetting",
    "colour_noise", "motion_blur", "jpeg",
)  # fmt: skip


class SensorPreset(enum.Enum):
    NONE = "none"  # the renderer's frames as they are
    KINECT = "kinect"


@dataclass(frozen=True)
class SensorConfig:
    """Which sensor effects apply (the bools) and their parameters."""

    range_cut: bool = False
    min_range_m: float = 0.4
    max_range_m: float = 5.0
    depth_noise: bool = False
    noise_k_per_m: float = 1.5e-3  # sigma_z = k z^2, as disparity noise of k * focal * baseline
    disparity_steps: bool = False
    baseline_m: float = 0.075
    focal_px: float = 580.0  # the sensor's IR camera: sets the disparity step in metres
    subpixel: float = 0.125  # disparity step, sensor pixels
    edge_holes: bool = False
    edge_jump: float = 0.05  # relative depth step that is a discontinuity
    edge_hole_px: float = 3.0  # width of the holes on an edge's far side, sensor pixels
    shadow_holes: bool = False
    missing_returns: bool = False
    dark_luma: float = 0.04  # linear luma below which returns fail, all of them at black
    far_start_m: float = 4.0  # returns fail increasingly from here to half at max_range_m
    grazing_deg: float = 75.0  # incidence beyond which returns fail increasingly
    misregistration: bool = False
    misregistration_px: float = 1.0  # sd per axis of the tour's colour-depth offset
    exposure: bool = False
    exposure_target: float = 0.18  # linear mean luma auto exposure aims for
    exposure_rate: float = 0.3  # fraction of the error corrected per frame
    exposure_drift: float = 0.05  # sd of the log gain's drift per frame
    white_balance: bool = False
    white_balance_sd: float = 0.06  # sd of the tour's red and blue gains around 1
    vignetting: bool = False
    vignetting_corner: float = 0.75  # light at the image corners relative to the centre
    colour_noise: bool = False
    read_noise_dn: float = 1.5
    shot_noise_dn: float = 0.1  # variance per DN of signal (255 DN / 2,500 e- full well)
    motion_blur: bool = False
    exposure_s: float = 1 / 60
    frame_period_s: float = 0.1  # between consecutive poses (sim.world: 10 frames/s)
    jpeg: bool = False
    jpeg_quality: int = 80

    def __post_init__(self) -> None:
        if not 0 < self.min_range_m < self.max_range_m:
            raise ValueError(
                f"need 0 < min_range_m < max_range_m, got {self.min_range_m}, {self.max_range_m}"
            )
        if not 0 < self.exposure_s <= self.frame_period_s:
            raise ValueError(
                f"need 0 < exposure_s <= frame_period_s, got {self.exposure_s}, "
                f"{self.frame_period_s}"
            )
        if not 0 <= self.jpeg_quality <= 100:
            raise ValueError(f"jpeg_quality must be in 0..100, got {self.jpeg_quality}")
        if not 0 < self.vignetting_corner <= 1:
            raise ValueError(f"vignetting_corner must be in (0, 1], got {self.vignetting_corner}")

    @property
    def enabled(self) -> tuple[str, ...]:
        """The names of the effects switched on."""
        return tuple(e for e in EFFECTS if getattr(self, e))

    @classmethod
    def preset(cls, preset: SensorPreset | str) -> SensorConfig:
        """NONE: no effect. KINECT: every effect with the defaults (a Kinect v1)."""
        if SensorPreset(preset) is SensorPreset.KINECT:
            return replace(cls(), **dict.fromkeys(EFFECTS, True))
        return cls()


# ---------------------------------------------------------------------------------- depth
_TO_LINEAR = ((np.arange(256, dtype=np.float64) / 255.0) ** 2.2).astype(np.float32)
_TO_SRGB = np.rint((np.arange(65536) / 65535.0) ** (1 / 2.2) * 255.0).astype(np.uint8)


def _lin(rgb: np.ndarray) -> np.ndarray:
    """(H, W, 3) float32 linear light of sRGB uint8 (the renderer's 2.2 gamma)."""
    return _TO_LINEAR[rgb]


def _srgb(lin: np.ndarray) -> np.ndarray:
    """(H, W, 3) uint8 sRGB of linear light, clipped to [0, 1]."""
    return _TO_SRGB[(np.clip(lin, 0.0, 1.0) * 65535.0 + 0.5).astype(np.uint16)]


@functools.lru_cache(maxsize=8)
def _rays(intr: Intrinsics) -> np.ndarray:
    """(H, W, 3) float32 optical-frame rays (x/z, y/z, 1) of every pixel."""
    vs, us = np.mgrid[0 : intr.height, 0 : intr.width].astype(np.float32)
    ray = np.stack([(us - intr.cx) / intr.fx, (vs - intr.cy) / intr.fy, np.ones_like(us)], -1)
    ray.flags.writeable = False
    return ray


def _blobs(shape: tuple[int, int], rng: np.random.Generator, cell_px: int) -> np.ndarray:
    """(H, W) float32 uniform in [0, 1], correlated over about ``cell_px`` pixels."""
    h, w = shape
    low = rng.standard_normal((h // cell_px + 2, w // cell_px + 2), dtype=np.float32)
    up = cv2.resize(low, (w, h), interpolation=cv2.INTER_CUBIC)
    fine = rng.standard_normal(shape, dtype=np.float32)
    z = 0.95 * up / max(float(up.std()), 1e-6) + 0.3 * fine  # about unit variance
    return 1.0 / (1.0 + np.exp(-1.702 * z))  # the normal CDF to within 0.01


def edge_holes(
    depth_m: np.ndarray, cfg: SensorConfig, scale: float, rng: np.random.Generator
) -> np.ndarray:
    """(H, W) bool: pixels lost on the far side of depth discontinuities, a ragged band 0 to 1.5
    ``edge_hole_px`` wide (sensor pixels, times ``scale`` = render focal / sensor focal)."""
    d = depth_m
    valid = d > 0
    far = np.zeros(d.shape, bool)
    for axis in (0, 1):
        a, b = (d[1:], d[:-1]) if axis == 0 else (d[:, 1:], d[:, :-1])
        both = (a > 0) & (b > 0)
        jump = both & (np.abs(a - b) > cfg.edge_jump * np.minimum(a, b))
        if axis == 0:
            far[1:] |= jump & (a > b)
            far[:-1] |= jump & (b > a)
        else:
            far[:, 1:] |= jump & (a > b)
            far[:, :-1] |= jump & (b > a)
    if not far.any():
        return far
    width = max(1.0, cfg.edge_hole_px * scale)
    dist = cv2.distanceTransform((~far).astype(np.uint8), cv2.DIST_L2, 3)
    k = 2 * int(math.ceil(width)) + 1
    near = cv2.erode(np.where(valid, d, 1e6).astype(np.float32), np.ones((k, k), np.uint8))
    reach = width * 1.5 * _blobs(d.shape, rng, 4)  # ragged: 0 to 1.5 widths, some kept
    return valid & (dist + 1.0 <= reach) & (d > near * (1 + cfg.edge_jump))  # 1: the jump


def shadow_holes(depth_m: np.ndarray, fx: float, baseline_m: float) -> np.ndarray:
    """(H, W) bool: surfaces the projector, ``baseline_m`` to the camera's right (+x), cannot
    light because a nearer surface to their right blocks it; ``fx`` the image's focal, px.

    The projector sees pixel u at u - fx b / z; a pixel is shadowed when some pixel right of it
    lands at or left of that (so it is nearer and in the way)."""
    h, w = depth_m.shape
    u = np.arange(w, dtype=np.float64)[None, :]
    up = np.where(depth_m > 0, u - fx * baseline_m / np.maximum(depth_m, 1e-6), np.inf)
    right_min = np.minimum.accumulate(up[:, ::-1], axis=1)[:, ::-1]  # min over u' >= u
    right_min = np.concatenate([right_min[:, 1:], np.full((h, 1), np.inf)], axis=1)  # u' > u
    return (depth_m > 0) & (up > right_min + 1e-3)


def missing_returns(
    depth_m: np.ndarray,
    rgb: np.ndarray,
    intr: Intrinsics,
    cfg: SensorConfig,
    rng: np.random.Generator,
) -> np.ndarray:
    """(H, W) bool: returns lost on dark surfaces (the rendered colour's linear luma below
    ``dark_luma``), far ones (from ``far_start_m``) and at grazing incidence, in blobs."""
    d = depth_m.astype(np.float32)
    lin = _lin(rgb)
    luma = 0.2126 * lin[..., 0] + 0.7152 * lin[..., 1] + 0.0722 * lin[..., 2]
    p_dark = np.clip(1.0 - luma / cfg.dark_luma, 0.0, 1.0)
    p_far = 0.5 * np.clip((d - cfg.far_start_m) / (cfg.max_range_m - cfg.far_start_m), 0, None)
    ray = _rays(intr)
    pts = ray * d[..., None]  # (H, W, 3) optical frame
    du, dv = np.gradient(pts, axis=1), np.gradient(pts, axis=0)  # (H, W, 3) each
    n = np.cross(du, dv)
    cos = np.abs((n * ray).sum(-1)) / (
        np.linalg.norm(n, axis=-1) * np.linalg.norm(ray, axis=-1) + 1e-12
    )
    # across a depth edge the gradient is no surface's: no grazing there (edge_holes' part)
    step = np.maximum(np.abs(du[..., 2]), np.abs(dv[..., 2]))
    cos[step > cfg.edge_jump * np.maximum(d, 1e-6)] = 1.0
    c0 = math.cos(math.radians(cfg.grazing_deg))
    p_graze = np.clip((c0 - cos) / c0, 0.0, 1.0)
    p = 1.0 - (1.0 - p_dark) * (1.0 - np.clip(p_far, 0, 1)) * (1.0 - p_graze)
    cell = max(2, round(12 * intr.fx / cfg.focal_px))  # blobs of about 12 sensor pixels
    return (d > 0) & (_blobs(d.shape, rng, cell) < p)


def depth_frame(
    depth_m: np.ndarray,
    rgb: np.ndarray,
    intr: Intrinsics,
    cfg: SensorConfig,
    rng: np.random.Generator,
    offset_px: tuple[float, float] = (0.0, 0.0),
) -> np.ndarray:
    """(H, W) float32 depth as the sensor measures it; ``offset_px`` the colour-depth offset
    (render pixels) applied when ``misregistration`` is on. Holes come from the true depth."""
    d = depth_m.astype(np.float32)
    valid = d > 0
    out = d.copy()
    if cfg.depth_noise or cfg.disparity_steps:
        fb = cfg.focal_px * cfg.baseline_m
        disp = fb / np.maximum(d, 1e-6)  # sensor pixels
        if cfg.depth_noise:
            disp = disp + np.float32(cfg.noise_k_per_m * fb) * rng.standard_normal(
                d.shape, dtype=np.float32
            )
        if cfg.disparity_steps:
            disp = np.round(disp / cfg.subpixel) * cfg.subpixel
        out = np.where(valid & (disp > 0), fb / np.maximum(disp, 1e-9), 0).astype(np.float32)
    if cfg.range_cut:
        out[(out < cfg.min_range_m) | (out > cfg.max_range_m)] = 0
    lost = np.zeros(d.shape, bool)
    if cfg.edge_holes:
        lost |= edge_holes(d, cfg, intr.fx / cfg.focal_px, rng)
    if cfg.shadow_holes:
        lost |= shadow_holes(d, intr.fx, cfg.baseline_m)
    if cfg.missing_returns:
        lost |= missing_returns(d, rgb, intr, cfg, rng)
    out[lost] = 0
    if cfg.misregistration and any(offset_px):
        m = np.float32([[1, 0, offset_px[0]], [0, 1, offset_px[1]]])
        out = cv2.warpAffine(
            out,
            m,
            (d.shape[1], d.shape[0]),
            flags=cv2.INTER_NEAREST,
            borderMode=cv2.BORDER_CONSTANT,
            borderValue=0,
        )
    return out


# ---------------------------------------------------------------------------------- colour
def motion_flow(
    depth_m: np.ndarray, intr: Intrinsics, c2w: np.ndarray, prev_c2w: np.ndarray
) -> np.ndarray:
    """(H, W, 2) float32 pixel offset (du, dv) from each pixel to where its surface was in the
    previous camera ``prev_c2w``; pixels without depth are taken at 10 m."""
    h, w = depth_m.shape
    z = np.where(depth_m > 0, depth_m, 10.0).astype(np.float64)
    vs, us = np.mgrid[0:h, 0:w].astype(np.float64)
    cam = np.stack([(us - intr.cx) / intr.fx * z, (vs - intr.cy) / intr.fy * z, z], -1)
    rel = np.linalg.inv(prev_c2w) @ c2w  # current optical frame -> previous
    p = cam @ rel[:3, :3].T + rel[:3, 3]  # (H, W, 3)
    pz = np.maximum(p[..., 2], 1e-3)
    du = intr.fx * p[..., 0] / pz + intr.cx - us
    dv = intr.fy * p[..., 1] / pz + intr.cy - vs
    return np.stack([du, dv], -1).astype(np.float32)


def _motion_blur(lin: np.ndarray, flow: np.ndarray) -> np.ndarray:
    """Average of the image along each pixel's flow (linear light)."""
    n = int(np.clip(math.ceil(float(np.abs(flow).max()) / 1.5), 1, 7)) + 1  # a sample per 1.5 px
    h, w = flow.shape[:2]
    vs, us = np.mgrid[0:h, 0:w].astype(np.float32)
    acc = np.zeros_like(lin)
    for t in np.linspace(0.0, 1.0, n, dtype=np.float32):
        acc += cv2.remap(
            lin,
            us + t * flow[..., 0],
            vs + t * flow[..., 1],
            cv2.INTER_LINEAR,
            borderMode=cv2.BORDER_REFLECT,
        )
    return acc / n


@functools.lru_cache(maxsize=8)
def _vignette(shape: tuple[int, int], corner: float) -> np.ndarray:
    """(H, W, 1) float32 relative light, 1 at the centre, ``corner`` at the corners."""
    h, w = shape
    vs, us = np.mgrid[0:h, 0:w].astype(np.float32)
    r2 = ((us - (w - 1) / 2) ** 2 + (vs - (h - 1) / 2) ** 2) / (
        ((w - 1) / 2) ** 2 + ((h - 1) / 2) ** 2
    )
    out = (1.0 - (1.0 - corner) * r2)[..., None]
    out.flags.writeable = False
    return out


def colour_frame(
    rgb: np.ndarray,
    cfg: SensorConfig,
    rng: np.random.Generator,
    *,
    gain: float = 1.0,
    wb: tuple[float, float, float] = (1.0, 1.0, 1.0),
    flow: np.ndarray | None = None,
) -> np.ndarray:
    """(H, W, 3) uint8 colour as the camera records it: blur along ``flow`` (already scaled to
    the exposure), vignetting, white balance ``wb`` and exposure ``gain`` in linear light, shot
    and read noise, then sRGB and JPEG, each when its switch is on."""
    if not any(
        getattr(cfg, e)
        for e in ("exposure", "white_balance", "vignetting", "colour_noise", "motion_blur")
    ):
        out = rgb
    else:
        lin = _lin(rgb)
        if cfg.motion_blur and flow is not None:
            lin = _motion_blur(lin, flow)
        if cfg.vignetting:
            lin = lin * _vignette(rgb.shape[:2], cfg.vignetting_corner)
        if cfg.white_balance:
            lin = lin * np.asarray(wb, np.float32)
        if cfg.exposure:
            lin = lin * np.float32(gain)
        if cfg.colour_noise:
            dn = lin * 255.0
            var = cfg.shot_noise_dn * max(gain, 1.0) * np.maximum(dn, 0) + cfg.read_noise_dn**2
            lin = (dn + rng.standard_normal(dn.shape, dtype=np.float32) * np.sqrt(var)) / 255.0
        out = _srgb(lin)
    if cfg.jpeg:
        _, buf = cv2.imencode(".jpg", out[:, :, ::-1], [cv2.IMWRITE_JPEG_QUALITY, cfg.jpeg_quality])
        out = cv2.imdecode(buf, cv2.IMREAD_COLOR)[:, :, ::-1]
    return np.ascontiguousarray(out)


class SensorState:
    """The sensor of one tour: what drifts over it (exposure gain, white balance) and what is
    fixed for it (the colour-depth offset), drawn from ``rng``; frames in tour order."""

    def __init__(self, cfg: SensorConfig, intr: Intrinsics, rng: np.random.Generator) -> None:
        self.cfg, self.intr, self.rng = cfg, intr, rng
        self.log_gain = 0.0
        self._started = False
        self.wb = (1.0, 1.0, 1.0)
        self.offset_px = (0.0, 0.0)
        if cfg.white_balance:
            r, b = rng.normal(1.0, cfg.white_balance_sd, 2)
            self.wb = (float(max(r, 0.5)), 1.0, float(max(b, 0.5)))
        if cfg.misregistration:
            dx, dy = rng.normal(0.0, cfg.misregistration_px, 2) * intr.fx / cfg.focal_px
            self.offset_px = (float(dx), float(dy))

    def _expose(self, rgb: np.ndarray) -> float:
        """The gain of this frame: auto exposure toward the target, lagging, with drift."""
        cfg = self.cfg
        lin = _lin(rgb[::4, ::4])
        meter = float((0.2126 * lin[..., 0] + 0.7152 * lin[..., 1] + 0.0722 * lin[..., 2]).mean())
        want = math.log(cfg.exposure_target / max(meter, 1e-4))
        if not self._started:
            self.log_gain, self._started = want, True
        else:
            self.log_gain += cfg.exposure_rate * (want - self.log_gain)
        self.log_gain += float(self.rng.normal(0.0, cfg.exposure_drift))
        self.log_gain = float(np.clip(self.log_gain, math.log(0.25), math.log(8.0)))
        return math.exp(self.log_gain)

    def apply(
        self,
        rgb: np.ndarray,
        depth_m: np.ndarray,
        c2w: np.ndarray | None = None,
        prev_c2w: np.ndarray | None = None,
    ) -> tuple[np.ndarray, np.ndarray]:
        """(rgb uint8, depth_m float32) of a rendered frame at ``c2w``, the previous frame's
        pose ``prev_c2w`` giving the motion blur; with no effect on, the inputs unchanged."""
        cfg = self.cfg
        if not cfg.enabled:
            return rgb, depth_m
        depth = depth_frame(depth_m, rgb, self.intr, cfg, self.rng, self.offset_px)
        gain = self._expose(rgb) if cfg.exposure else 1.0
        flow = None
        if cfg.motion_blur and c2w is not None and prev_c2w is not None:
            flow = motion_flow(depth_m, self.intr, c2w, prev_c2w)
            flow *= cfg.exposure_s / cfg.frame_period_s
        colour = colour_frame(rgb, cfg, self.rng, gain=gain, wb=self.wb, flow=flow)
        return colour, depth
