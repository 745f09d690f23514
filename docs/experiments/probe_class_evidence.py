"""The memory decoder's map blended with the memory's class evidence, on whole tours.

    python3 docs/experiments/probe_class_evidence.py WEIGHTS CACHE_DIR OUT.json TOUR.mcap ...

Ingests each tour once as `emqa eval` does, with the memory keeping class evidence
(`SceneMemory.evidence`: per cell the summed class probabilities of the pixels that won it;
WEIGHTS' `evidence_weight` is set to 0.35 if it is 0, only so that the memory keeps it), keeps
the ingested tour in CACHE_DIR (torch.save; delete it after a code change), then answers every
question with Ours+temporal's head (its LingUNet, decoder prior and instance timing) on the map
``(1 - w) * decoder + w * evidence`` for each evidence share w, and scores the decoded map's
category cells (as SMNetDecoder answers) on the same maps. Prints and writes the mean top-down
IoU in percent (all, spatial, first, last) of each (w, threshold); the head's own blend a, b, c
as loaded. With EVIDENCE_TEMPERATURE=T in the environment the votes are the softmax of the
logits / T (T < 1: sharper votes, nearer a majority vote; T = 1: as shipped).
"""

from __future__ import annotations

import dataclasses
import json
import os
import sys
import time
from pathlib import Path

import numpy as np
import torch

import models.pipeline as P
from lab._evalmodels import Method, load_models
from lab.evaluate import QUESTION_TYPES
from lab.ingest import EvalConfig, _channels_last, _ingest_tour, _Timer
from lab.metrics import mask_scores, to_grid
from lab.outputs import _map_input
from models.lingunet import decoder_prior_logits
from models.memory import quantise_probs
from models.question import question_category_ids

SHARES = (0.0, 0.25, 0.35, 0.5, 0.75, 1.0)
THRESHOLDS = (0.25, 0.3, 0.35, 0.4, 0.45)
METHODS = [Method.SMNET_DECODER, Method.OURS_TEMPORAL]
TEMPERATURE = float(os.environ.get("EVIDENCE_TEMPERATURE", "1"))
if TEMPERATURE != 1:
    P.quantise_probs = lambda logits: quantise_probs(logits.float() / TEMPERATURE)


def ingested(models, tour: Path, cache: Path):
    path = cache / f"{tour.stem}.pt"
    if path.exists():
        return torch.load(path, weights_only=False)
    t0 = time.perf_counter()
    ing = _ingest_tour(tour, models, METHODS, EvalConfig(), _Timer())
    ing.state.cache.clear()
    torch.save(ing, path)
    print(f"ingested {tour.name} in {time.perf_counter() - t0:.0f} s", flush=True)
    return ing


def tour_parts(models, head, ing):
    """One ingested tour's (ground truth's observed cells, each answer's cells on them, the
    memory's observed cells, the decoder's class probabilities (1, K, R, Cc), the normalised
    evidence, the questions' category ids, and Ours+temporal's logits without the prior: the
    blend's a * own + c)."""
    state, gt, texts = ing.state, ing.gt, ing.texts
    seen = gt.observed_map.astype(bool)
    truth = [np.isin(gt.instance_map, a) & seen for a in ing.answers]
    obs = state.observed_map()
    mm = models.ingest.memory_model
    dec = mm.class_probs(mm.decoder_input(state), obs).float()
    x = _map_input(head, state, state.temporal_map)
    q = ing.q_emb[Method.OURS_TEMPORAL]
    zero = torch.zeros(len(texts), *obs.shape)
    own = torch.cat([head.lingunet.answer_batch(x, q[i : i + 4], zero[i : i + 4])
                     for i in range(0, len(q), 4)])  # fmt: skip
    return seen, truth, obs, dec, state.evidence_probs(), question_category_ids(texts), own


@torch.no_grad()
def main(weights: str, cache_dir: str, out: str, tours: list[str]) -> None:
    cache = Path(cache_dir)
    cache.mkdir(parents=True, exist_ok=True)
    models = load_models(weights)
    _channels_last(models)
    if models.ingest.cfg.evidence_weight <= 0:
        models.ingest.cfg = dataclasses.replace(models.ingest.cfg, evidence_weight=0.35)
    head = models.heads[Method.OURS_TEMPORAL]
    b = float(head.lingunet.prior_mix[1])
    scores: dict[str, list[float]] = {}
    types: list[str] = []
    for tour in map(Path, tours):
        ing = ingested(models, tour, cache)
        state, gt, texts = ing.state, ing.gt, ing.texts
        types += [q["type"] for q in gt.questions]
        seen, truth, obs, dec, ev, cats, own = tour_parts(models, head, ing)
        for w in SHARES:
            blend = (1 - w) * dec + w * ev
            labels = blend[0].argmax(0) * obs
            pred = to_grid((labels[None] == cats[:, None, None]).numpy(), state.geom, gt.geom)
            scores.setdefault(f"{w:g} decoded map", []).extend(
                mask_scores(p & seen, t, seen).iou for p, t in zip(pred, truth, strict=True)
            )
            logits = own + b * decoder_prior_logits(blend)[cats]
            probs = torch.sigmoid(logits) * obs
            logits = logits + head.timing_logits(state, texts, labels, None, probs)
            probs = torch.sigmoid(logits) * obs
            for t in THRESHOLDS:
                pred = to_grid((probs >= t).numpy(), state.geom, gt.geom) & seen
                scores.setdefault(f"{w:g} Ours+temporal@{t:g}", []).extend(
                    mask_scores(p, g, seen).iou for p, g in zip(pred, truth, strict=True)
                )
        print(f"scored {tour.name}", flush=True)
    write_table(scores, types, tours, out)


def write_table(scores: dict[str, list[float]], types: list[str], tours: list[str], out: str):
    """Print and write each key's mean IoU in percent: all, then by question type."""
    kinds = np.array(types)
    table = {}
    for key, v in scores.items():
        v = np.array(v)
        table[key] = [round(100 * float(v.mean()), 2)] + [
            round(100 * float(v[kinds == k].mean()), 2) for k in QUESTION_TYPES
        ]
        print(key, table[key])
    Path(out).write_text(json.dumps({"questions": len(types), "tours": tours, "iou": table},
                                    indent=1))  # fmt: skip


if __name__ == "__main__":
    main(sys.argv[1], sys.argv[2], sys.argv[3], sys.argv[4:])
