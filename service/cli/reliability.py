"""``emqa reliability``: the reliability suite (docs/reliability.md)."""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

__all__ = ["add_parser", "run"]


def add_parser(sub: argparse._SubParsersAction) -> argparse.ArgumentParser:
    """Add ``reliability`` to the ``emqa`` sub-commands ``sub``."""
    rp = sub.add_parser("reliability", help="the reliability suite (docs/reliability.md)")
    rp.add_argument("--quick", action="store_true", help="CI sizes (about a minute)")
    rp.add_argument("--json", default=None, help="also write the figures here")
    rp.add_argument("--parts", nargs="+", choices=("crash", "files", "api", "load", "slow"),
                    help="only these parts (default: all)")  # fmt: skip
    rp.add_argument("--work", default=None, help="keep data and server logs here")
    rp.set_defaults(func=run)
    return rp


def run(args: argparse.Namespace) -> int:
    from service.reliability import PARTS, run_suite

    def say(msg: str) -> None:
        sys.stderr.write(f"reliability: {msg}\n")
        sys.stderr.flush()

    parts = tuple(args.parts) if args.parts else PARTS
    result = run_suite(args.quick, parts, say, Path(args.work) if args.work else None)
    text = json.dumps(result, indent=1, default=str)
    print(text)
    if args.json:
        Path(args.json).write_text(text + "\n")
    return 0
