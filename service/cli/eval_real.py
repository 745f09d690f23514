"""``emqa eval real``: the real check set (`lab.real`), scored through the service's code."""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from service.cli._device import add_device_options, device_from
from service.settings import DEFAULT_WEIGHTS_DIR

__all__ = ["add_parser", "run"]


def add_parser(sources: argparse._SubParsersAction) -> argparse.ArgumentParser:
    """Add ``real`` to ``emqa eval``'s sub-commands ``sources``."""
    rp = sources.add_parser("real", help="the real check set: TUM RGB-D office and drawers")
    rp.add_argument("--json", type=Path, default=None, help="also write the figures here")
    rp.add_argument("--weights-dir", type=Path, default=None,
                    help="the weights to score (default: the shipped weights/)")  # fmt: skip
    rp.add_argument("--real-dir", type=Path, default=None,
                    help="the real sequences (default: shared/real beside the repo)")  # fmt: skip
    rp.add_argument("--sequence", action="append", default=None, metavar="NAME",
                    help="score this sequence only: tum_fr1_rpy_every3 or fr3_cabinet "
                    "(repeatable; default: both)")  # fmt: skip
    rp.add_argument("--pictures", type=Path, default=None,
                    help="also draw docs/real.md's pictures (real-*.png) here")  # fmt: skip
    add_device_options(rp, precision=False)
    rp.set_defaults(func=run)
    return rp


def run(args: argparse.Namespace) -> int:
    from lab._realpictures import Pictures
    from lab.real import SEQUENCES, default_real_dir, evaluate_real, format_table, load_sequence
    from models.device import describe_device

    def say(msg: str) -> None:
        sys.stderr.write(f"{msg}\n")
        sys.stderr.flush()

    device = device_from(args)  # exit 2 with why before any work
    real_dir = args.real_dir or default_real_dir()
    if not real_dir.is_dir():
        say(f"emqa: error: {real_dir} is missing: the real sequences are read from "
            "shared/real beside the repository (or --real-dir)")  # fmt: skip
        return 2
    weights = args.weights_dir or DEFAULT_WEIGHTS_DIR
    if not weights.is_dir():
        say(f"emqa: error: --weights-dir {weights} is not a folder")
        return 2
    for name in args.sequence or ():
        load_sequence(name)  # ValueError naming the known ones: exit 2
    pictures = Pictures(args.pictures, real_dir) if args.pictures else None
    report = evaluate_real(real_dir, weights, args.sequence or SEQUENCES, say=say,
                           on_answer=pictures.on_answer if pictures else None,
                           device=str(device))  # fmt: skip
    if pictures is not None:
        pictures.write()
    print(format_table(report))
    if args.json is not None:
        out = {"device": describe_device(device), **report.to_json()}
        args.json.write_text(json.dumps(out, indent=1) + "\n")
    return 0
