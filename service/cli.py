"""The ``emqa`` command line: one console script with subcommands.

Library code logs; this module owns what the user sees (progress on stderr, JSON on stdout).
Heavy imports (the renderer, torch) happen inside the subcommands that need them.
"""

from __future__ import annotations

import argparse
import json
import logging
import sys
import time
from pathlib import Path

__all__ = ["main"]


class _Progress:
    """A one-line progress bar on stderr (only when stderr is a terminal, else every 10%)."""

    def __init__(self, label: str) -> None:
        self.label = label
        self.t0 = time.perf_counter()
        self.tty = sys.stderr.isatty()
        self.last = -1

    def __call__(self, done: int, total: int) -> None:
        pct = int(100 * done / max(total, 1))
        if not self.tty and pct // 10 == self.last // 10 and done != total:
            return
        if pct == self.last and done != total:
            return
        self.last = pct
        rate = done / max(time.perf_counter() - self.t0, 1e-9)
        bar = "#" * (pct // 4)
        end = "\n" if done == total or not self.tty else "\r"
        sys.stderr.write(f"{self.label} [{bar:<25}] {done}/{total} {rate:.1f}/s{end}")
        sys.stderr.flush()


def _cmd_sim_tour(args: argparse.Namespace) -> int:
    from sim.world import WorldConfig, write_tour

    cfg = WorldConfig(width=args.width, height=args.height)
    summary = write_tour(
        args.seed, args.out, args.split, cfg, args.max_frames, _Progress(f"tour {args.seed}")
    )
    print(json.dumps(summary))
    return 0


def _cmd_sim_pictures(args: argparse.Namespace) -> int:
    from sim.pictures import make_pictures

    paths = make_pictures(args.seed, Path(args.out_dir), args.split)
    print(json.dumps({"written": [str(p) for p in paths]}))
    return 0


def _cmd_bench_sim(args: argparse.Namespace) -> int:
    from sim.bench import bench_render

    result = bench_render(seeds=args.seeds, frames=args.frames, width=args.width,
                          height=args.height)
    print(json.dumps(result))
    if args.json:
        Path(args.json).write_text(json.dumps(result, indent=2) + "\n")
    return 0


def _cmd_serve(args: argparse.Namespace) -> int:
    import uvicorn

    from service.app import create_app
    from service.settings import Settings

    settings = Settings(data_dir=Path(args.data_dir))
    logging.getLogger("emqa").info("serving on http://%s:%d", args.host, args.port)
    uvicorn.run(create_app(settings), host=args.host, port=args.port, log_level="info")
    return 0


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="emqa", description="Episodic Memory Question Answering.")
    p.add_argument("-v", "--verbose", action="store_true", help="log debug messages")
    sub = p.add_subparsers(dest="command", required=True)

    serve = sub.add_parser("serve", help="run the HTTP service")
    serve.add_argument("--host", default="127.0.0.1")
    serve.add_argument("--port", type=int, default=8000)
    serve.add_argument("--data-dir", default="data", help="where tours and memories are kept")
    serve.set_defaults(func=_cmd_serve)

    sim = sub.add_parser("sim", help="the synthetic world").add_subparsers(dest="sim", required=True)
    tour = sim.add_parser("tour", help="write one house's tour with ground truth as MCAP")
    tour.add_argument("--seed", type=int, required=True)
    tour.add_argument("--out", required=True, help="output .mcap path")
    tour.add_argument("--split", choices=("train", "val", "test"), default="train")
    tour.add_argument("--width", type=int, default=320)
    tour.add_argument("--height", type=int, default=240)
    tour.add_argument("--max-frames", type=int, default=None)
    tour.set_defaults(func=_cmd_sim_tour)
    pics = sim.add_parser("pictures", help="frames and a ground-truth map with the tour, as PNG")
    pics.add_argument("--seed", type=int, default=1)
    pics.add_argument("--split", choices=("train", "val", "test"), default="train")
    pics.add_argument("--out-dir", default="docs/img")
    pics.set_defaults(func=_cmd_sim_pictures)

    bench = sub.add_parser("bench", help="benchmarks").add_subparsers(dest="bench", required=True)
    bsim = bench.add_parser("sim", help="rendering frames/s on furnished, textured houses")
    bsim.add_argument("--seeds", type=int, nargs="+", default=[1, 2, 3])
    bsim.add_argument("--frames", type=int, default=300)
    bsim.add_argument("--width", type=int, default=320)
    bsim.add_argument("--height", type=int, default=240)
    bsim.add_argument("--json", default=None, help="also write the result here")
    bsim.set_defaults(func=_cmd_bench_sim)
    return p


def main(argv: list[str] | None = None) -> int:
    args = _parser().parse_args(argv)
    logging.basicConfig(level=logging.DEBUG if args.verbose else logging.INFO,
                        format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    try:
        return int(args.func(args) or 0)
    except (ValueError, KeyError, FileNotFoundError) as exc:
        sys.stderr.write(f"emqa: error: {exc}\n")
        return 2


if __name__ == "__main__":
    sys.exit(main())
