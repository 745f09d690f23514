"""Why Ours+temporal misses first / last questions: each question's instance choice, classified.

    python3 docs/experiments/probe_timing_errors.py WEIGHTS CACHE_DIR TOUR.mcap ...

Uses `probe_class_evidence.py`'s cache of ingested tours. For each first / last question it
takes the instances the instance timing chooses among (`models.instances`: the asked category's
components of the decoded map, at least `MIN_INSTANCE_CELLS` cells and `instance_min_mass` of
the largest candidate's answer mass), matches each to the ground-truth instance most of its
cells fall on, and sorts the question into one of:
- ``right``: the chosen candidate is an answer instance (``right, tied``: others chosen with it);
- ``answer not decoded``: no component holds 20% of the answer's cells (the map missed it);
- ``answer filtered``: a component holds it but is too small or has too little answer mass;
- ``answer merged``: it is in a component whose majority is another object;
- ``chose a non-category blob``: the chosen candidate lies mostly on no instance of the category;
- ``chose another instance``: on another instance of the category (the timing itself erred);
- ``no candidate``: nothing of the category big enough in the decoded map.
Prints the counts (WEIGHTS' class weights, evidence share, threshold-free: only the choice).
"""

from __future__ import annotations

import collections
import sys
from pathlib import Path

import numpy as np
import torch

from lab._evalmodels import Method, load_models
from lab.ingest import _channels_last
from lab.metrics import to_grid
from lab.outputs import _map_input
from models.instances import MIN_INSTANCE_CELLS, instance_times
from models.lingunet import decoder_prior_logits
from models.question import QuestionType, parse_question, question_category_ids

sys.path.insert(0, str(Path(__file__).parent))
from probe_class_evidence import ingested

COVER = 0.2  # a component "holds" an instance when it covers this share of its cells


def classify(ing, head) -> collections.Counter:
    state, gt, texts = ing.state, ing.gt, ing.texts
    obs = state.observed_map()
    m = head.answer_map(state)  # the blend, class-weighted as the head answers
    cats = question_category_ids(texts)
    x = _map_input(head, state, state.temporal_map)
    q = ing.q_emb[Method.OURS_TEMPORAL]
    priors = head.answer_priors(decoder_prior_logits(m), texts)
    p0 = torch.cat([torch.sigmoid(head.lingunet.answer_batch(x, q[i : i + 4], priors[i : i + 4]))
                    for i in range(0, len(q), 4)]) * obs  # fmt: skip  # before the timing
    labels = (m[0].argmax(0) * obs).numpy()
    g, t = state.geom, state.temporal
    bits = t.bits.reshape(g.rows, g.cols, -1)
    out = collections.Counter()
    for i, text in enumerate(texts):
        kind = parse_question(text).type
        if kind is QuestionType.SPATIAL:
            continue
        qd = gt.questions[i]
        ans, cat_ids = set(qd["answer_instances"]), {int(k) for k in qd["seen"]}
        lab, sizes, first, last = instance_times(labels == int(cats[i]), bits, t.shift, t.n_frames)
        big = sizes >= MIN_INSTANCE_CELLS
        if big.any() and head.cfg.instance_min_mass > 0:
            on = lab > 0
            mass = np.bincount(lab[on] - 1, weights=p0[i].numpy()[on], minlength=len(sizes))
            big &= mass >= head.cfg.instance_min_mass * mass[big].max()
        if not big.any():
            out["no candidate"] += 1
            continue
        comps = [to_grid((lab == k + 1)[None], g, gt.geom)[0] for k in range(len(sizes))]

        def owner(c: np.ndarray) -> int:
            ids = gt.instance_map[c]
            ids = ids[ids > 0]
            return int(np.bincount(ids).argmax()) if ids.size else 0

        when = last if kind is QuestionType.LAST else first
        cand = np.nonzero(big)[0]
        best = when[cand].max() if kind is QuestionType.LAST else when[cand].min()
        chosen = [k for k in cand if when[k] == best]
        hit = [k for k in chosen if owner(comps[k]) in ans]
        truth = np.isin(gt.instance_map, list(ans))
        holders = [k for k in range(len(sizes)) if (comps[k] & truth).sum() >= COVER * truth.sum()]
        if hit:
            out["right" if len(chosen) == 1 else "right, tied"] += 1
        elif not holders:
            out["answer not decoded"] += 1
        elif not any(big[k] for k in holders):
            out["answer filtered"] += 1
        elif not any(owner(comps[k]) in ans for k in holders):
            out["answer merged"] += 1
        elif owner(comps[chosen[0]]) not in cat_ids:
            out["chose a non-category blob"] += 1
        else:
            out["chose another instance"] += 1
    return out


@torch.no_grad()
def main(weights: str, cache_dir: str, tours: list[str]) -> None:
    models = load_models(weights)
    _channels_last(models)
    head = models.heads[Method.OURS_TEMPORAL].set_fast(False)
    total = collections.Counter()
    for tour in map(Path, tours):
        got = classify(ingested(models, tour, Path(cache_dir)), head)
        total += got
        print(tour.name, dict(got), flush=True)
    n = sum(total.values())
    for k, v in total.most_common():
        print(f"{k}: {v} of {n} ({100 * v / n:.1f}%)")


if __name__ == "__main__":
    main(sys.argv[1], sys.argv[2], sys.argv[3:])
