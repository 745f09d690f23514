"""Answer masks without their specks: connected components under K cells dropped, on val.

    python3 docs/experiments/probe_specks.py WEIGHTS TOUR.mcap [TOUR.mcap ...]

Ingests each tour once, answers every question with Ours+temporal and Ours as `emqa eval`'s
reference path does (`_topdown_outputs`: decoder prior and instance timing included) at their
calibrated thresholds, then drops the mask's 8-connected components smaller than K cells
before scoring. Prints the mean top-down IoU (all, by type) for each K, percent.
"""

from __future__ import annotations

import sys

import cv2
import numpy as np
import torch

from models._evalmodels import Method, load_models
from models.evaluate import EvalConfig, _channels_last, _ingest_tour, _Timer, _topdown_outputs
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
        gobs = gt.observed_map.astype(bool)
        got = _topdown_outputs(ing, models, list(METHODS), cfg, timer)  # as `emqa eval`
        for m in METHODS:
            probs, thr = got[m].values, got[m].threshold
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
