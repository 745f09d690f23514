"""``emqa train``: the models trained from generated tours, stage by stage (`lab.train`)."""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from service.cli._device import add_device_options, device_from

__all__ = ["add_parser", "run"]


def add_parser(sub: argparse._SubParsersAction) -> argparse.ArgumentParser:
    """Add ``train`` to the ``emqa`` sub-commands ``sub``."""
    tr = sub.add_parser("train", help="train the models from generated tours, stage by stage")
    tr.add_argument(
        "--recipe",
        default=None,
        metavar="RECIPE.json",
        help="run a whole recipe (lab/recipe.py): its tours, every stage, the calibration; "
        "resumable; the other training options then come from the recipe",
    )
    tr.add_argument("--work", default="data", help="with --recipe: where its tours go")
    tr.add_argument("--workers", type=int, default=None,
                    help="with --recipe: tours rendered at once (default: one a core)")  # fmt: skip
    tr.add_argument("--data", default=None, help="folder with train/ and val/ tours (.mcap)")
    tr.add_argument("--out", default="weights", help="weights folder (default: weights)")
    tr.add_argument(
        "--stage",
        choices=("all", "encoder", "memory", "context", "height", "qa", "egobuffer"),
        help="all: encoder, memory, qa, egobuffer; context and height (optional, after "
        "memory): the memory decoder grown by a context branch or by the height input",
        default="all",
    )
    tr.add_argument("--encoder-minutes", type=float, default=40.0)
    tr.add_argument(
        "--encoder-recolour",
        type=float,
        default=0.0,
        help="probability that a category seen in a training frame gets a random colour of "
        "its own (default 0; the shipped encoder's recipe: 0.5)",
    )
    tr.add_argument(
        "--encoder-height",
        action="store_true",
        help="the encoder also reads each pixel's height above the camera (on in the shipped "
        "encoder)",
    )
    tr.add_argument(
        "--encoder-init",
        default=None,
        metavar="ENCODER.safetensors",
        help="fine-tune this encoder (its configuration and weights) instead of training a "
        "new one; with --encoder-height exactly when it reads heights",
    )
    tr.add_argument(
        "--encoder-lr",
        type=float,
        default=2e-3,
        help="the encoder stage's peak learning rate (cosine decay over its minutes; default "
        "2e-3, a new encoder's)",
    )
    tr.add_argument(
        "--feat-upsample",
        type=int,
        choices=(1, 2, 4),
        default=None,
        help="project the encoder's features at this many times its network's resolution "
        "(2: the shipped 160x120; 4: the frame's full 320x240), written into the encoder's "
        "config before the later stages; retrain memory and qa after a change",
    )
    tr.add_argument("--memory-minutes", type=float, default=47.0)
    tr.add_argument("--context-minutes", type=float, default=30.0)
    tr.add_argument("--height-minutes", type=float, default=30.0)
    tr.add_argument("--qa-minutes", type=float, default=80.0)
    tr.add_argument("--egobuffer-minutes", type=float, default=15.0)
    tr.add_argument("--restart", action="store_true", help="retrain stages already trained")
    tr.add_argument(
        "--pose-noise",
        default="none",
        help="memories built from noisy poses: none | independent:K | drift[:K]",
    )
    add_device_options(tr, precision=False)  # the encoder stage's; the others train on the CPU
    tr.set_defaults(func=run)
    return tr


def run(args: argparse.Namespace) -> int:
    from lab.train import STAGES, train
    from models.pose_noise import PoseNoise

    if args.recipe is not None:
        return _run_recipe(args)
    if args.data is None:
        sys.stderr.write("emqa: error: train needs --data FOLDER (tours) or --recipe FILE\n")
        return 2

    device_from(args)  # exit 2 with why before any work
    if not 0.0 <= args.encoder_recolour <= 1.0:
        sys.stderr.write(f"emqa: error: --encoder-recolour is a probability in [0, 1], not "
                         f"{args.encoder_recolour}\n")  # fmt: skip
        return 2
    if args.encoder_init is not None and not Path(args.encoder_init).is_file():
        sys.stderr.write(f"emqa: error: --encoder-init {args.encoder_init}: no such file\n")
        return 2
    if not args.encoder_lr > 0:
        sys.stderr.write(f"emqa: error: --encoder-lr must be positive, not {args.encoder_lr}\n")
        return 2
    stages = list(STAGES) if args.stage == "all" else [args.stage]
    minutes = {
        "encoder": args.encoder_minutes,
        "memory": args.memory_minutes,
        "context": args.context_minutes,
        "height": args.height_minutes,
        "qa": args.qa_minutes,
        "egobuffer": args.egobuffer_minutes,
    }

    def say(msg: str) -> None:
        sys.stderr.write(msg + "\n")
        sys.stderr.flush()

    record = train(args.data, args.out, stages, minutes, say, restart=args.restart,
                   pose_noise=str(PoseNoise.parse(args.pose_noise)),
                   encoder_recolour=args.encoder_recolour,
                   encoder_height=args.encoder_height,
                   feat_upsample=args.feat_upsample, encoder_init=args.encoder_init,
                   encoder_lr=args.encoder_lr, device=args.device)  # fmt: skip
    print(json.dumps(record))
    return 0


def _run_recipe(args: argparse.Namespace) -> int:
    from lab.recipe import RecipeError, load_recipe, run_recipe

    def say(msg: str) -> None:
        sys.stderr.write(msg + "\n")
        sys.stderr.flush()

    if args.workers is not None and args.workers < 1:
        sys.stderr.write(f"emqa: error: --workers must be at least 1, not {args.workers}\n")
        return 2
    try:
        recipe = load_recipe(args.recipe)
        device = getattr(args, "device", "cpu")
        record = run_recipe(recipe, args.out, args.work, say, restart=args.restart,
                            device=device, workers=args.workers)  # fmt: skip
    except RecipeError as e:
        sys.stderr.write(f"emqa: error: {e}\n")
        return 2
    print(json.dumps(record))
    return 0
