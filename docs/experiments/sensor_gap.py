"""Where real Kinect frames differ from our rendered ones (issue 36, section 3): depth validity,
holes at depth edges, missing returns by range, depth noise against distance, depth range,
colour statistics and the camera's height, pitch and roll, side by side.

    python3 docs/experiments/sensor_gap.py [--sensor kinect] [--motion handheld] [--json OUT]

Real: the two TUM RGB-D sequences in ``../shared/real/`` (CC BY 4.0, Sturm et al. 2012), every
4th frame of ``tum_fr1_rpy_every3`` and all 58 keyframes of ``fr3_cabinet``, read as recorded
(640x480, depth PNG in 1/5000 m, 0 = no reading). Ours: 2 test houses, 30 poses spread over each
tour, rendered at the Kinect's geometry (640x480, fx = 525 px) and stored as a tour file stores
them (colour JPEG at quality 90, depth in millimetres). With ``--sensor kinect`` a third column:
the same frames through ``sim.sensor`` (its parameters are published Kinect characteristics,
never fitted to these recordings, which are only measured here).

Measures, per source: valid depth fraction; hole rate within 3 px of a depth jump (> 10 cm and
> 10 %) against elsewhere; hole rate by range (range estimated from the valid depth around a
pixel); depth noise as the RMS residual of 8x8 px patches to a plane fitted in inverse depth
(a plane is linear in 1/z), by range, and as k in sigma = k z^2; depth percentiles; mean luma and
its spread over the tour; HSV saturation; noise in flat regions (Immerkaer's estimator where the
gradient is in the frame's lowest fifth); sharpness (variance of the Laplacian); vignetting
(corner / centre luma over the tour); JPEG blockiness (mean |step| across 8 px block borders over
the mean elsewhere, 1 = none); colour-depth registration (distance from depth jumps to the
nearest Canny colour edge); the camera's height above the floor (lowest dense 2 cm layer of the
lifted depth), pitch (down) and roll.
"""

from __future__ import annotations

import argparse
import itertools
import json
import math
from pathlib import Path

import cv2
import numpy as np

REAL = Path(__file__).resolve().parents[3] / "shared" / "real"
OUT = Path(__file__).with_suffix(".json")
RANGE_BINS = (0.0, 0.5, 1.0, 2.0, 3.0, 4.0, 5.0, 8.0)
NOISE_BINS = (0.5, 1.0, 1.5, 2.0, 3.0, 4.0, 5.0)
PATCH = 8


def _read_list(path: Path) -> list[tuple[float, str]]:
    rows = [ln.split() for ln in path.read_text().splitlines() if ln and not ln.startswith("#")]
    return [(float(r[0]), r[1]) for r in rows]


def _pose(row: np.ndarray) -> np.ndarray:
    tx, ty, tz, qx, qy, qz, qw = row
    x, y, z, w = qx, qy, qz, qw
    rot = np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
            [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
            [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
        ]
    )
    c2w = np.eye(4)
    c2w[:3, :3], c2w[:3, 3] = rot, (tx, ty, tz)
    return c2w


def real_frames(name: str, every: int):
    """(rgb (480, 640, 3) uint8, depth_m float32, (fx, fy, cx, cy), c2w) of a TUM sequence."""
    root = REAL / name
    intr = {"tum_fr1_rpy_every3": (517.3, 516.5, 318.6, 255.3)}.get(
        name, (535.4, 539.2, 320.1, 247.6)
    )
    rgbs, depths = _read_list(root / "rgb.txt"), _read_list(root / "depth.txt")
    gt = np.loadtxt(root / "groundtruth.txt")
    d_t = np.array([t for t, _ in depths])
    for t, f in rgbs[::every]:
        bgr = cv2.imread(str(root / f), cv2.IMREAD_COLOR)
        dfile = depths[int(np.argmin(np.abs(d_t - t)))][1]
        raw = cv2.imread(str(root / dfile), cv2.IMREAD_UNCHANGED)
        c2w = _pose(gt[int(np.argmin(np.abs(gt[:, 0] - t))), 1:])
        yield bgr[:, :, ::-1].copy(), raw.astype(np.float32) / 5000.0, intr, c2w


def sim_frames(seeds: list[int], n: int, sensor: str | None, motion: str | None):
    """Our frames at the Kinect's geometry as a tour file stores them, optionally sensed."""
    import dataclasses

    from sim.render import Renderer
    from sim.world import WorldConfig, generate_world

    cfg = WorldConfig(width=640, height=480, hfov_deg=math.degrees(2 * math.atan(320 / 525)))
    if motion:
        from sim.tour import CameraConfig

        cfg = dataclasses.replace(
            cfg, tour=dataclasses.replace(cfg.tour, camera=CameraConfig.preset(motion))
        )
    intr = cfg.intrinsics
    for seed in seeds:
        world = generate_world(seed, "test", cfg)
        steps = np.linspace(1, len(world.c2w) - 1, n).astype(int)
        state = None
        if sensor:
            from sim.sensor import SensorConfig, SensorState

            state = SensorState(SensorConfig.preset(sensor), intr, np.random.default_rng(seed))
        with Renderer(intr) as r:
            r.set_scene(world.objects, world.lighting)
            for i in steps:
                f = r.render(world.c2w[i])
                rgb, depth = f.rgb, f.depth_m
                if state is not None:
                    rgb, depth = state.apply(rgb, depth, world.c2w[i], world.c2w[i - 1])
                _, buf = cv2.imencode(".jpg", rgb[:, :, ::-1], [cv2.IMWRITE_JPEG_QUALITY, 90])
                rgb = cv2.imdecode(buf, cv2.IMREAD_COLOR)[:, :, ::-1].copy()
                depth = np.round(depth * 1000.0) / 1000.0
                yield (
                    rgb,
                    depth.astype(np.float32),
                    (intr.fx, intr.fy, intr.cx, intr.cy),
                    world.c2w[i],
                )


class Stats:
    """Sums over the frames of one source."""

    def __init__(self) -> None:
        self.n = 0
        self.acc: dict[str, list] = {}

    def add(self, key: str, value) -> None:
        self.acc.setdefault(key, []).append(value)

    def frame(self, rgb: np.ndarray, depth: np.ndarray, intr: tuple, c2w: np.ndarray) -> None:
        self.n += 1
        self._depth(depth, intr, c2w)
        self._colour(rgb, depth)

    def _depth(self, d: np.ndarray, intr: tuple, c2w: np.ndarray) -> None:
        valid = d > 0
        self.add("valid", valid.mean())
        dmax = cv2.dilate(np.where(valid, d, 0).astype(np.float32), np.ones((7, 7), np.uint8))
        dmin = cv2.erode(np.where(valid, d, 1e6).astype(np.float32), np.ones((7, 7), np.uint8))
        near = dmax > 0
        edge = near & (dmax - dmin > np.maximum(0.1, 0.1 * dmin))
        self.add("edge_px", int(edge.sum()))
        self.add("edge_holes", int((edge & ~valid).sum()))
        self.add("flat_px", int((near & ~edge).sum()))
        self.add("flat_holes", int((near & ~edge & ~valid).sum()))
        # hole rate by range: the range of a pixel from the valid depth in a 31 px window
        cnt = cv2.boxFilter(valid.astype(np.float32), -1, (31, 31), normalize=False)
        tot = cv2.boxFilter(np.where(valid, d, 0).astype(np.float32), -1, (31, 31), normalize=False)
        est = np.where(cnt > 30, tot / np.maximum(cnt, 1), 0)
        b = np.digitize(est, RANGE_BINS) - 1
        for k in range(len(RANGE_BINS) - 1):
            m = (b == k) & (est > 0)
            self.add(f"range_px_{k}", int(m.sum()))
            self.add(f"range_holes_{k}", int((m & ~valid).sum()))
        # noise: 8x8 patches, plane in 1/z, residual in z
        h, w = d.shape
        hh, ww = h // PATCH * PATCH, w // PATCH * PATCH
        blocks = d[:hh, :ww].reshape(hh // PATCH, PATCH, ww // PATCH, PATCH).swapaxes(1, 2)
        blocks = blocks.reshape(-1, PATCH * PATCH)  # (n_patches, 64)
        full = blocks[(blocks > 0).all(axis=1)].astype(np.float64)
        if len(full):
            vv, uu = np.mgrid[0:PATCH, 0:PATCH]
            a = np.stack([np.ones(PATCH * PATCH), uu.ravel(), vv.ravel()], axis=1)
            hat = a @ np.linalg.pinv(a)  # (64, 64) projection onto planes in (u, v)
            inv = 1.0 / full
            fit = 1.0 / np.maximum(inv @ hat.T, 1e-6)
            rms = np.sqrt(((full - fit) ** 2).mean(axis=1))
            zm = full.mean(axis=1)
            keep = rms < 0.03 * zm  # not across an edge
            self.add("noise_z", zm[keep])
            self.add("noise_rms", rms[keep])
        self.add("depth_sample", d[valid][:: max(1, int(valid.sum()) // 4000)])
        # camera
        rot, t = c2w[:3, :3], c2w[:3, 3]
        right, down, fwd = rot[:, 0], rot[:, 1], rot[:, 2]
        self.add("pitch", math.degrees(math.asin(float(np.clip(-fwd[2], -1, 1)))))
        self.add("roll", math.degrees(math.atan2(-right[2], -down[2])))
        fx, fy, cx, cy = intr
        vs, us = np.nonzero(valid[::4, ::4])
        z = d[::4, ::4][vs, us]
        cam = np.stack([(us * 4 - cx) / fx * z, (vs * 4 - cy) / fy * z, z], axis=1)
        self.add("cam_z", float(t[2]))
        self.add("world_z", (cam @ rot.T + t)[:, 2])

    def _colour(self, rgb: np.ndarray, depth: np.ndarray) -> None:
        f = rgb.astype(np.float32)
        y = 0.299 * f[:, :, 0] + 0.587 * f[:, :, 1] + 0.114 * f[:, :, 2]
        self.add("luma", float(y.mean()))
        hsv = cv2.cvtColor(rgb, cv2.COLOR_RGB2HSV)
        self.add("sat", float(hsv[:, :, 1].mean() / 255.0))
        h, w = y.shape
        gx, gy = cv2.Sobel(y, cv2.CV_32F, 1, 0), cv2.Sobel(y, cv2.CV_32F, 0, 1)
        grad = cv2.GaussianBlur(np.hypot(gx, gy), (5, 5), 0)
        flat = grad <= np.percentile(grad, 20)
        kern = np.array([[1, -2, 1], [-2, 4, -2], [1, -2, 1]], np.float32)
        resp = np.abs(cv2.filter2D(y, -1, kern))
        self.add("noise", float(math.sqrt(math.pi / 2) * resp[flat].mean() / 6.0))
        self.add("lap_var", float(cv2.Laplacian(y, cv2.CV_32F).var()))
        cy, cx, sy, sx = h // 2, w // 2, h // 8, w // 8
        centre = y[cy - sy : cy + sy, cx - sx : cx + sx].mean()
        corners = np.mean(
            [y[:sy, :sx].mean(), y[:sy, -sx:].mean(), y[-sy:, :sx].mean(), y[-sy:, -sx:].mean()]
        )
        self.add("centre", float(centre))
        self.add("corners", float(corners))
        dh = np.abs(np.diff(y, axis=1))
        dv = np.abs(np.diff(y, axis=0))
        on_h = np.zeros(dh.shape[1], bool)
        on_h[7::8] = True
        on_v = np.zeros(dv.shape[0], bool)
        on_v[7::8] = True
        self.add(
            "block",
            float(
                (dh[:, on_h].mean() + dv[on_v].mean()) / (dh[:, ~on_h].mean() + dv[~on_v].mean())
            ),
        )
        # registration: depth jumps to the nearest colour edge
        valid = depth > 0
        jump = np.zeros_like(valid)
        ddx = np.abs(np.diff(depth, axis=1))
        ddy = np.abs(np.diff(depth, axis=0))
        jx = (ddx > np.maximum(0.1, 0.1 * depth[:, 1:])) & valid[:, 1:] & valid[:, :-1]
        jy = (ddy > np.maximum(0.1, 0.1 * depth[1:])) & valid[1:] & valid[:-1]
        jump[:, 1:] |= jx
        jump[1:] |= jy
        edges = cv2.Canny(rgb, 50, 150) > 0
        dist = cv2.distanceTransform((~edges).astype(np.uint8), cv2.DIST_L2, 3)
        if jump.any():
            self.add("reg_dist", dist[jump])

    def summary(self) -> dict:
        a = self.acc
        s: dict = {"frames": self.n}
        s["depth_valid_fraction"] = round(float(np.mean(a["valid"])), 3)
        s["holes_at_depth_edges"] = round(sum(a["edge_holes"]) / max(1, sum(a["edge_px"])), 3)
        s["holes_elsewhere"] = round(sum(a["flat_holes"]) / max(1, sum(a["flat_px"])), 3)
        s["holes_by_range"] = {}
        for k in range(len(RANGE_BINS) - 1):
            px = sum(a[f"range_px_{k}"])
            if px > 1000:
                key = f"{RANGE_BINS[k]:g}-{RANGE_BINS[k + 1]:g}m"
                s["holes_by_range"][key] = round(sum(a[f"range_holes_{k}"]) / px, 3)
        if "noise_z" in a:
            z, rms = np.concatenate(a["noise_z"]), np.concatenate(a["noise_rms"])
            s["noise_rms_mm_by_range"] = {}
            for lo, hi in itertools.pairwise(NOISE_BINS):
                m = (z >= lo) & (z < hi)
                if m.sum() >= 20:
                    s["noise_rms_mm_by_range"][f"{lo:g}-{hi:g}m"] = round(
                        float(np.median(rms[m])) * 1e3, 2
                    )
            m = z >= 1.0
            s["noise_k_per_m"] = round(float(np.median(rms[m] / z[m] ** 2)), 5) if m.any() else None
        ds = np.concatenate(a["depth_sample"])
        s["depth_m_p1_p50_p99"] = [round(float(np.percentile(ds, q)), 2) for q in (1, 50, 99)]
        luma = np.array(a["luma"])
        s["luma_mean"] = round(float(luma.mean()), 1)
        s["luma_std_over_tour"] = round(float(luma.std()), 1)
        s["saturation"] = round(float(np.mean(a["sat"])), 3)
        s["flat_noise_dn"] = round(float(np.median(a["noise"])), 2)
        s["laplacian_var"] = round(float(np.median(a["lap_var"])), 1)
        s["vignetting_corner_over_centre"] = round(
            float(np.sum(a["corners"]) / np.sum(a["centre"])), 3
        )
        s["jpeg_blockiness"] = round(float(np.median(a["block"])), 3)
        if "reg_dist" in a:
            rd = np.concatenate(a["reg_dist"])
            s["depth_edge_to_colour_edge_px_median"] = round(float(np.median(rd)), 2)
            s["depth_edges_within_1px_of_colour_edge"] = round(float((rd <= 1.0).mean()), 3)
        wz = np.concatenate(a["world_z"])
        hist, edges = np.histogram(wz, bins=np.arange(wz.min(), wz.max() + 0.04, 0.02))
        dense = np.flatnonzero(hist >= 0.02 * len(wz))
        floor = float(edges[dense[0]] + 0.01) if len(dense) else float("nan")
        h = np.array(a["cam_z"]) - floor
        s["floor_z_m"] = round(floor, 3)
        s["camera_height_m_p5_p50_p95"] = [
            round(float(np.percentile(h, q)), 2) for q in (5, 50, 95)
        ]
        for key in ("pitch", "roll"):
            v = np.array(a[key])
            s[f"{key}_deg_p5_p50_p95"] = [round(float(np.percentile(v, q)), 1) for q in (5, 50, 95)]
        return s


def _fmt(v) -> str:
    if isinstance(v, dict):
        return " ".join(f"{k}:{x}" for k, x in v.items())
    if isinstance(v, list):
        return "/".join(str(x) for x in v)
    return str(v)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument(
        "--sensor", choices=["kinect"], help="add a column: our frames through the sensor"
    )
    ap.add_argument(
        "--motion", choices=["handheld", "robot"], help="the sensor column's camera motion"
    )
    ap.add_argument("--seeds", type=int, nargs="+", default=[1001, 1002])
    ap.add_argument("--frames", type=int, default=30, help="per house")
    ap.add_argument("--json", type=Path, default=OUT)
    args = ap.parse_args()
    sources = {
        "fr1_rpy": real_frames("tum_fr1_rpy_every3", 4),
        "fr3_cabinet": real_frames("fr3_cabinet", 1),
        "ours": sim_frames(args.seeds, args.frames, None, None),
    }
    if args.sensor:
        name = f"ours+{args.sensor}" + (f"+{args.motion}" if args.motion else "")
        sources[name] = sim_frames(args.seeds, args.frames, args.sensor, args.motion)
    table = {}
    for name, frames in sources.items():
        st = Stats()
        for rgb, depth, intr, c2w in frames:
            st.frame(rgb, depth, intr, c2w)
        table[name] = st.summary()
    keys = list(next(iter(table.values())).keys())
    width = max(len(k) for k in keys)
    print(f"{'':{width}}  " + " | ".join(table))
    for k in keys:
        print(f"{k:{width}}  " + " | ".join(_fmt(t.get(k)) for t in table.values()))
    args.json.write_text(json.dumps(table, indent=1) + "\n")


if __name__ == "__main__":
    main()
