"""Ours / Ours+temporal answer variants on cached whole-tour ingests (top-down IoU only).

    python3 docs/experiments/probe_head_variants.py ingest WEIGHTS CACHE_DIR TOUR.mcap ...
    python3 docs/experiments/probe_head_variants.py score WEIGHTS CACHE_DIR OUT.json TOUR.mcap ...

``ingest`` builds each tour's memory once as `emqa eval` does and keeps it in CACHE_DIR
(torch.save); ``score`` answers every question with the heads' LingUNets (decoder prior as
loaded, on the whole map as the reference path): each head alone, each averaged with its answer
on the map's left-right mirror (``_flip``), Ours+temporal's logits averaged with Ours' (``OT+O``),
with and without the instance timing, at several thresholds; prints the best 40 of
(variant, threshold) as [all, spatial, first, last] mean IoU in percent and writes them all.
Session 24: the mirror and the ensemble change nothing (docs/models.md, "Session 24").
"""

import json
import sys
import time
from pathlib import Path

import numpy as np
import torch

from models import evaluate as E
from models._evalmodels import Method, load_models
from models.lingunet import decoder_prior_logits
from models.metrics import mask_scores, to_grid

torch.set_grad_enabled(False)
CACHE = Path(".")
METHODS = [Method.SMNET_DECODER, Method.OURS, Method.OURS_TEMPORAL]


def ing_path(tour):
    return CACHE / (Path(tour).stem + ".pt")


def ingest(weights, tours):
    models = load_models(weights)
    E._channels_last(models)
    for t in tours:
        p = ing_path(t)
        if p.exists():
            continue
        t0 = time.time()
        ing = E._ingest_tour(t, models, METHODS, E.EvalConfig(), E._Timer())
        ing.state.cache.clear()
        torch.save(ing, p)
        print("ingested", t, round(time.time() - t0, 1), flush=True)


def lu_logits(head, x, q, prior, flip):
    out = []
    for i in range(0, len(q), 4):
        pr = prior[i : i + 4] if prior is not None else None
        if flip:
            lo = head.lingunet.answer_batch(
                x.flip(-1), q[i : i + 4], None if pr is None else pr.flip(-1)
            ).flip(-1)
        else:
            lo = head.lingunet.answer_batch(x, q[i : i + 4], pr)
        out.append(lo)
    return torch.cat(out)


def score(weights, out, tours):
    models = load_models(weights)
    E._channels_last(models)
    thr = [0.2, 0.25, 0.3, 0.35, 0.4, 0.45, 0.5]
    res = {}
    for t in tours:
        ing = torch.load(ing_path(t), weights_only=False)
        state, gt, texts = ing.state, ing.gt, ing.texts
        types = [q.get("type") for q in gt.questions]
        observed_gt = gt.observed_map.astype(bool)
        truth = [np.isin(gt.instance_map, a) & observed_gt for a in ing.answers]
        obs = state.observed_map()
        mm = models.ingest.memory_model
        dec = mm.class_probs(mm.decoder_input(state), obs)
        odds = decoder_prior_logits(dec)
        labels = dec[0].argmax(0) * obs
        logit = {}
        for m in (Method.OURS, Method.OURS_TEMPORAL):
            head = models.heads[m]
            x = E._map_input(head, state, state.temporal_map)
            prior = head.answer_priors(odds, texts)
            q = ing.q_emb[m]
            logit[m, 0] = lu_logits(head, x, q, prior, False)
            logit[m, 1] = lu_logits(head, x, q, prior, True)
        variants = {
            "OT": logit[Method.OURS_TEMPORAL, 0],
            "OT_flip": (logit[Method.OURS_TEMPORAL, 0] + logit[Method.OURS_TEMPORAL, 1]) / 2,
            "OT+O": (logit[Method.OURS_TEMPORAL, 0] + logit[Method.OURS, 0]) / 2,
            "OT+O_flip": (
                logit[Method.OURS_TEMPORAL, 0]
                + logit[Method.OURS_TEMPORAL, 1]
                + logit[Method.OURS, 0]
                + logit[Method.OURS, 1]
            )
            / 4,
            "O": logit[Method.OURS, 0],
            "O_flip": (logit[Method.OURS, 0] + logit[Method.OURS, 1]) / 2,
        }
        head = models.heads[Method.OURS_TEMPORAL]
        obsf = obs.float()
        for name, lg in variants.items():
            for timed in (False, True) if name.startswith("OT") else (False,):
                lo = lg
                if timed:
                    lo = lg + head.timing_logits(
                        state, texts, labels, None, torch.sigmoid(lg) * obsf
                    )
                probs = torch.sigmoid(lo) * obsf
                key = name + ("+timing" if timed else "")
                for th in thr:
                    pred = to_grid((probs >= th).numpy(), state.geom, gt.geom) & observed_gt
                    ious = [
                        mask_scores(p, g, observed_gt).iou for p, g in zip(pred, truth, strict=True)
                    ]
                    res.setdefault(key, {}).setdefault(th, []).extend(ious)
        res.setdefault("_types", []).extend(types)
        print("scored", t, flush=True)
    types = np.array(res.pop("_types"))
    summary = {}
    for key, d in res.items():
        for th, v in d.items():
            v = np.array(v)
            summary[f"{key}@{th}"] = [round(100 * v.mean(), 2)] + [
                round(100 * v[types == k].mean(), 2) for k in ("spatial", "first", "last")
            ]
    for k, v in sorted(summary.items(), key=lambda kv: -kv[1][0])[:40]:
        print(k, v)
    Path(out).write_text(json.dumps(summary, indent=1))


if __name__ == "__main__":
    CACHE = Path(sys.argv[3])
    CACHE.mkdir(parents=True, exist_ok=True)
    if sys.argv[1] == "ingest":
        ingest(sys.argv[2], sys.argv[4:])
    else:
        score(sys.argv[2], sys.argv[4], sys.argv[5:])
