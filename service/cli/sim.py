"""``emqa sim``: the synthetic world's tours, datasets and pictures."""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from service.cli._progress import Progress
from service.cli._world import add_content_options, add_world_options, with_content, world_config

__all__ = ["add_parser", "run"]


def add_parser(sub: argparse._SubParsersAction) -> argparse.ArgumentParser:
    """Add ``sim`` to the ``emqa`` sub-commands ``sub``."""
    group = sub.add_parser("sim", help="the synthetic world")
    group.set_defaults(func=run)
    sim = group.add_subparsers(dest="sim", required=True)
    tour = sim.add_parser("tour", help="write one house's tour with ground truth as MCAP")
    tour.add_argument("--seed", type=int, required=True)
    tour.add_argument("--out", required=True, help="output .mcap path")
    tour.add_argument("--split", choices=("train", "val", "test"), default="train")
    tour.add_argument("--width", type=int, default=320)
    tour.add_argument("--height", type=int, default=240)
    tour.add_argument("--max-frames", type=int, default=None)
    add_content_options(tour)
    add_world_options(tour)
    ds = sim.add_parser("dataset", help="write many houses' tours (seeds seed-base, +1, ...)")
    ds.add_argument("--split", choices=("train", "val", "test"), default="train")
    ds.add_argument("--houses", type=int, required=True)
    ds.add_argument("--seed-base", type=int, default=0)
    ds.add_argument("--out", required=True, help="output folder")
    ds.add_argument("--width", type=int, default=320)
    ds.add_argument("--height", type=int, default=240)
    ds.add_argument("--max-frames", type=int, default=None)
    ds.add_argument(
        "--model-variety",
        type=float,
        default=0.0,
        help="each placed model stretched per axis within 1 +- V and its colours scaled per "
        "channel within 1 +- 2V (training data; default 0: the catalog models as they are)",
    )
    ds.add_argument("--overwrite", action="store_true")
    add_content_options(ds)
    add_world_options(ds)
    pics = sim.add_parser("pictures", help="frames and a ground-truth map with the tour, as PNG")
    pics.add_argument("--seed", type=int, default=1)
    pics.add_argument("--split", choices=("train", "val", "test"), default="train")
    pics.add_argument("--out-dir", default="docs/img")
    add_content_options(pics)
    return group


def run(args: argparse.Namespace) -> int:
    return {"tour": _tour, "dataset": _dataset, "pictures": _pictures}[args.sim](args)


def _tour(args: argparse.Namespace) -> int:
    from sim.world import WorldConfig, write_tour

    cfg = world_config(args, WorldConfig(width=args.width, height=args.height))
    cfg = with_content(args, cfg)
    summary = write_tour(
        args.seed, args.out, args.split, cfg, args.max_frames, Progress(f"tour {args.seed}")
    )
    print(json.dumps(summary))
    return 0


def _dataset(args: argparse.Namespace) -> int:
    from sim.world import WorldConfig, write_tour

    if not 0.0 <= args.model_variety < 0.5:
        sys.stderr.write(f"emqa: error: --model-variety must be in [0, 0.5), not "
                         f"{args.model_variety}\n")  # fmt: skip
        return 2
    cfg = WorldConfig(width=args.width, height=args.height, model_variety=args.model_variety)
    cfg = world_config(args, cfg)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    cfg = with_content(args, cfg)
    for k in range(args.houses):
        seed = args.seed_base + k
        path = out / f"{args.split}-{seed:05d}.mcap"
        if path.exists() and not args.overwrite:
            sys.stderr.write(f"{path} exists, kept\n")
            continue
        tmp = path.with_suffix(".mcap.tmp")
        summary = write_tour(
            seed,
            tmp,
            args.split,
            cfg,
            args.max_frames,
            Progress(f"{args.split} {seed} ({k + 1}/{args.houses})"),
        )
        tmp.rename(path)
        summary["path"] = str(path)
        print(json.dumps(summary), flush=True)
    return 0


def _pictures(args: argparse.Namespace) -> int:
    from sim.pictures import make_pictures
    from sim.world import WorldConfig

    cfg = with_content(args, WorldConfig())
    paths = make_pictures(args.seed, Path(args.out_dir), args.split, config=cfg)
    print(json.dumps({"written": [str(p) for p in paths]}))
    return 0
