"""Variants of the map the answers read, on whole tours ingested once (as probe_class_evidence).

    python3 docs/experiments/probe_map_smoothing.py WEIGHTS CACHE_DIR OUT.json TOUR.mcap ...

Same cache and scoring as `probe_class_evidence.py` (Ours+temporal's head: its LingUNet, decoder
prior and instance timing, on the blend ``(1 - w) * decoder + w * evidence`` at the shipped w),
with these variants of the blend:
- ``base``: that blend without class weights (as session 24 shipped it);
- ``smooth k``: the blend averaged over each cell's k x k neighbourhood of observed cells
  (a masked box filter), before the prior and the decoded labels are taken from it;
- ``evsmooth k``: the evidence alone so averaged, then blended;
- ``prior x s``: the head's prior weight b scaled by s.
Prints and writes the mean top-down IoU in percent (all, spatial, first, last) of each
(variant, threshold).
"""

from __future__ import annotations

import sys
from pathlib import Path

import torch
import torch.nn.functional as F

from models import evaluate as E
from models._evalmodels import Method, load_models
from models.lingunet import decoder_prior_logits
from models.metrics import mask_scores, to_grid

sys.path.insert(0, str(Path(__file__).parent))
from probe_class_evidence import ingested, tour_parts, write_table

THRESHOLDS = (0.25, 0.3, 0.35, 0.4)


def box_mean(m: torch.Tensor, obs: torch.Tensor, k: int) -> torch.Tensor:
    """(1, K, R, C) ``m`` averaged over the observed cells of each k x k window, 0 off ``obs``."""
    o = obs.float()[None, None]
    s = F.avg_pool2d(m * o, k, 1, k // 2, count_include_pad=True)
    n = F.avg_pool2d(o, k, 1, k // 2, count_include_pad=True)
    return s / n.clamp_min(1e-6) * o


@torch.no_grad()
def main(weights: str, cache_dir: str, out: str, tours: list[str]) -> None:
    cache = Path(cache_dir)
    cache.mkdir(parents=True, exist_ok=True)
    models = load_models(weights)
    E._channels_last(models)
    w = models.ingest.cfg.evidence_weight
    head = models.heads[Method.OURS_TEMPORAL]
    b = float(head.lingunet.prior_mix[1])
    scores: dict[str, list[float]] = {}
    types: list[str] = []
    for tour in map(Path, tours):
        ing = ingested(models, tour, cache)
        state, gt, texts = ing.state, ing.gt, ing.texts
        types += [q["type"] for q in gt.questions]
        seen, truth, obs, dec, ev, cats, own = tour_parts(models, head, ing)
        base = (1 - w) * dec + w * ev
        variants = {"base": (base, 1.0)}
        for k in (3, 5):
            variants[f"smooth {k}"] = (box_mean(base, obs, k), 1.0)
            variants[f"evsmooth {k}"] = ((1 - w) * dec + w * box_mean(ev, obs, k), 1.0)
        for s in (0.8, 1.25, 1.5):
            variants[f"prior x {s:g}"] = (base, s)
        for name, (blend, s) in variants.items():
            labels = blend[0].argmax(0) * obs
            logits = own + s * b * decoder_prior_logits(blend)[cats]
            probs = torch.sigmoid(logits) * obs
            logits = logits + head.timing_logits(state, texts, labels, None, probs)
            probs = torch.sigmoid(logits) * obs
            for t in THRESHOLDS:
                pred = to_grid((probs >= t).numpy(), state.geom, gt.geom) & seen
                scores.setdefault(f"{name} @{t:g}", []).extend(
                    mask_scores(p, g, seen).iou for p, g in zip(pred, truth, strict=True)
                )
        print(f"scored {tour.name}", flush=True)
    write_table(scores, types, tours, out)


if __name__ == "__main__":
    main(sys.argv[1], sys.argv[2], sys.argv[3], sys.argv[4:])
