"""``emqa ceilings``: what perfect semantics would score (`lab.ceilings`)."""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from service.cli._progress import Progresses

__all__ = ["add_parser", "run"]


def add_parser(sub: argparse._SubParsersAction) -> argparse.ArgumentParser:
    """Add ``ceilings`` to the ``emqa`` sub-commands ``sub``."""
    ce = sub.add_parser("ceilings", help="what perfect semantics would score (lab/ceilings.py)")
    ce.add_argument("--split", choices=("train", "val", "test"), default="test")
    ce.add_argument("--houses", type=int, required=True)
    ce.add_argument("--seed-base", type=int, default=1000)
    ce.add_argument("--max-frames", type=int, default=None, help="cut each tour here")
    ce.add_argument("--cache", default=None, help="keep / reuse the tours here (default: temp)")
    ce.add_argument("--json", default=None, help="also write the result here")
    ce.set_defaults(func=run)
    return ce


def run(args: argparse.Namespace) -> int:
    import tempfile

    from lab.ceilings import format_ceilings, summarise, tour_ceilings
    from lab.evaluate import tour_files

    with tempfile.TemporaryDirectory(prefix="emqa-ceilings-") as tmp:
        cache = Path(args.cache) if args.cache else Path(tmp)
        tours = tour_files(args.split, args.houses, args.seed_base, cache, args.max_frames,
                           progress=Progresses())  # fmt: skip
        summary = summarise([tour_ceilings(t) for t in tours])
    print(format_ceilings(summary))
    if args.json:
        out = {"houses": args.houses, "split": args.split, "seed_base": args.seed_base,
               "max_frames": args.max_frames, "ceilings": summary}  # fmt: skip
        Path(args.json).write_text(json.dumps(out, indent=2) + "\n")
    return 0
