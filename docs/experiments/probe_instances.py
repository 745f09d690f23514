"""How well the instance timing picks the asked instance on first / last questions.

    python3 docs/experiments/probe_instances.py WEIGHTS OUT.json TOUR.mcap [TOUR.mcap ...]

For each tour: ingest it once with the weights' shared memory (as `emqa eval` does), answer
every first / last question with Ours+temporal's LingUNet and decoder prior but *without* the
instance timing, and list the decoded map's instances of the asked category
(`models.instances.instance_times`) with what a rule could choose by: size, when they were
seen (the memory's time bins; and, recorded on the side while ingesting, each cell's first and
last observing frame, which the memory does not keep), and the head's answers on them (mean
probability, answer mass). Then it scores, at the head's calibrated threshold, each rule that
keeps one instance and cuts the answers on the category's other instances: by time alone (the
rule without the answer-mass filter), with a confidence filter (mean probability at least a fraction
of the best candidate's, or answer mass at least a fraction of the largest), and an oracle that
keeps the instance whose answer overlaps the true one best. Prints the mean top-down IoU of
each in percent, over the first / last questions, and writes the candidates to OUT.json.
"""

from __future__ import annotations

import itertools
import json
import sys
from pathlib import Path

import numpy as np
import torch

import models.memory as memory
from lab._evalmodels import Method, load_models
from lab.ingest import EvalConfig, _channels_last, _ingest_tour, _Timer
from lab.metrics import mask_scores, to_grid
from lab.outputs import _topdown_outputs, set_timing_weight
from models.instances import instance_times
from models.question import QuestionType, parse_question
from storage.conventions import category_id

FRACTIONS = (0.05, 0.1)  # of an instance's cells: its first / last frame read per cell
_SEEN: list[tuple[np.ndarray, np.ndarray, np.ndarray]] = []  # (frame, world row, world col)


def _record(record):
    """`SceneMemory.record`, also noting every (frame, cell) it observes in world cells."""

    def wrapped(self, proj, features):
        g = self.geom
        r0, c0 = round(g.origin_y / g.cell_m), round(g.origin_x / g.cell_m)
        cell = proj.cell.numpy()
        _SEEN.append(((proj.frame + self.n_frames).numpy(), cell // g.cols + r0,
                      cell % g.cols + c0))  # fmt: skip
        return record(self, proj, features)

    return wrapped


def _per_cell_frames(state) -> tuple[np.ndarray, np.ndarray]:
    """(rows*cols,) each cell's first and last observing frame (-1 / 2**30 where never)."""
    g = state.geom
    f, r, c = (np.concatenate(x) for x in zip(*_SEEN, strict=True))
    flat = (r - round(g.origin_y / g.cell_m)) * g.cols + (c - round(g.origin_x / g.cell_m))
    first = np.full(g.rows * g.cols, 1 << 30)
    last = np.full(g.rows * g.cols, -1)
    np.minimum.at(first, flat, f)
    np.maximum.at(last, flat, f)
    return first, last


@torch.no_grad()
def candidates(weights: str, tours: list[str]) -> list[dict]:
    """Per first / last question its type, the IoU without any timing, and its candidates."""
    memory.SceneMemory.record = _record(memory.SceneMemory.record)
    models = load_models(weights)
    _channels_last(models)
    m = Method.OURS_TEMPORAL
    thr = models.thresholds[m]
    set_timing_weight(models.heads[m], 0.0)  # the answers without the timing
    cfg, timer = EvalConfig(), _Timer()
    out: list[dict] = []
    for path in tours:
        _SEEN.clear()
        ing = _ingest_tour(path, models, [m], cfg, timer)
        if ing is None:
            continue
        state, gt = ing.state, ing.gt
        g, t = state.geom, state.temporal
        first_c, last_c = _per_cell_frames(state)
        observed = state.observed_map()
        mm = models.ingest.memory_model
        decoded = mm.class_probs(mm.decoder_input(state), observed)
        labels = (decoded[0].argmax(0) * observed).numpy()
        probs = _topdown_outputs(ing, models, [m], cfg, timer)[m].values  # (Q, R, Cc)
        bits = t.bits.reshape(g.rows, g.cols, -1)
        gobs = gt.observed_map.astype(bool)
        for i, text in enumerate(ing.texts):
            kind = parse_question(text).type
            if kind is QuestionType.SPATIAL:
                continue
            truth = np.isin(gt.instance_map, ing.answers[i]) & gobs
            mask = labels == category_id(parse_question(text).category)
            p = probs[i].numpy()
            ans = p >= thr

            def iou(keep, ans=ans, mask=mask, truth=truth, grids=(g, gt.geom), gobs=gobs):
                pred = ans if keep is None else ans & (~mask | keep)
                return mask_scores(to_grid(pred[None], *grids)[0] & gobs, truth, gobs).iou

            lab, sizes, first, last = instance_times(mask, bits, t.shift, t.n_frames)
            q = {"tour": ing.label, "type": kind.value, "none": iou(None),
                 "n_frames": int(t.n_frames), "cands": []}  # fmt: skip
            for j in np.nonzero(sizes >= 50)[0]:
                on = lab == j + 1
                cells = np.nonzero(on.reshape(-1))[0]
                d = {"size": int(sizes[j]), "iou": iou(on), "first": int(first[j]),
                     "last": int(last[j]), "aprob": float(p[on].mean()),
                     "mass": float(p[on].sum())}  # fmt: skip
                fs, ls = np.sort(first_c[cells]), np.sort(last_c[cells])[::-1]
                for frac in FRACTIONS:
                    k = min(len(cells), int(frac * sizes[j]) + 1) - 1
                    d[f"first@{frac}"], d[f"last@{frac}"] = int(fs[k]), int(ls[k])
                q["cands"].append(d)
            out.append(q)
        print(ing.label, len(out), "questions", flush=True)
    return out


def rule_iou(qs: list[dict], min_cells: int, when: str, conf: str, ratio: float) -> float:
    """Mean IoU (percent) when each question keeps the instance the rule picks: among the
    candidates (at least ``min_cells``, passing the confidence filter ``conf`` at ``ratio``)
    the one seen last (first), ties to the higher mean probability."""
    got = []
    for q in qs:
        cands = [c for c in q["cands"] if c["size"] >= min_cells]
        if not cands:
            got.append(q["none"])
            continue
        if conf != "none":
            key = "aprob" if conf == "mean" else "mass"
            top = max(c[key] for c in cands)
            cands = [c for c in cands if c[key] >= ratio * top] or cands
        f, la = ("first", "last") if when == "bins" else (f"first@{when}", f"last@{when}")
        if q["type"] == "last":
            best = max(cands, key=lambda c: (c[la], c["aprob"]))
        else:
            best = max(cands, key=lambda c: (-c[f], c["aprob"]))
        got.append(best["iou"])
    return round(100 * float(np.mean(got)), 2)


def main(weights: str, out: str, tours: list[str]) -> None:
    qs = candidates(weights, tours)
    oracle = [max([c["iou"] for c in q["cands"] if c["size"] >= 200] or [q["none"]]) for q in qs]
    table = {"questions": len(qs), "none": round(100 * float(np.mean([q["none"] for q in qs])), 2),
             "oracle": round(100 * float(np.mean(oracle)), 2), "rules": {}}  # fmt: skip
    filters = [("none", 0.0), *(("mean", r) for r in (0.6, 0.7, 0.8)),
               *(("mass", r) for r in (0.05, 0.1, 0.2))]  # fmt: skip
    for min_cells, when, (conf, r) in itertools.product(
        (100, 200, 400), ("bins", *map(str, FRACTIONS)), filters
    ):
        name = f"min {min_cells}, times {when}, filter {conf} {r:g}"
        table["rules"][name] = rule_iou(qs, min_cells, when, conf, r)
    print(json.dumps(table, indent=1))
    Path(out).write_text(json.dumps({"table": table, "questions": qs}, indent=1))


if __name__ == "__main__":
    main(sys.argv[1], sys.argv[2], sys.argv[3:])
