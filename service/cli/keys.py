"""``emqa keys``: the tenants' API keys."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

__all__ = ["add_parser", "run"]


def add_parser(sub: argparse._SubParsersAction) -> argparse.ArgumentParser:
    """Add ``keys`` to the ``emqa`` sub-commands ``sub``."""
    group = sub.add_parser("keys", help="API keys of tenants")
    group.set_defaults(func=run)
    keys = group.add_subparsers(dest="keys", required=True)
    ka = keys.add_parser("add", help="add a tenant with a new key (printed once)")
    ka.add_argument("--file", required=True, help="the keys file (created if missing)")
    ka.add_argument("--tenant", required=True, help="tenant name: a-z, 0-9, '-', '_'")
    ka.add_argument("--max-tours", type=int, default=None)
    ka.add_argument("--max-gb", type=float, default=None, help="stored parts, GiB")
    ka.add_argument("--rps", type=float, default=None, help="requests per second")
    ka.add_argument("--burst", type=int, default=None, help="requests at once")
    return group


def run(args: argparse.Namespace) -> int:
    return {"add": _add}[args.keys](args)


def _add(args: argparse.Namespace) -> int:
    from service.auth import add_key

    limits: dict[str, float] = {}
    if args.max_tours is not None:
        limits["max_tours"] = args.max_tours
    if args.max_gb is not None:
        limits["max_bytes"] = int(args.max_gb * (1 << 30))
    if args.rps is not None:
        limits["requests_per_s"] = args.rps
    if args.burst is not None:
        limits["burst"] = args.burst
    key = add_key(Path(args.file), args.tenant, **limits)
    sys.stderr.write(f"tenant {args.tenant!r} added to {args.file}; its key (shown once, "
                     "only its SHA-256 is stored):\n")  # fmt: skip
    print(key)
    return 0
