"""The ``emqa`` command line: one console script with subcommands, one module per command.

Library code logs; these modules own what the user sees (progress on stderr, JSON on stdout).
Heavy imports (the renderer, torch) happen inside the commands that need them. Each command's
module has ``add_parser(sub)`` (its options) and ``run(args)`` (the command), which the parser
sets as ``args.func``.
"""

from __future__ import annotations

import argparse
import logging
import sys

from service._allocator import tune_allocator
from service.cli import (
    bench,
    calibrate,
    ceilings,
    evaluate,
    export,
    importers,
    keys,
    reliability,
    serve,
    sim,
    train,
)

__all__ = ["main"]

COMMANDS = (serve, importers, keys, export, sim, train, evaluate, ceilings, calibrate,
            reliability, bench)  # fmt: skip


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="emqa", description="Episodic Memory Question Answering.")
    p.add_argument("-v", "--verbose", action="store_true", help="log debug messages")
    sub = p.add_subparsers(dest="command", required=True)
    for command in COMMANDS:
        command.add_parser(sub)
    return p


def main(argv: list[str] | None = None) -> int:
    args = _parser().parse_args(argv)
    logging.basicConfig(
        level=logging.DEBUG if args.verbose else logging.INFO,
        format="%(asctime)s %(levelname)s %(name)s: %(message)s",
    )
    logging.getLogger("httpx").setLevel(logging.WARNING)  # one line per request otherwise
    tune_allocator()  # every subcommand that runs the models gains from it
    try:
        return int(args.func(args) or 0)
    except (ValueError, KeyError, FileNotFoundError) as exc:
        sys.stderr.write(f"emqa: error: {exc}\n")
        return 2
