"""The decoder prior's multiple on spatial questions (`PipelineConfig.spatial_prior`), held out.

    python3 docs/experiments/probe_spatial_prior.py WEIGHTS CACHE_DIR OUT.json TOUR.mcap ...

Uses `probe_class_evidence.py`'s cache of ingested tours. For Ours and Ours+temporal with
WEIGHTS' settings (class weights, timing, thresholds as calibrated), answers every question of
the tours with each of `lab.calibrate.SPATIAL_PRIORS` as `fit_spatial_prior` scores them
(`_fit_tour`, `_fit_question_ious`) at each head's calibrated
threshold, and prints and writes the mean top-down IoU in percent by question type and the
paired difference Ours+temporal - Ours (mean ± s.e. over questions) at each multiple.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np
import torch

from lab._evalmodels import Method, load_models
from lab.calibrate import SPATIAL_PRIORS, _fit_question_ious, _fit_tour
from lab.evaluate import QUESTION_TYPES
from lab.ingest import _channels_last, _question_encoder
from lab.metrics import mean_sem

sys.path.insert(0, str(Path(__file__).parent))
from probe_class_evidence import ingested

HEADS = (Method.OURS, Method.OURS_TEMPORAL)


@torch.no_grad()
def main(weights: str, cache_dir: str, out: str, tours: list[str]) -> None:
    models = load_models(weights)
    _channels_last(models)
    ings = [ingested(models, Path(t), Path(cache_dir)) for t in tours]
    types = np.array([q["type"] for ing in ings for q in ing.gt.questions])
    ious: dict[tuple[Method, float], np.ndarray] = {}
    for m in HEADS:
        head = models.heads[m]
        parts = []
        for ing in ings:
            ing.state.cache.clear()
            if m not in ing.q_emb:
                ing.q_emb[m] = _question_encoder(head).encode_texts(ing.texts)
            parts.append(_fit_tour(ing, head, m))
        w = head.cfg.class_weights or [1.0] * head.memory_model.config.num_classes
        for s in SPATIAL_PRIORS:
            ious[m, s] = np.concatenate([_fit_question_ious(p, head, w, [models.thresholds[m]],
                                                              s)[0] for p in parts])  # fmt: skip
    thresholds = {m.value: models.thresholds[m] for m in HEADS}
    result = {"tours": tours, "questions": len(types), "thresholds": thresholds, "by_prior": {}}
    for s in SPATIAL_PRIORS:
        row: dict[str, dict[str, float]] = {}
        for m in HEADS:
            row[m.value] = {t: round(100 * float(ious[m, s][(types == t) | (t == "all")].mean()), 2)
                            for t in ("all", *QUESTION_TYPES)}  # fmt: skip
        d = ious[Method.OURS_TEMPORAL, s] - ious[Method.OURS, s]
        row["Ours+temporal - Ours"] = {}
        for t in ("all", *QUESTION_TYPES):
            mean, sem = mean_sem(d[(types == t) | (t == "all")])
            row["Ours+temporal - Ours"][t] = [round(100 * mean, 2), round(100 * sem, 2)]
        result["by_prior"][f"{s:g}"] = row
        print(f"spatial prior {s:g}: {json.dumps(row)}", flush=True)
    Path(out).write_text(json.dumps(result, indent=1) + "\n")


if __name__ == "__main__":
    main(sys.argv[1], sys.argv[2], sys.argv[3], sys.argv[4:])
