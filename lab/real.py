"""The real check set and its score (`emqa eval real`).

Two real TUM RGB-D recordings (Sturm et al. 2012, CC BY 4.0; the frames stay in
``../shared/real/``) with hand-traced ground truth in ``lab/realcheck/`` (how it was made: its
README): top-down polygons in the recording's world frame (metres, +z up, the motion capture's)
and egocentric polygons on some frames. They are the development set for real data: compare
designs on them, never train on them or fit a threshold, weight or prior to them.

Each sequence is imported as ``emqa import tum DIR --camera CAM --every 1 --up z`` does and its
memory built and asked through the service's own code (`ServiceContext`: `append_part`, the
ingest workers, `ask` with egocentric frames). The questions: "where did you see the X?" for
every labelled category, and "where did you first / last see the X?" where the category has
several instances seen. An instance is seen at a frame when the frame observes more than 10% of
its cells (the paper's rule, Sec. 3); first / last: the instance seen earliest / latest.

Scores (`lab.metrics.mask_scores`): top-down IoU, precision and recall of the answer's mask
against the answer instances' polygons, both on the cells the memory observed; egocentric IoU
of the answer's mask on each labelled frame showing an answer instance (at least
``MIN_EGO_PIXELS``) against the frame's polygons of those instances, averaged over the frames.
"""

from __future__ import annotations

import base64
import json
import logging
import math
import tempfile
from collections.abc import Callable, Iterable
from dataclasses import asdict, dataclass
from pathlib import Path

import cv2
import numpy as np

from lab._ortho import polygon_mask
from lab.metrics import MaskScores, mask_scores
from models.projection import MAX_ABOVE_CAMERA_M
from storage.conventions import CATEGORIES, SEEN_FRACTION, MapGeometry, backproject
from storage.tourfile import TourFrame
from storage.tum import CAMERAS, TumOptions, import_tum

__all__ = [
    "CHECK_DIR",
    "SEQUENCES",
    "CheckSequence",
    "EgoLabel",
    "LabelledInstance",
    "QuestionResult",
    "RealReport",
    "default_real_dir",
    "ego_mask",
    "evaluate_real",
    "format_table",
    "import_options",
    "load_sequence",
    "seen_frames",
]

log = logging.getLogger(__name__)

CHECK_DIR = Path(__file__).resolve().parent / "realcheck"
SEQUENCES = ("tum_fr1_rpy_every3", "fr3_cabinet")
MIN_EGO_PIXELS = 50  # a labelled frame counts for a question when it shows this many answer px


@dataclass(frozen=True)
class LabelledInstance:
    """One object: its category, a prism over ``polygon_xy`` (N, 2) world metres from
    ``z_m[0]`` to ``z_m[1]``."""

    id: int
    category: str
    name: str
    z_m: tuple[float, float]
    polygon_xy: np.ndarray


@dataclass(frozen=True)
class EgoLabel:
    """The polygons (pixels (u, v), each (N, 2)) of the instances visible in one frame, which
    is the tour frame at ``stamp_ns`` (``index`` in the check set's import)."""

    index: int
    stamp_ns: int
    polygons: dict[int, list[np.ndarray]]


@dataclass(frozen=True)
class CheckSequence:
    name: str
    camera: str
    instances: tuple[LabelledInstance, ...]
    frames: tuple[EgoLabel, ...]

    def categories(self) -> list[str]:
        """The labelled categories in `CATEGORIES` order."""
        have = {i.category for i in self.instances}
        return [c for c in CATEGORIES if c in have]


def load_sequence(name: str, folder: Path = CHECK_DIR) -> CheckSequence:
    """The check set of one sequence (``folder/NAME.json``); ValueError naming a bad entry."""
    path = folder / f"{name}.json"
    if not path.is_file():
        raise ValueError(f"no check set for sequence {name!r} ({path} is missing); "
                         f"known: {', '.join(SEQUENCES)}")  # fmt: skip
    doc = json.loads(path.read_text())
    instances = []
    for d in doc["instances"]:
        if d["category"] not in CATEGORIES:
            raise ValueError(f"{path}: instance {d['id']}: unknown category {d['category']!r}")
        poly = np.asarray(d["polygon_xy"], np.float64)
        if poly.ndim != 2 or poly.shape[1] != 2 or len(poly) < 3:
            raise ValueError(f"{path}: instance {d['id']}: polygon_xy must be 3+ (x, y) points")
        z_m = (float(d["z_m"][0]), float(d["z_m"][1]))
        name = d.get("name", "")
        instances.append(LabelledInstance(int(d["id"]), d["category"], name, z_m, poly))
    ids = {i.id for i in instances}
    frames = []
    for f in doc.get("frames", []):
        polys: dict[int, list[np.ndarray]] = {}
        for m in f["masks"]:
            if m["instance"] not in ids:
                raise ValueError(f"{path}: frame {f['index']}: no instance {m['instance']}")
            polys[int(m["instance"])] = [np.asarray(p, np.float64) for p in m["polygons_uv"]]
        frames.append(EgoLabel(int(f["index"]), int(f["stamp_ns"]), polys))
    return CheckSequence(doc["sequence"], doc["camera"], tuple(instances), tuple(frames))


def default_real_dir() -> Path:
    """``shared/real`` beside the repository."""
    return Path(__file__).resolve().parents[2] / "shared" / "real"


def import_options(camera: str) -> TumOptions:
    """What ``emqa import tum --camera CAMERA --every 1 --up z`` uses."""
    return TumOptions(camera=CAMERAS[camera], every=1, up="z")


def ego_mask(label: EgoLabel, instances: Iterable[int], width: int, height: int) -> np.ndarray:
    """(height, width) bool: the pixels inside ``label``'s polygons of ``instances``."""
    m = np.zeros((height, width), np.uint8)
    for i in instances:
        for p in label.polygons.get(i, []):
            pts = np.round(p * 256).astype(np.int32)  # 8 bits of sub-pixel precision
            cv2.fillPoly(m, [pts], 1, cv2.LINE_8, 8)
    return m.astype(bool)


def seen_frames(
    frames: Iterable[TourFrame], seq: CheckSequence, geom: MapGeometry, step_px: int = 2,
    max_above_camera_m: float = MAX_ABOVE_CAMERA_M,
) -> dict[int, tuple[int, int]]:  # fmt: skip
    """Instance id -> (first, last) frame index at which a frame observes more than
    `SEEN_FRACTION` of its cells (every ``step_px``-th pixel lifted, as the memory's filters);
    instances never seen are left out."""
    masks = {i.id: polygon_mask([i.polygon_xy], geom) for i in seq.instances}
    seen: dict[int, list[int]] = {}
    for f in frames:
        d = f.depth_m[::step_px, ::step_px]
        pts = backproject(f.depth_m, f.intr, f.c2w)[::step_px, ::step_px]  # (h, w, 3)
        ok = (d > 0) & (pts[..., 2] <= f.c2w[2, 3] + max_above_camera_m)
        row, col = geom.cells_of(pts[..., 0][ok], pts[..., 1][ok])
        keep = geom.inside(row, col)
        observed = np.zeros((geom.rows, geom.cols), bool)
        observed[row[keep], col[keep]] = True
        for i, m in masks.items():
            n = int(m.sum())
            if n and (observed & m).sum() > SEEN_FRACTION * n:
                seen.setdefault(i, []).append(f.index)
    return {i: (min(t), max(t)) for i, t in seen.items()}


@dataclass(frozen=True)
class Question:
    text: str
    category: str
    kind: str  # "spatial", "first" or "last"
    instances: tuple[int, ...]


def questions(seq: CheckSequence, seen: dict[int, tuple[int, int]]) -> list[Question]:
    """The check set's questions for one sequence (see the module docstring)."""
    out = []
    for c in seq.categories():
        ids = [i.id for i in seq.instances if i.category == c and i.id in seen]
        if not ids:
            log.warning("%s: no %s seen by the 10%% rule; not asked", seq.name, c)
            continue
        out.append(Question(f"where did you see the {c}?", c, "spatial", tuple(ids)))
        if len(ids) > 1:
            first = min(ids, key=lambda i: (seen[i][0], i))
            last = max(ids, key=lambda i: (seen[i][1], -i))
            out.append(Question(f"where did you first see the {c}?", c, "first", (first,)))
            out.append(Question(f"where did you last see the {c}?", c, "last", (last,)))
    return out


@dataclass(frozen=True)
class QuestionResult:
    sequence: str
    question: str
    category: str
    kind: str
    instances: tuple[int, ...]
    topdown: MaskScores
    answer_m2: float
    truth_m2: float  # the answer instances' observed area
    egocentric: MaskScores | None  # mean over ``ego_frames``
    ego_frames: tuple[int, ...]


@dataclass(frozen=True)
class RealReport:
    model: str
    results: tuple[QuestionResult, ...]
    map_counts: dict[str, np.ndarray]  # category -> predicted classes' cell counts on it
    maps: dict[str, dict]  # sequence -> its memory's map geometry (`MapGeometry.to_dict`)

    def map_shares(self, top: int = 4) -> dict[str, dict[str, float]]:
        """Category -> the ``top`` classes the predicted map gives its observed cells, as
        shares of them (``void``: none of the categories)."""
        names = ("void", *CATEGORIES)
        out = {}
        for c, n in self.map_counts.items():
            total = max(int(n.sum()), 1)
            best = np.argsort(-n, kind="stable")[:top]
            out[c] = {names[k]: round(float(n[k]) / total, 3) for k in best if n[k]}
        return out

    def by_category(self) -> dict[str, dict[str, float | int | None]]:
        """Per category: the means over its questions (top-down IoU, precision, recall;
        egocentric IoU over the questions that have frames) and whether any answer overlaps
        it (``found``: recall > 0)."""
        out = {}
        for c in [c for c in CATEGORIES if any(r.category == c for r in self.results)]:
            rs = [r for r in self.results if r.category == c]
            ego = [r.egocentric.iou for r in rs if r.egocentric is not None]
            out[c] = {
                "iou": float(np.mean([r.topdown.iou for r in rs])),
                "precision": float(np.mean([r.topdown.precision for r in rs])),
                "recall": float(np.mean([r.topdown.recall for r in rs])),
                "ego_iou": float(np.mean(ego)) if ego else None,
                "found": any(r.topdown.recall > 0 for r in rs),
                "questions": len(rs),
            }
        return out

    def means(self) -> dict[str, float | None]:
        """The means over the categories of `by_category`."""
        cats = self.by_category().values()
        ego = [c["ego_iou"] for c in cats if c["ego_iou"] is not None]
        return {
            "iou": _mean([c["iou"] for c in cats]),
            "precision": _mean([c["precision"] for c in cats]),
            "recall": _mean([c["recall"] for c in cats]),
            "ego_iou": _mean(ego),
        }

    def to_json(self) -> dict:
        return {
            "model": self.model,
            "categories": self.by_category(),
            "mean": self.means(),
            "map_shares": self.map_shares(),
            "maps": self.maps,
            "questions": [
                {**asdict(r), "instances": list(r.instances), "ego_frames": list(r.ego_frames)}
                for r in self.results
            ],
        }


def _mean(values: list) -> float | None:
    return float(np.mean(values)) if values else None


def tour_frames(ctx, tour_id: str) -> Iterable[TourFrame]:
    """Every stored frame of a tour in ``ctx``'s store, in order."""
    for p in ctx.store.parts(tour_id):
        yield from ctx.store.iter_part_frames(tour_id, p.part)


def _decode(png_b64: str) -> np.ndarray:
    buf = np.frombuffer(base64.b64decode(png_b64), np.uint8)
    img = cv2.imdecode(buf, cv2.IMREAD_GRAYSCALE)
    if img is None:
        raise ValueError("an answer's mask is not a PNG")
    return np.asarray(img > 0)


def score_sequence(
    ctx, tour_id: str, seq: CheckSequence, on_answer=None,
    map_counts: dict[str, np.ndarray] | None = None,
) -> list[QuestionResult]:  # fmt: skip
    """Ask the sequence's questions of the tour's memory in ``ctx`` (a started
    `ServiceContext`) and score them; ``on_answer(question, response)`` sees every answer.
    ``map_counts``: category -> (classes,) cell counts of the predicted map's classes on the
    category's observed cells, added to."""
    from service.schemas import AskRequest, OutputSpace

    snap = ctx.complete_snapshot(tour_id)
    geom, observed = snap.state.geom, snap.state.observed_map().numpy().astype(bool)
    stamps = ctx.store.frame_stamps(tour_id, list(range(snap.frames)))
    index_of = {s: i for i, s in stamps.items()}
    labels = []
    for lab in seq.frames:
        if lab.stamp_ns not in index_of:
            raise ValueError(f"{seq.name}: labelled frame {lab.index} (stamp {lab.stamp_ns}) "
                             "is not in the imported tour")  # fmt: skip
        labels.append((index_of[lab.stamp_ns], lab))
    frames = ctx.store.read_frames_at(tour_id, [i for i, _ in labels])
    seen = seen_frames(tour_frames(ctx, tour_id), seq, geom)
    by_id = {i.id: i for i in seq.instances}
    classes = ctx.engine.semantic_map(snap.state)  # (rows, cols) the memory's predicted map
    for c in seq.categories():
        cells = polygon_mask([i.polygon_xy for i in seq.instances if i.category == c], geom)
        ids = classes[cells & observed].astype(np.int64)
        if map_counts is not None:
            counts = np.bincount(ids, minlength=len(CATEGORIES) + 1)
            map_counts[c] = map_counts.get(c, 0) + counts
    out = []
    for q in questions(seq, seen):
        resp = ctx.ask(tour_id, AskRequest(question=q.text, output=OutputSpace.EGOCENTRIC,
                                           frames=[i for i, _ in labels] or None))  # fmt: skip
        if on_answer is not None:
            on_answer(q, resp)
        pred = _decode(resp.topdown.png_base64)
        truth = polygon_mask([by_id[i].polygon_xy for i in q.instances], geom)
        ego_scores, ego_frames = [], []
        for (idx, lab), em in zip(labels, resp.egocentric or [], strict=True):
            f = frames[idx]
            g = ego_mask(lab, q.instances, f.intr.width, f.intr.height)
            if g.sum() < MIN_EGO_PIXELS:
                continue
            ego_scores.append(mask_scores(_decode(em.png_base64), g))
            ego_frames.append(idx)
        ego = None
        if ego_scores:
            ego = MaskScores(*(float(np.mean([getattr(s, k) for s in ego_scores]))
                               for k in ("iou", "precision", "recall")))  # fmt: skip
        cell2 = geom.cell_m**2
        out.append(QuestionResult(
            seq.name, q.text, q.category, q.kind, q.instances,
            mask_scores(pred, truth, observed), round(float((pred & observed).sum()) * cell2, 4),
            round(float((truth & observed).sum()) * cell2, 4), ego, tuple(ego_frames),
        ))  # fmt: skip
    return out


def evaluate_real(
    real_dir: Path, weights_dir: Path, sequences: Iterable[str] = SEQUENCES,
    work_dir: Path | None = None, say: Callable[[str], None] | None = None,
    on_answer: Callable | None = None, device: str = "cpu",
) -> RealReport:  # fmt: skip
    """Import, ingest and score each sequence (the module docstring); ``work_dir``: where the
    service's data folder goes (a temporary folder by default); ``device``: where the service's
    models run (`Settings.device`). ``on_answer(seq, ctx, tour_id,
    question, response)``: called with every answer (the pictures)."""
    from service.context import ServiceContext
    from service.settings import Settings

    seqs = [load_sequence(s) for s in sequences]
    for s in seqs:
        if not (real_dir / s.name).is_dir():
            raise FileNotFoundError(f"{real_dir / s.name} is missing: the real sequences "
                                    "are read from shared/real beside the repository "
                                    "(--real-dir)")  # fmt: skip
    with tempfile.TemporaryDirectory(dir=work_dir) as tmp:
        settings = Settings(data_dir=Path(tmp) / "data", weights_dir=weights_dir,
                            max_egocentric_frames=max([16, *(len(s.frames) for s in seqs)]),
                            ingest_nice=0, device=device)  # fmt: skip
        ctx = ServiceContext(settings)
        results: list[QuestionResult] = []
        counts: dict[str, np.ndarray] = {}
        maps: dict[str, dict] = {}
        try:
            ctx.start(recover_folder=False)
            for s in seqs:
                if say:
                    say(f"{s.name}: importing")
                mcap = Path(tmp) / f"{s.name}.mcap"
                summary = import_tum(real_dir / s.name, mcap, import_options(s.camera))
                if not summary.kept:
                    raise ValueError(f"{s.name}: no frame kept by the import")
                rec = ctx.store.create(s.name)
                ctx.append_part(rec.id, 1, mcap)
                if say:
                    say(f"{s.name}: {summary.kept} frames; building the memory")

                def seen_answer(q, resp, s=s, tour=rec.id):
                    if on_answer is not None:
                        on_answer(s, ctx, tour, q, resp)

                results += score_sequence(ctx, rec.id, s, seen_answer, counts)
                maps[s.name] = ctx.memories.snapshot(rec.id).state.geom.to_dict()
            model = ctx.engine.version
        finally:
            ctx.close()
    return RealReport(model, tuple(results), counts, maps)


def _f(v: float | None) -> str:
    return "    -" if v is None or (isinstance(v, float) and math.isnan(v)) else f"{v:5.3f}"


def format_table(report: RealReport) -> str:
    """The per-question and per-category tables (markdown)."""
    lines = [f"model {report.model}", "",
             "| sequence | question | IoU | precision | recall | answer m² | truth m² "
             "| ego IoU (frames) |", "|---|---|---|---|---|---|---|---|"]  # fmt: skip
    for r in report.results:
        ego = "-" if r.egocentric is None else f"{r.egocentric.iou:.3f} ({len(r.ego_frames)})"
        lines.append(f"| {r.sequence} | {r.question} | {_f(r.topdown.iou)} | "
                     f"{_f(r.topdown.precision)} | {_f(r.topdown.recall)} | {r.answer_m2:.2f} | "
                     f"{r.truth_m2:.2f} | {ego} |")  # fmt: skip
    lines += ["", "| category | questions | IoU | precision | recall | ego IoU | found |",
              "|---|---|---|---|---|---|---|"]  # fmt: skip
    for c, v in report.by_category().items():
        found = "yes" if v["found"] else "no"
        lines.append(f"| {c} | {v['questions']} | {_f(v['iou'])} | {_f(v['precision'])} | "
                     f"{_f(v['recall'])} | {_f(v['ego_iou'])} | {found} |")  # fmt: skip
    m = report.means()
    lines.append(f"| **mean** | | {_f(m['iou'])} | {_f(m['precision'])} | {_f(m['recall'])} | "
                 f"{_f(m['ego_iou'])} | |")  # fmt: skip
    lines += ["", "| category | the predicted map on its cells |", "|---|---|"]
    for c, shares in report.map_shares().items():
        lines.append(f"| {c} | " + ", ".join(f"{k} {v:.0%}" for k, v in shares.items()) + " |")
    return "\n".join(lines)
