"""``emqa export``: a tour and what emqa made of it, as MCAP for Foxglove, offline."""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from service.settings import DEFAULT_WEIGHTS_DIR

__all__ = ["add_parser", "run"]


def add_parser(sub: argparse._SubParsersAction) -> argparse.ArgumentParser:
    """Add ``export`` to the ``emqa`` sub-commands ``sub``."""
    ex = sub.add_parser("export", help="a tour and what emqa made of it, as MCAP for Foxglove")
    ex.add_argument("--data-dir", default="data", help="the service's data folder")
    ex.add_argument("--tour", required=True, help="tour id")
    ex.add_argument("--out", required=True, help="output .mcap path")
    ex.add_argument("--weights-dir", default=None, help="weights (default: the shipped ones)")
    ex.add_argument("--question", action="append", help="also answer this (repeatable)")
    ex.add_argument("--allow-untrained", action="store_true",
                    help="untrained models when the weights folder has none (tests)")  # fmt: skip
    ex.add_argument(
        "--max-mask-frames",
        type=int,
        default=200,
        help="egocentric masks on at most this many frames per question",
    )
    ex.set_defaults(func=run)
    return ex


def run(args: argparse.Namespace) -> int:
    """The export of GET /tours/{id}/export.mcap, offline, from a data folder."""
    from models.question import QuestionError, parse_question
    from service.context import ServiceContext
    from service.errors import MemoryEmpty
    from service.settings import Settings
    from storage.exceptions import TourNotFound

    if not (Path(args.data_dir) / "index.sqlite3").exists():
        sys.stderr.write(f"emqa: error: {args.data_dir} holds no emqa data (no index.sqlite3)\n")
        return 2
    settings = Settings(
        data_dir=Path(args.data_dir),
        weights_dir=Path(args.weights_dir) if args.weights_dir else DEFAULT_WEIGHTS_DIR,
        allow_untrained=args.allow_untrained,
    )
    ctx = ServiceContext(settings)
    out = Path(args.out)
    tmp = out.with_name(f".{out.name}.tmp")
    try:
        ctx.start(recover_folder=False)  # a server may be running on the same folder
        ctx.complete_snapshot(args.tour)
        for q in args.question or []:  # free phrasing: the templates the model answers
            parsed = parse_question(q)
            for category in parsed.categories or [None]:
                ctx.store.record_question(args.tour, parsed.template(category))
        with open(tmp, "wb") as f:
            ctx.export(args.tour, f, max_mask_frames=args.max_mask_frames)
        tmp.replace(out)
        questions = ctx.store.questions(args.tour)
    except (TourNotFound, MemoryEmpty, QuestionError) as exc:
        sys.stderr.write(f"emqa: error: {exc}\n")
        return 2
    finally:
        tmp.unlink(missing_ok=True)
        ctx.close()
    print(
        json.dumps(
            {
                "tour": args.tour,
                "out": str(out),
                "bytes": out.stat().st_size,
                "questions": questions,
            }
        )
    )
    return 0
