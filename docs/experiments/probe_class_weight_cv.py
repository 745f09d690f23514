"""Two-fold cross-validation of `emqa calibrate`'s class-weight fit on val tours.

    python3 docs/experiments/probe_class_weight_cv.py WEIGHTS CACHE_DIR OUT.json TOUR.mcap ...

Uses `probe_class_evidence.py`'s cache of ingested tours. Splits the tours into two folds
(even and odd positions); for each search setting (the factors tried on a weight, the number
of passes) fits `lab.calibrate.fit_class_weights` on one fold and scores Ours+temporal on the
other, at the threshold the fit chose, against the same fold with no class weights at 0.3 (the
calibrated threshold before). WEIGHTS' own class weights are cleared first. Prints and writes,
per setting and fold: the fitted fold's IoU before and after, the held-out fold's IoU without
and with the weights, and the weights.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

import torch

from lab._evalmodels import Method, load_models
from lab.calibrate import _fit_ious, _fit_tour, fit_class_weights, set_class_weights
from lab.ingest import _channels_last

sys.path.insert(0, str(Path(__file__).parent))
from probe_class_evidence import ingested

THRESHOLDS = (0.05, 0.1, 0.2, 0.3, 0.4, 0.5)
SETTINGS = (((0.5, 0.7, 1.4, 2.0), 1), ((0.5, 0.7, 1.4, 2.0), 2), ((0.7, 1.4), 1))


@torch.no_grad()
def main(weights: str, cache_dir: str, out: str, tours: list[str]) -> None:
    models = load_models(weights)
    _channels_last(models)
    ot = Method.OURS_TEMPORAL
    head = models.heads[ot]
    set_class_weights(head, ())
    ings = [ingested(models, Path(t), Path(cache_dir)) for t in tours]
    for ing in ings:
        ing.state.cache.clear()
    parts = [_fit_tour(ing, head, ot) for ing in ings]
    even, odd = list(range(0, len(ings), 2)), list(range(1, len(ings), 2))
    result = []
    for factors, rounds in SETTINGS:
        for fit_on, held in ((even, odd), (odd, even)):
            fit = fit_class_weights([ings[k] for k in fit_on], models, ot, THRESHOLDS,
                                      factors, rounds)  # fmt: skip
            rest = [parts[k] for k in held]
            with_w = _fit_ious(rest, head, fit["class_weights"], THRESHOLDS)
            without = _fit_ious(rest, head, [1.0] * len(fit["class_weights"]), THRESHOLDS)
            at = THRESHOLDS.index(fit["threshold"])
            row = {
                "factors": factors,
                "rounds": rounds,
                "fitted_on": [tours[k] for k in fit_on],
                "fit_before": fit["iou_before"],
                "fit_after": fit["iou"],
                "held_out_before": round(float(without[THRESHOLDS.index(0.3)]), 4),
                "held_out_after": round(float(with_w[at]), 4),
                "threshold": fit["threshold"],
                "class_weights": fit["class_weights"],
            }
            result.append(row)
            print(json.dumps(row), flush=True)
    Path(out).write_text(json.dumps(result, indent=1))


if __name__ == "__main__":
    main(sys.argv[1], sys.argv[2], sys.argv[3], sys.argv[4:])
