"""``emqa calibrate``: the thresholds and weights that ship with the heads, fitted on val tours."""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from service.cli._progress import Progresses
from service.settings import DEFAULT_WEIGHTS_DIR

__all__ = ["add_parser", "run"]


def add_parser(sub: argparse._SubParsersAction) -> argparse.ArgumentParser:
    """Add ``calibrate`` to the ``emqa`` sub-commands ``sub``."""
    cal = sub.add_parser(
        "calibrate",
        help="answer thresholds (top-down and egocentric), decoder-prior, timing and class "
        "weights from val tours",
    )
    cal.add_argument("--split", choices=("train", "val", "test"), default="val")
    cal.add_argument("--houses", type=int, default=2)
    cal.add_argument("--seed-base", type=int, default=500)
    cal.add_argument("--max-frames", type=int, default=800)
    cal.add_argument("--weights", default=None, help="weights folder (default: the repo's)")
    cal.add_argument("--cache", default=None, help="keep / reuse the tours here")
    cal.add_argument("--write", action="store_true", help="store the best with the weights")
    cal.add_argument(
        "--no-class-weights",
        action="store_true",
        help="do not fit the answer map's class weights (keep those stored)",
    )
    cal.add_argument(
        "--spatial-prior",
        action="store_true",
        help="also fit the decoder prior's multiple on spatial questions (not shipped: it did "
        "not carry over to held-out houses, docs/models.md)",
    )
    cal.set_defaults(func=run)
    return cal


def run(args: argparse.Namespace) -> int:
    import tempfile

    from lab.calibrate import calibrate, write_calibration
    from lab.evaluate import tour_files

    weights = Path(args.weights) if args.weights else DEFAULT_WEIGHTS_DIR
    with tempfile.TemporaryDirectory(prefix="emqa-cal-") as tmp:
        cache = Path(args.cache) if args.cache else Path(tmp)
        progress = Progresses()
        tours = tour_files(args.split, args.houses, args.seed_base, cache, args.max_frames,
                           progress=progress)  # fmt: skip
        result = calibrate(tours, weights, progress=progress,
                           class_weights=not args.no_class_weights,
                           spatial_prior=args.spatial_prior)  # fmt: skip
    print(json.dumps(result, indent=1))
    if args.write:
        write_calibration(weights, result)
        sys.stderr.write(f"wrote the thresholds (decoder-prior, timing and class weights, "
                         f"spatial prior) to {weights}\n")  # fmt: skip
    return 0
