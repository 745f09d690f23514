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

from service._allocator import tune_allocator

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


def _cmd_sim_dataset(args: argparse.Namespace) -> int:
    from sim.world import WorldConfig, write_tour

    if not 0.0 <= args.model_variety < 0.5:
        sys.stderr.write(f"emqa: error: --model-variety must be in [0, 0.5), not "
                         f"{args.model_variety}\n")  # fmt: skip
        return 2
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    cfg = WorldConfig(width=args.width, height=args.height, model_variety=args.model_variety)
    for k in range(args.houses):
        seed = args.seed_base + k
        path = out / f"{args.split}-{seed:05d}.mcap"
        if path.exists() and not args.overwrite:
            sys.stderr.write(f"{path} exists, kept\n")
            continue
        tmp = path.with_suffix(".mcap.tmp")
        summary = write_tour(
            seed,
            tmp,
            args.split,
            cfg,
            args.max_frames,
            _Progress(f"{args.split} {seed} ({k + 1}/{args.houses})"),
        )
        tmp.rename(path)
        summary["path"] = str(path)
        print(json.dumps(summary), flush=True)
    return 0


def _cmd_sim_pictures(args: argparse.Namespace) -> int:
    from sim.pictures import make_pictures

    paths = make_pictures(args.seed, Path(args.out_dir), args.split)
    print(json.dumps({"written": [str(p) for p in paths]}))
    return 0


def _cmd_bench_sim(args: argparse.Namespace) -> int:
    from sim.bench import bench_render

    result = bench_render(
        seeds=args.seeds, frames=args.frames, width=args.width, height=args.height
    )
    print(json.dumps(result))
    if args.json:
        Path(args.json).write_text(json.dumps(result, indent=2) + "\n")
    return 0


def _cmd_bench(args: argparse.Namespace) -> int:
    from models.pipeline import Pipeline
    from service.bench import run_bench, summary_table, to_json, write_plots
    from service.settings import DEFAULT_WEIGHTS_DIR

    wdir = Path(args.weights_dir) if args.weights_dir else DEFAULT_WEIGHTS_DIR
    if not (wdir / "pipeline.json").is_file():
        sys.stderr.write(f"emqa: error: no weights in {wdir} (pipeline.json); train or pass "
                         "--weights-dir\n")  # fmt: skip
        return 2

    def say(msg: str) -> None:
        sys.stderr.write(f"bench: {msg}\n")
        sys.stderr.flush()

    result = run_bench(Pipeline.from_dir(wdir), wdir, args.quick, say)
    if args.plots:
        for p in write_plots(result, Path(args.plots)):
            say(f"wrote {p}")
    print(summary_table(result))
    if args.json:
        Path(args.json).write_text(to_json(result) + "\n")
    return 0


def _cmd_calibrate(args: argparse.Namespace) -> int:
    import tempfile

    from models.evaluate import (
        calibrate,
        tour_files,
        write_class_weights,
        write_prior_weights,
        write_spatial_prior,
        write_thresholds,
        write_timing_weight,
    )

    weights = Path(args.weights) if args.weights else Path(__file__).parents[1] / "weights"
    with tempfile.TemporaryDirectory(prefix="emqa-cal-") as tmp:
        cache = Path(args.cache) if args.cache else Path(tmp)
        progress = _Progresses()
        tours = tour_files(args.split, args.houses, args.seed_base, cache, args.max_frames,
                           progress=progress)  # fmt: skip
        result = calibrate(tours, weights, progress=progress,
                           class_weights=not args.no_class_weights,
                           spatial_prior=args.spatial_prior)  # fmt: skip
    print(json.dumps(result, indent=1))
    if args.write:
        write_thresholds(weights, result["best"], result.get("best_egocentric"))
        write_prior_weights(weights, result.get("best_blend", {}))
        write_timing_weight(weights, result.get("best_timing", {}))
        write_class_weights(weights, result.get("class_weights"))
        write_spatial_prior(weights, result.get("spatial_prior"))
        sys.stderr.write(f"wrote the thresholds (decoder-prior, timing and class weights, "
                         f"spatial prior) to {weights}\n")  # fmt: skip
    return 0


def _cmd_train(args: argparse.Namespace) -> int:
    from models.pose_noise import PoseNoise
    from models.train import STAGES, train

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
                   encoder_lr=args.encoder_lr)  # fmt: skip
    print(json.dumps(record))
    return 0


class _Progresses:
    """`_Progress` bars by label, for library calls reporting ``(label, done, total)``."""

    def __init__(self) -> None:
        self.bars: dict[str, _Progress] = {}

    def __call__(self, label: str, done: int, total: int) -> None:
        self.bars.setdefault(label, _Progress(label))(done, total)


def _cmd_eval(args: argparse.Namespace) -> int:
    import tempfile

    from models.evaluate import EvalConfig, evaluate, format_table, tour_files
    from models.pose_noise import PoseNoise

    for flag, t in (("--threshold", args.threshold),
                    ("--egocentric-threshold", args.egocentric_threshold)):  # fmt: skip
        if t is not None and not 0.0 < t < 1.0:
            sys.stderr.write(f"emqa: error: {flag} is a probability in (0, 1), not {t}\n")
            return 2
    weights = Path(args.weights) if args.weights else Path(__file__).parents[1] / "weights"
    progress = _Progresses()
    with tempfile.TemporaryDirectory(prefix="emqa-eval-") as tmp:
        cache = Path(args.cache) if args.cache else Path(tmp)
        tours = tour_files(args.split, args.houses, args.seed_base, cache, args.max_frames,
                           progress=progress)  # fmt: skip
        result = evaluate(tours, None if args.random_init else weights,
                          random_init=args.random_init, methods=args.methods,
                          config=EvalConfig(pose_noise=str(PoseNoise.parse(args.pose_noise)),
                                            fast=args.fast, threshold=args.threshold,
                                            egocentric_threshold=args.egocentric_threshold),
                          progress=progress)  # fmt: skip
    result["args"] = {k: v for k, v in vars(args).items() if k != "func"}
    print(format_table(result))
    if args.json:
        Path(args.json).write_text(json.dumps(result, indent=2, allow_nan=False) + "\n")
    return 0


def _cmd_ceilings(args: argparse.Namespace) -> int:
    import tempfile

    from models.ceilings import format_ceilings, summarise, tour_ceilings
    from models.evaluate import tour_files

    with tempfile.TemporaryDirectory(prefix="emqa-ceilings-") as tmp:
        cache = Path(args.cache) if args.cache else Path(tmp)
        tours = tour_files(args.split, args.houses, args.seed_base, cache, args.max_frames,
                           progress=_Progresses())  # fmt: skip
        summary = summarise([tour_ceilings(t) for t in tours])
    print(format_ceilings(summary))
    if args.json:
        out = {"houses": args.houses, "split": args.split, "seed_base": args.seed_base,
               "max_frames": args.max_frames, "ceilings": summary}  # fmt: skip
        Path(args.json).write_text(json.dumps(out, indent=2) + "\n")
    return 0


def _cmd_serve(args: argparse.Namespace) -> int:
    import uvicorn

    from service._http import header_timeout_protocol
    from service.app import create_app
    from service.settings import DEFAULT_WEIGHTS_DIR, ModelPreset, Settings

    settings = Settings(
        data_dir=Path(args.data_dir),
        weights_dir=Path(args.weights_dir) if args.weights_dir else DEFAULT_WEIGHTS_DIR,
        random_init_preset=ModelPreset(args.random_init_preset),
        answer_threshold=args.answer_threshold,
        egocentric_threshold=args.egocentric_threshold,
        max_part_bytes=args.max_part_mb << 20,
        keys_file=Path(args.keys_file) if args.keys_file else None,
        header_timeout_s=args.header_timeout_s,
        max_pending_asks=args.max_pending_asks,
        switch_interval_ms=args.switch_interval_ms,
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


def _cmd_reliability(args: argparse.Namespace) -> int:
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


def _cmd_import_tum(args: argparse.Namespace) -> int:
    from dataclasses import asdict

    from storage.tum import TumOptions, import_tum, parse_camera

    opts = TumOptions(camera=parse_camera(args.camera), every=args.every,
                      blur_threshold=args.blur_threshold, max_dt=args.max_dt,
                      erode_px=args.erode_px, up=args.up)  # fmt: skip
    out = Path(args.out)
    tmp = out.with_name(f".{out.name}.tmp")
    try:
        summary = import_tum(args.dir, tmp, opts, _Progress(f"tum {Path(args.dir).name}"))
        if not summary.kept:
            sys.stderr.write(f"emqa: error: {summary.notes[0]}\n")
            print(json.dumps(asdict(summary)))
            return 1
        tmp.replace(out)
    finally:
        tmp.unlink(missing_ok=True)
    print(json.dumps({**asdict(summary), "out": str(out)}))
    return 0


def _cmd_import_mcap(args: argparse.Namespace) -> int:
    """Another tool's MCAP recording, read as the ingest reads it, written as our own tour."""
    from storage.exceptions import InvalidTour
    from storage.sources import SourceOptions, Up
    from storage.tourfile import ColorFormat, TourWriter, read_frames
    from storage.tours import scan_part

    opts = SourceOptions(color_topic=args.color_topic, depth_topic=args.depth_topic,
                         calibration_topic=args.calibration_topic, pose_topic=args.pose_topic,
                         camera_frame=args.camera_frame, up=Up(args.up))  # fmt: skip
    src, out = Path(args.file), Path(args.out)
    tmp = out.with_name(f".{out.name}.tmp")
    try:
        gap = max(args.max_pose_gap, args.max_dt)
        scan = scan_part(src, tolerance_s=args.max_dt, max_pose_gap_s=gap, source=opts)
        assert scan.roles is not None
        progress = _Progress(f"mcap {src.name}")
        with TourWriter(tmp, color_format=ColorFormat.PNG, depth_encoding="32FC1") as w:
            frames = read_frames(src, tolerance_s=args.max_dt, max_pose_gap_s=gap,
                                 roles=scan.roles)  # fmt: skip
            for i, frame in enumerate(frames):
                frame.index = i
                w.write_frame(frame)
                progress(i + 1, len(scan.stamps_ns))
        tmp.replace(out)
    except InvalidTour as e:
        sys.stderr.write(f"emqa: error: {src}: {e.reason}\n")
        return 1
    finally:
        tmp.unlink(missing_ok=True)
    r = scan.roles
    print(json.dumps({"frames": len(scan.stamps_ns), "color": r.color, "depth": r.depth,
                      "calibration": r.calibration, "poses": [*r.poses, *r.static],
                      "camera_frame": r.camera_frame, "up": r.up.value,
                      "up_rotation": list(r.up_rotation), "out": str(out)}))  # fmt: skip
    return 0


def _cmd_keys_add(args: argparse.Namespace) -> int:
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


def _cmd_export(args: argparse.Namespace) -> int:
    """The export of GET /tours/{id}/export.mcap, offline, from a data folder."""
    from models.question import QuestionError, parse_question
    from service.context import ServiceContext
    from service.errors import MemoryEmpty
    from service.settings import DEFAULT_WEIGHTS_DIR, Settings
    from storage.exceptions import TourNotFound

    if not (Path(args.data_dir) / "index.sqlite3").exists():
        sys.stderr.write(f"emqa: error: {args.data_dir} holds no emqa data (no index.sqlite3)\n")
        return 2
    settings = Settings(
        data_dir=Path(args.data_dir),
        weights_dir=Path(args.weights_dir) if args.weights_dir else DEFAULT_WEIGHTS_DIR,
    )
    ctx = ServiceContext(settings)
    out = Path(args.out)
    tmp = out.with_name(f".{out.name}.tmp")
    try:
        ctx.start(recover_folder=False)  # a server may be running on the same folder
        ctx.complete_snapshot(args.tour)
        for q in args.question or []:
            parse_question(q)
            ctx.store.record_question(args.tour, q)
        with open(tmp, "wb") as f:
            ctx.export(args.tour, f, max_mask_frames=args.max_mask_frames)
        tmp.replace(out)
        questions = ctx.store.questions(args.tour)
    except (TourNotFound, MemoryEmpty, QuestionError) as exc:
        sys.stderr.write(f"emqa: error: {exc}\n")
        return 2
    finally:
        tmp.unlink(missing_ok=True)
        ctx.close()
    print(
        json.dumps(
            {
                "tour": args.tour,
                "out": str(out),
                "bytes": out.stat().st_size,
                "questions": questions,
            }
        )
    )
    return 0


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="emqa", description="Episodic Memory Question Answering.")
    p.add_argument("-v", "--verbose", action="store_true", help="log debug messages")
    sub = p.add_subparsers(dest="command", required=True)

    serve = sub.add_parser("serve", help="run the HTTP service")
    serve.add_argument("--host", default="127.0.0.1")
    serve.add_argument("--port", type=int, default=8000)
    serve.add_argument("--data-dir", default="data", help="where tours and memories are kept")
    serve.add_argument(
        "--weights-dir", default=None, help="trained weights (default: the repository's weights/)"
    )
    serve.add_argument(
        "--random-init-preset",
        choices=("default", "tiny"),
        default="default",
        help="model sizes when there are no weights (tiny: tests)",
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
    serve.set_defaults(func=_cmd_serve)

    imp = sub.add_parser("import", help="real recordings to tours").add_subparsers(
        dest="importer", required=True
    )
    tum = imp.add_parser("tum", help="a TUM RGB-D sequence folder (the paper's preprocessing)")
    tum.add_argument("dir", help="the folder with rgb.txt, depth.txt, groundtruth.txt")
    tum.add_argument("--out", required=True, help="output .mcap")
    tum.add_argument("--camera", default="fr1", help="fr1 | fr2 | fr3 | FX,FY,CX,CY")
    tum.add_argument("--every", type=int, default=10, help="keep every n-th frame")
    tum.add_argument(
        "--blur-threshold",
        type=float,
        default=100.0,
        help="drop frames whose variance of the Laplacian is below this",
    )
    tum.add_argument("--max-dt", type=float, default=0.02, help="colour-depth association, s")
    tum.add_argument("--erode-px", type=int, default=20, help="erode valid depth by this disc")
    tum.add_argument(
        "--up",
        choices=("z", "y", "-y", "auto"),
        default="z",
        help="the world's up axis (auto: from the cameras' mean down direction)",
    )
    tum.set_defaults(func=_cmd_import_tum)
    mc = imp.add_parser("mcap", help="another tool's MCAP (Foxglove schemas, ROS 2) as a tour, "
                        "read and checked as the ingest does")  # fmt: skip
    mc.add_argument("file", help="the recording (.mcap)")
    mc.add_argument("--out", required=True, help="output .mcap (png colour, 32FC1 depth)")
    for opt in ("color-topic", "depth-topic", "calibration-topic", "pose-topic", "camera-frame"):
        mc.add_argument(f"--{opt}", default=None, help="as the ingest's query parameter")
    mc.add_argument("--up", choices=("z", "y", "-y", "auto"), default="z",
                    help="the world's up axis (auto: cameras and the floor plane)")  # fmt: skip
    mc.add_argument("--max-dt", type=float, default=0.02, help="colour-depth association, s")
    mc.add_argument(
        "--max-pose-gap",
        type=float,
        default=0.1,
        help="interpolate poses between neighbours this far apart at most, s",
    )
    mc.set_defaults(func=_cmd_import_mcap)

    keys = sub.add_parser("keys", help="API keys of tenants").add_subparsers(
        dest="keys", required=True
    )
    ka = keys.add_parser("add", help="add a tenant with a new key (printed once)")
    ka.add_argument("--file", required=True, help="the keys file (created if missing)")
    ka.add_argument("--tenant", required=True, help="tenant name: a-z, 0-9, '-', '_'")
    ka.add_argument("--max-tours", type=int, default=None)
    ka.add_argument("--max-gb", type=float, default=None, help="stored parts, GiB")
    ka.add_argument("--rps", type=float, default=None, help="requests per second")
    ka.add_argument("--burst", type=int, default=None, help="requests at once")
    ka.set_defaults(func=_cmd_keys_add)

    ex = sub.add_parser("export", help="a tour and what emqa made of it, as MCAP for Foxglove")
    ex.add_argument("--data-dir", default="data", help="the service's data folder")
    ex.add_argument("--tour", required=True, help="tour id")
    ex.add_argument("--out", required=True, help="output .mcap path")
    ex.add_argument("--weights-dir", default=None, help="weights (default: the shipped ones)")
    ex.add_argument("--question", action="append", help="also answer this (repeatable)")
    ex.add_argument(
        "--max-mask-frames",
        type=int,
        default=200,
        help="egocentric masks on at most this many frames per question",
    )
    ex.set_defaults(func=_cmd_export)

    sim = sub.add_parser("sim", help="the synthetic world").add_subparsers(
        dest="sim", required=True
    )
    tour = sim.add_parser("tour", help="write one house's tour with ground truth as MCAP")
    tour.add_argument("--seed", type=int, required=True)
    tour.add_argument("--out", required=True, help="output .mcap path")
    tour.add_argument("--split", choices=("train", "val", "test"), default="train")
    tour.add_argument("--width", type=int, default=320)
    tour.add_argument("--height", type=int, default=240)
    tour.add_argument("--max-frames", type=int, default=None)
    tour.set_defaults(func=_cmd_sim_tour)
    ds = sim.add_parser("dataset", help="write many houses' tours (seeds seed-base, +1, ...)")
    ds.add_argument("--split", choices=("train", "val", "test"), default="train")
    ds.add_argument("--houses", type=int, required=True)
    ds.add_argument("--seed-base", type=int, default=0)
    ds.add_argument("--out", required=True, help="output folder")
    ds.add_argument("--width", type=int, default=320)
    ds.add_argument("--height", type=int, default=240)
    ds.add_argument("--max-frames", type=int, default=None)
    ds.add_argument(
        "--model-variety",
        type=float,
        default=0.0,
        help="each placed model stretched per axis within 1 +- V and its colours scaled per "
        "channel within 1 +- 2V (training data; default 0: the catalog models as they are)",
    )
    ds.add_argument("--overwrite", action="store_true")
    ds.set_defaults(func=_cmd_sim_dataset)
    pics = sim.add_parser("pictures", help="frames and a ground-truth map with the tour, as PNG")
    pics.add_argument("--seed", type=int, default=1)
    pics.add_argument("--split", choices=("train", "val", "test"), default="train")
    pics.add_argument("--out-dir", default="docs/img")
    pics.set_defaults(func=_cmd_sim_pictures)

    tr = sub.add_parser("train", help="train the models from generated tours, stage by stage")
    tr.add_argument("--data", required=True, help="folder with train/ and val/ tours (.mcap)")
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
    tr.set_defaults(func=_cmd_train)

    ev = sub.add_parser("eval", help="Table 1: every method on generated held-out houses")
    ev.add_argument("--split", choices=("train", "val", "test"), default="test")
    ev.add_argument("--houses", type=int, required=True)
    ev.add_argument("--seed-base", type=int, default=1000)
    ev.add_argument("--max-frames", type=int, default=None, help="cut each tour here")
    ev.add_argument("--weights", default=None, help="weights folder (default: the repo's weights/)")
    ev.add_argument("--random-init", action="store_true", help="untrained modules (timing, tests)")
    ev.add_argument("--methods", nargs="+", default=None, help="only these (default: all)",
                    choices=("LangOnly", "EgoSemSeg", "SMNetDecoder", "EgoBuffer-Avg",
                             "EgoBuffer-GRU", "EgoBuffer-Attn", "Ours",
                             "Ours+temporal"))  # fmt: skip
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
    ev.set_defaults(func=_cmd_eval)

    ce = sub.add_parser("ceilings", help="what perfect semantics would score (models/ceilings.py)")
    ce.add_argument("--split", choices=("train", "val", "test"), default="test")
    ce.add_argument("--houses", type=int, required=True)
    ce.add_argument("--seed-base", type=int, default=1000)
    ce.add_argument("--max-frames", type=int, default=None, help="cut each tour here")
    ce.add_argument("--cache", default=None, help="keep / reuse the tours here (default: temp)")
    ce.add_argument("--json", default=None, help="also write the result here")
    ce.set_defaults(func=_cmd_ceilings)

    cal = sub.add_parser(
        "calibrate",
        help="answer thresholds (top-down and egocentric), decoder-prior, timing and class "
        "weights from val tours",
    )
    cal.add_argument("--split", choices=("train", "val", "test"), default="val")
    cal.add_argument("--houses", type=int, default=2)
    cal.add_argument("--seed-base", type=int, default=500)
    cal.add_argument("--max-frames", type=int, default=800)
    cal.add_argument("--weights", default=None, help="weights folder (default: the repo's)")
    cal.add_argument("--cache", default=None, help="keep / reuse the tours here")
    cal.add_argument("--write", action="store_true", help="store the best with the weights")
    cal.add_argument(
        "--no-class-weights",
        action="store_true",
        help="do not fit the answer map's class weights (keep those stored)",
    )
    cal.add_argument(
        "--spatial-prior",
        action="store_true",
        help="also fit the decoder prior's multiple on spatial questions (not shipped: it did "
        "not carry over to held-out houses, docs/models.md)",
    )
    cal.set_defaults(func=_cmd_calibrate)

    rp = sub.add_parser("reliability", help="the reliability suite (docs/reliability.md)")
    rp.add_argument("--quick", action="store_true", help="CI sizes (about a minute)")
    rp.add_argument("--json", default=None, help="also write the figures here")
    rp.add_argument("--parts", nargs="+", choices=("crash", "files", "api", "load", "slow"),
                    help="only these parts (default: all)")  # fmt: skip
    rp.add_argument("--work", default=None, help="keep data and server logs here")
    rp.set_defaults(func=_cmd_reliability)

    bp = sub.add_parser("bench", help="ingest and ask speed, memory size (and: bench sim)")
    bp.add_argument("--quick", action="store_true", help="a small run, about a minute")
    bp.add_argument("--json", default=None, help="also write the result here")
    bp.add_argument("--plots", default=None, help="write the two plots (PNG) to this folder")
    bp.add_argument("--weights-dir", default=None, help="weights (default: the shipped ones)")
    bp.set_defaults(func=_cmd_bench)
    bench = bp.add_subparsers(dest="bench", required=False)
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


if __name__ == "__main__":
    sys.exit(main())
