"""Answer masks without their specks: connected components under K cells dropped, on val.

    python3 docs/experiments/probe_specks.py WEIGHTS TOUR.mcap [TOUR.mcap ...]

Ingests each tour once, answers every question with Ours+temporal and Ours as `emqa eval`'s
reference path does (decoder prior and instance timing included) at their calibrated
thresholds, then drops the mask's 8-connected components smaller than K cells before scoring.
Prints the mean top-down IoU (all, by type) for each K, percent.
"""

from __future__ import annotations

import functools
import sys

import cv2
import numpy as np
import torch

from models._evalmodels import Method, load_models
from models.evaluate import (
    EvalConfig,
    _answer_probs,
    _channels_last,
    _ingest_tour,
    _map_input,
    _Timer,
)
from models.lingunet import decoder_prior_logits
from models.metrics import mask_scores, to_grid
from models.question import parse_question

KS = (0, 10, 25, 50, 100, 200)
METHODS = (Method.OURS_TEMPORAL, Method.OURS)


@torch.no_grad()
def main(weights: str, tours: list[str]) -> None:
    models = load_models(weights)
    _channels_last(models)
    cfg, timer = EvalConfig(), _Timer()
    res = {m: {k: {"spatial": [], "first": [], "last": []} for k in KS} for m in METHODS}
    for path in tours:
        ing = _ingest_tour(path, models, list(METHODS), cfg, timer)
        if ing is None:
            continue
        state, gt = ing.state, ing.gt
        observed = state.observed_map()
        mm = models.ingest.memory_model
        decoded = mm.class_probs(mm.decoder_input(state), observed)
        labels = decoded[0].argmax(0) * observed
        gobs = gt.observed_map.astype(bool)
        temporal = functools.cache(state.temporal_map)
        for m in METHODS:
            head, thr = models.heads[m], models.thresholds[m]
            prior = head.answer_priors(decoder_prior_logits(decoded), ing.texts)
            timing = (functools.partial(head.timing_logits, state, ing.texts, labels, None)
                      if head.uses_timing else None)  # fmt: skip
            x = _map_input(head, state, temporal)
            probs = _answer_probs(head.lingunet, x, ing.q_emb[m], observed, cfg.question_batch,
                                  prior, timing)  # fmt: skip
            for i, text in enumerate(ing.texts):
                truth = np.isin(gt.instance_map, ing.answers[i]) & gobs
                ans = (probs[i] >= thr).numpy().astype(np.uint8)
                n, comp, stats, _ = cv2.connectedComponentsWithStats(ans, connectivity=8)
                for k in KS:
                    keep = np.zeros(n, bool)
                    keep[1:] = stats[1:, cv2.CC_STAT_AREA] >= k
                    pred = to_grid(keep[comp][None], state.geom, gt.geom)[0] & gobs
                    kind = parse_question(text).type.value
                    res[m][k][kind].append(mask_scores(pred, truth, gobs).iou)
        print(ing.label, flush=True)
    for m, r in res.items():
        for k in KS:
            every = [x for v in r[k].values() for x in v]
            types = {t: round(100 * float(np.mean(v)), 2) for t, v in r[k].items()}
            print(m.value, k, round(100 * float(np.mean(every)), 2), types)


if __name__ == "__main__":
    main(sys.argv[1], sys.argv[2:])
