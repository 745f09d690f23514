"""``emqa import``: real recordings (TUM RGB-D folders, other tools' MCAP) as tours."""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from service.cli._progress import Progress

__all__ = ["add_parser", "run"]


def add_parser(sub: argparse._SubParsersAction) -> argparse.ArgumentParser:
    """Add ``import`` to the ``emqa`` sub-commands ``sub``."""
    group = sub.add_parser("import", help="real recordings to tours")
    group.set_defaults(func=run)
    imp = group.add_subparsers(dest="importer", required=True)
    tum = imp.add_parser("tum", help="a TUM RGB-D sequence folder (the paper's preprocessing)")
    tum.add_argument("dir", help="the folder with rgb.txt, depth.txt, groundtruth.txt")
    tum.add_argument("--out", required=True, help="output .mcap")
    tum.add_argument("--camera", default="fr1", help="fr1 | fr2 | fr3 | FX,FY,CX,CY")
    tum.add_argument("--every", type=int, default=10, help="keep every n-th frame")
    tum.add_argument(
        "--blur-threshold",
        type=float,
        default=100.0,
        help="drop frames whose variance of the Laplacian is below this",
    )
    tum.add_argument("--max-dt", type=float, default=0.02, help="colour-depth association, s")
    tum.add_argument("--erode-px", type=int, default=20, help="erode valid depth by this disc")
    tum.add_argument(
        "--up",
        choices=("z", "y", "-y", "auto"),
        default="z",
        help="the world's up axis (auto: the floor in the depth, chosen and checked by "
        "accelerometer.txt and the cameras; exit 2 naming the candidates when unsure)",
    )
    mc = imp.add_parser("mcap", help="another tool's MCAP (Foxglove schemas, ROS 2) as a tour, "
                        "read and checked as the ingest does")  # fmt: skip
    mc.add_argument("file", help="the recording (.mcap)")
    mc.add_argument("--out", required=True, help="output .mcap (png colour, 32FC1 depth)")
    for opt in ("color-topic", "depth-topic", "calibration-topic", "pose-topic", "camera-frame"):
        mc.add_argument(f"--{opt}", default=None, help="as the ingest's query parameter")
    mc.add_argument("--up", choices=("z", "y", "-y", "auto"), default="z",
                    help="the world's up axis (auto: the floor in the depth, checked by the "
                    "cameras; exit 2 naming the candidates when unsure)")  # fmt: skip
    mc.add_argument("--max-dt", type=float, default=0.02, help="colour-depth association, s")
    mc.add_argument(
        "--max-pose-gap",
        type=float,
        default=0.1,
        help="interpolate poses between neighbours this far apart at most, s",
    )
    return group


def run(args: argparse.Namespace) -> int:
    return {"tum": _tum, "mcap": _mcap}[args.importer](args)


def _tum(args: argparse.Namespace) -> int:
    from dataclasses import asdict

    from storage.tum import TumOptions, import_tum, parse_camera

    opts = TumOptions(camera=parse_camera(args.camera), every=args.every,
                      blur_threshold=args.blur_threshold, max_dt=args.max_dt,
                      erode_px=args.erode_px, up=args.up)  # fmt: skip
    out = Path(args.out)
    tmp = out.with_name(f".{out.name}.tmp")
    try:
        summary = import_tum(args.dir, tmp, opts, Progress(f"tum {Path(args.dir).name}"))
        if not summary.kept:
            sys.stderr.write(f"emqa: error: {summary.notes[0]}\n")
            print(json.dumps(asdict(summary)))
            return 1
        tmp.replace(out)
    finally:
        tmp.unlink(missing_ok=True)
    print(json.dumps({**asdict(summary), "out": str(out)}))
    return 0


def _mcap(args: argparse.Namespace) -> int:
    """Another tool's MCAP recording, read as the ingest reads it, written as our own tour."""
    from storage.exceptions import InvalidTour, UpNotFound
    from storage.sources import SourceOptions, Up
    from storage.tourfile import ColorFormat, TourWriter, read_frames
    from storage.tours import scan_part

    opts = SourceOptions(color_topic=args.color_topic, depth_topic=args.depth_topic,
                         calibration_topic=args.calibration_topic, pose_topic=args.pose_topic,
                         camera_frame=args.camera_frame, up=Up(args.up))  # fmt: skip
    src, out = Path(args.file), Path(args.out)
    tmp = out.with_name(f".{out.name}.tmp")
    try:
        gap = max(args.max_pose_gap, args.max_dt)
        scan = scan_part(src, tolerance_s=args.max_dt, max_pose_gap_s=gap, source=opts)
        assert scan.roles is not None
        progress = Progress(f"mcap {src.name}")
        with TourWriter(tmp, color_format=ColorFormat.PNG, depth_encoding="32FC1") as w:
            frames = read_frames(src, tolerance_s=args.max_dt, max_pose_gap_s=gap,
                                 roles=scan.roles)  # fmt: skip
            for i, frame in enumerate(frames):
                frame.index = i
                w.write_frame(frame)
                progress(i + 1, len(scan.stamps_ns))
        tmp.replace(out)
    except UpNotFound as e:  # the up axis cannot be settled: bad input, say --up
        sys.stderr.write(f"emqa: error: {src}: {e.reason} (give --up z, y or -y)\n")
        return 2
    except InvalidTour as e:
        sys.stderr.write(f"emqa: error: {src}: {e.reason}\n")
        return 1
    finally:
        tmp.unlink(missing_ok=True)
    r = scan.roles
    print(json.dumps({"frames": len(scan.stamps_ns), "color": r.color, "depth": r.depth,
                      "calibration": r.calibration, "poses": [*r.poses, *r.static],
                      "camera_frame": r.camera_frame, "up": r.up.value,
                      "up_rotation": list(r.up_rotation), "out": str(out)}))  # fmt: skip
    return 0
