"""``emqa bench``: ingest and ask speed, memory size; ``emqa bench sim``: rendering speed."""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from service.cli._device import add_device_options, device_from
from service.settings import DEFAULT_WEIGHTS_DIR

__all__ = ["add_parser", "run"]


def add_parser(sub: argparse._SubParsersAction) -> argparse.ArgumentParser:
    """Add ``bench`` to the ``emqa`` sub-commands ``sub``."""
    bp = sub.add_parser("bench", help="ingest and ask speed, memory size (and: bench sim)")
    bp.add_argument("--quick", action="store_true", help="a small run, about a minute")
    bp.add_argument("--json", default=None, help="also write the result here")
    bp.add_argument("--plots", default=None, help="write the two plots (PNG) to this folder")
    bp.add_argument("--weights-dir", default=None, help="weights (default: the shipped ones)")
    bp.add_argument("--size", type=_size, default=(320, 240), metavar="WxH",
                    help="the tour's frames (default 320x240; 640x480: a Kinect's)")  # fmt: skip
    add_device_options(bp)
    bp.set_defaults(func=run)
    bench = bp.add_subparsers(dest="bench", required=False)
    bsim = bench.add_parser("sim", help="rendering frames/s on furnished, textured houses")
    bsim.add_argument("--seeds", type=int, nargs="+", default=[1, 2, 3])
    bsim.add_argument("--frames", type=int, default=300)
    bsim.add_argument("--width", type=int, default=320)
    bsim.add_argument("--height", type=int, default=240)
    bsim.add_argument("--json", default=None, help="also write the result here")
    return bp


def _size(value: str) -> tuple[int, int]:
    w, sep, h = value.lower().partition("x")
    if not (sep and w.isdigit() and h.isdigit() and int(w) >= 16 and int(h) >= 16):
        raise argparse.ArgumentTypeError(f"{value!r}: expected WIDTHxHEIGHT, e.g. 640x480")
    return int(w), int(h)


def run(args: argparse.Namespace) -> int:
    return _sim(args) if args.bench == "sim" else _bench(args)


def _sim(args: argparse.Namespace) -> int:
    from sim.bench import bench_render

    result = bench_render(
        seeds=args.seeds, frames=args.frames, width=args.width, height=args.height
    )
    print(json.dumps(result))
    if args.json:
        Path(args.json).write_text(json.dumps(result, indent=2) + "\n")
    return 0


def _bench(args: argparse.Namespace) -> int:
    from models.pipeline import Pipeline
    from service.bench import run_bench, summary_table, to_json, write_plots

    device = device_from(args)  # exit 2 with why before any work
    wdir = Path(args.weights_dir) if args.weights_dir else DEFAULT_WEIGHTS_DIR
    if not (wdir / "pipeline.json").is_file():
        sys.stderr.write(f"emqa: error: no weights in {wdir} (pipeline.json); train or pass "
                         "--weights-dir\n")  # fmt: skip
        return 2

    def say(msg: str) -> None:
        sys.stderr.write(f"bench: {msg}\n")
        sys.stderr.flush()

    pipe = Pipeline.from_dir(wdir, device=device, cuda_precision=args.cuda_precision)
    result = run_bench(pipe, wdir, args.quick, say, size=args.size)
    if args.plots:
        for p in write_plots(result, Path(args.plots)):
            say(f"wrote {p}")
    print(summary_table(result))
    if args.json:
        Path(args.json).write_text(to_json(result) + "\n")
    return 0
