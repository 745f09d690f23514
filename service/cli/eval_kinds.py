"""``emqa eval kinds``: counting, when- and room answers on generated houses (`lab.kinds`)."""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
from pathlib import Path

from service.cli._world import add_content_options, add_world_options, with_content, world_config
from service.settings import DEFAULT_WEIGHTS_DIR

__all__ = ["add_parser", "run"]


def add_parser(sources: argparse._SubParsersAction) -> argparse.ArgumentParser:
    """Add ``kinds`` to ``emqa eval``'s sub-commands ``sources``."""
    kp = sources.add_parser("kinds", help="counting, when- and room answers on generated houses")
    kp.add_argument("--split", choices=("train", "val", "test"), default="test")
    kp.add_argument("--houses", type=int, required=True, help="how many held-out houses")
    kp.add_argument("--seed-base", type=int, default=1000)
    kp.add_argument("--max-frames", type=int, default=None, help="cut each tour here")
    kp.add_argument("--weights-dir", type=Path, default=None,
                    help="the weights to score (default: the shipped weights/)")  # fmt: skip
    kp.add_argument("--cache", default=None, help="keep / reuse the tours here (default: temp)")
    kp.add_argument("--json", type=Path, default=None, help="also write the figures and rows here")
    add_content_options(kp)
    add_world_options(kp)
    kp.set_defaults(func=run)
    return kp


def run(args: argparse.Namespace) -> int:
    from lab.evaluate import tour_files
    from lab.kinds import evaluate_kinds, format_kinds

    def say(msg: str) -> None:
        sys.stderr.write(f"{msg}\n")
        sys.stderr.flush()

    if args.houses < 1:
        say(f"emqa: error: --houses must be at least 1, not {args.houses}")
        return 2
    weights = args.weights_dir or DEFAULT_WEIGHTS_DIR
    if not weights.is_dir():
        say(f"emqa: error: --weights-dir {weights} is not a folder")
        return 2
    world = with_content(args, world_config(args))
    with tempfile.TemporaryDirectory(prefix="emqa-kinds-") as tmp:
        cache = Path(args.cache) if args.cache else Path(tmp)
        tours = tour_files(args.split, args.houses, args.seed_base, cache, args.max_frames,
                           world=world)  # fmt: skip
        result = evaluate_kinds(tours, weights, world.house, say)
    result["args"] = {k: (str(v) if isinstance(v, Path) else v) for k, v in vars(args).items()
                      if k not in ("func", "source")}  # fmt: skip
    print(format_kinds(result))
    if args.json is not None:
        args.json.write_text(json.dumps(result, indent=1) + "\n")
    return 0
