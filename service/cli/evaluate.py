"""``emqa eval``: Table 1, every method on generated held-out houses (`lab.evaluate`)."""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from service.cli import eval_kinds, eval_real
from service.cli._progress import Progresses
from service.cli._world import add_content_options, add_world_options, with_content, world_config
from service.settings import DEFAULT_WEIGHTS_DIR

__all__ = ["add_parser", "run"]


def add_parser(sub: argparse._SubParsersAction) -> argparse.ArgumentParser:
    """Add ``eval`` to the ``emqa`` sub-commands ``sub``."""
    ev = sub.add_parser("eval", help="Table 1: every method on generated held-out houses")
    ev.add_argument("--split", choices=("train", "val", "test"), default="test")
    # required (checked in `run`) unless a sub-command names other tours
    ev.add_argument("--houses", type=int, default=None, help="how many held-out houses")
    ev.add_argument("--seed-base", type=int, default=1000)
    ev.add_argument("--max-frames", type=int, default=None, help="cut each tour here")
    ev.add_argument("--weights", default=None, help="weights folder (default: the repo's weights/)")
    ev.add_argument("--random-init", action="store_true", help="untrained modules (timing, tests)")
    ev.add_argument("--methods", nargs="+", default=None, help="only these (default: all)",
                    choices=("LangOnly", "EgoSemSeg", "SMNetDecoder", "EgoBuffer-Avg",
                             "EgoBuffer-GRU", "EgoBuffer-Attn", "Ours",
                             "Ours+temporal"))  # fmt: skip
    ev.add_argument("--short", type=int, default=None, metavar="N",
                    help="score the paper's short tours instead: up to N 20-step windows "
                    "(250x250-cell maps) with questions cut from each tour")  # fmt: skip
    ev.add_argument("--cache", default=None, help="keep / reuse the tours here (default: temp)")
    ev.add_argument("--json", default=None, help="also write the result here")
    ev.add_argument(
        "--fast",
        action="store_true",
        help="Ours / Ours+temporal through the service's fast path (bf16, cached)",
    )
    ev.add_argument(
        "--threshold",
        type=float,
        default=None,
        help="answer threshold for every method (default: the calibrated ones)",
    )
    ev.add_argument(
        "--egocentric-threshold",
        type=float,
        default=None,
        help="the egocentric answers' threshold for every method (default: --threshold if "
        "given, else the calibrated ones)",
    )
    ev.add_argument(
        "--pose-noise",
        default="none",
        help="none | independent:K | drift[:K]: noisy poses build the memory",
    )
    add_content_options(ev)  # the held-out houses' categories,
    add_world_options(ev)  # sensor and camera
    ev.set_defaults(func=run)
    # sub-commands that score other tours than generated houses (``emqa eval real``) are added to
    # these; each sets its own ``func``, and plain ``emqa eval --houses N`` runs `run`
    sources = ev.add_subparsers(dest="source", required=False, metavar="SOURCE")
    eval_real.add_parser(sources)
    eval_kinds.add_parser(sources)
    return ev


def run(args: argparse.Namespace) -> int:
    import tempfile

    from lab.evaluate import evaluate, format_table, tour_files
    from lab.ingest import EvalConfig
    from models.pose_noise import PoseNoise

    if args.houses is None:
        sys.stderr.write("emqa eval: error: the following arguments are required: --houses\n")
        return 2
    for flag, t in (("--threshold", args.threshold),
                    ("--egocentric-threshold", args.egocentric_threshold)):  # fmt: skip
        if t is not None and not 0.0 < t < 1.0:
            sys.stderr.write(f"emqa: error: {flag} is a probability in (0, 1), not {t}\n")
            return 2
    if args.short is not None and args.short < 1:
        sys.stderr.write(f"emqa: error: --short must be at least 1, not {args.short}\n")
        return 2
    world = with_content(args, world_config(args))
    weights = Path(args.weights) if args.weights else DEFAULT_WEIGHTS_DIR
    progress = Progresses()
    with tempfile.TemporaryDirectory(prefix="emqa-eval-") as tmp:
        cache = Path(args.cache) if args.cache else Path(tmp)
        tours = tour_files(args.split, args.houses, args.seed_base, cache, args.max_frames,
                           world=world, progress=progress)  # fmt: skip
        if args.short is not None:
            from lab.short import short_tour_files

            tours = short_tour_files(tours, cache / "short", args.short)
        result = evaluate(tours, None if args.random_init else weights,
                          random_init=args.random_init, methods=args.methods,
                          config=EvalConfig(pose_noise=str(PoseNoise.parse(args.pose_noise)),
                                            fast=args.fast, threshold=args.threshold,
                                            egocentric_threshold=args.egocentric_threshold),
                          progress=progress)  # fmt: skip
    if args.short is not None:
        result["short_tours"], result["houses"] = result["houses"], args.houses
    result["args"] = {k: v for k, v in vars(args).items() if k not in ("func", "source")}
    print(format_table(result))
    if args.json:
        Path(args.json).write_text(json.dumps(result, indent=2, allow_nan=False) + "\n")
    return 0
