"""``emqa serve``: the HTTP service."""

from __future__ import annotations

import argparse
import logging
import sys
from pathlib import Path

from service.cli._device import add_device_options, device_from
from service.settings import DEFAULT_WEIGHTS_DIR

__all__ = ["add_parser", "run"]


def add_parser(sub: argparse._SubParsersAction) -> argparse.ArgumentParser:
    """Add ``serve`` to the ``emqa`` sub-commands ``sub``."""
    serve = sub.add_parser("serve", help="run the HTTP service")
    serve.add_argument("--host", default="127.0.0.1")
    serve.add_argument("--port", type=int, default=8000)
    serve.add_argument("--data-dir", default="data", help="where tours and memories are kept")
    serve.add_argument(
        "--weights-dir", default=None, help="trained weights (default: the repository's weights/)"
    )
    serve.add_argument(
        "--allow-untrained",
        action="store_true",
        help="serve untrained models when the weights folder has no trained weights (tests, "
        "timing); without it the service refuses to start",
    )
    serve.add_argument(
        "--random-init-preset",
        choices=("default", "tiny"),
        default="default",
        help="untrained models' sizes, with --allow-untrained (tiny: tests)",
    )
    serve.add_argument(
        "--answer-threshold",
        type=float,
        default=None,
        help="answer probability at which a cell is in the mask (default: the weights')",
    )
    serve.add_argument(
        "--egocentric-threshold",
        type=float,
        default=None,
        help="the same for the egocentric masks (default: --answer-threshold if given, else "
        "the weights')",
    )
    serve.add_argument("--max-part-mb", type=int, default=2048, help="largest MCAP part accepted")
    serve.add_argument(
        "--keys-file",
        default=None,
        help="API keys of the tenants (emqa keys add); none: single-user mode",
    )
    serve.add_argument(
        "--header-timeout-s", type=float, default=10.0,
        help="close connections whose request headers take longer (slow clients)",
    )  # fmt: skip
    serve.add_argument(
        "--max-pending-asks", type=int, default=64,
        help="questions waiting for the model at most; more answer 503 with Retry-After",
    )  # fmt: skip
    serve.add_argument(
        "--switch-interval-ms", type=float, default=0.5,
        help="the interpreter's thread switch interval (Python's default: 5 ms)",
    )  # fmt: skip
    add_device_options(serve)
    serve.set_defaults(func=run)
    return serve


def run(args: argparse.Namespace) -> int:
    import uvicorn

    from models.pipeline import CudaPrecision
    from service._http import header_timeout_protocol
    from service.app import create_app
    from service.engine import WeightsMissing, missing_weights
    from service.settings import ModelPreset, Settings

    device_from(args)  # exit 2 with why before anything starts
    weights_dir = Path(args.weights_dir) if args.weights_dir else DEFAULT_WEIGHTS_DIR
    missing = missing_weights(weights_dir)
    if missing is not None and not args.allow_untrained:
        sys.stderr.write(f"emqa: error: {WeightsMissing(weights_dir, missing)}\n")
        return 2
    settings = Settings(
        data_dir=Path(args.data_dir),
        weights_dir=weights_dir,
        allow_untrained=args.allow_untrained,
        random_init_preset=ModelPreset(args.random_init_preset),
        answer_threshold=args.answer_threshold,
        egocentric_threshold=args.egocentric_threshold,
        max_part_bytes=args.max_part_mb << 20,
        keys_file=Path(args.keys_file) if args.keys_file else None,
        header_timeout_s=args.header_timeout_s,
        max_pending_asks=args.max_pending_asks,
        switch_interval_ms=args.switch_interval_ms,
        device=args.device,
        cuda_precision=CudaPrecision(args.cuda_precision),
    )
    logging.getLogger("emqa").info("serving on http://%s:%d", args.host, args.port)
    # the inference thread's many short torch calls each take the GIL back from request
    # threads: a shorter switch interval than Python's 5 ms lets it in sooner (docs/reliability.md)
    sys.setswitchinterval(settings.switch_interval_ms / 1000)
    uvicorn.run(
        create_app(settings), host=args.host, port=args.port, log_level="info",
        http=header_timeout_protocol(settings.header_timeout_s),
    )  # fmt: skip
    return 0
