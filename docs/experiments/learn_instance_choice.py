"""Can a learnt scorer pick the asked instance of a first / last question better than the rule?

    python3 docs/experiments/probe_instances.py weights PROBE.json TOURS...   # the candidates
    python3 docs/experiments/learn_instance_choice.py PROBE.json OUT.json

`probe_instances.py` lists, per first / last question of whole tours, the decoded map's
instances of the asked category (size, first / last sighting bins, the head's mean probability
and answer mass) and the IoU the answer would have with only that instance kept. This fits a
scorer over those candidates (instances of 50+ cells): a linear or one-hidden-layer (8 tanh)
function of each instance's features, a softmax over a question's candidates, trained with
cross-entropy towards the best instance (Adam, 300 full-batch steps, L2 on the weights), and
scores by leave-one-tour-out cross-validation the IoU of the instance it keeps, against the
shipped rule (`models.instances`: instances of 200+ cells with an answer mass of at least a
tenth of the largest, the one seen last / first) and the oracle (the best candidate).
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np
import torch

MIN_CELLS = 50  # the probe's candidates


def features(q: dict) -> tuple[np.ndarray, np.ndarray] | None:
    """(L, 14) features and (L,) IoUs of a question's candidates; None without any. The time
    features are oriented so that larger means "seen later" for last questions and "seen
    earlier" for first ones."""
    c = [d for d in q["cands"] if d["size"] >= MIN_CELLS]
    if not c:
        return None
    n = q.get("n_frames", 800)
    size = np.array([d["size"] for d in c], float)
    first = np.array([d["first"] for d in c], float) / n
    last = np.array([d["last"] for d in c], float) / n
    mass = np.array([d["mass"] for d in c], float)
    mean = np.array([d["aprob"] for d in c], float)
    when, other = (last, 1 - first) if q["type"] == "last" else (1 - first, last)
    big = size >= 200
    ratio = mass / max(mass.max(), 1e-9)
    top = mass[big].max() if big.any() else mass.max()
    conf = big & (mass >= 0.1 * top)  # the shipped rule's candidates
    if not conf.any():
        conf = np.ones_like(big)
    lag = when.max() - when
    lag_conf = np.clip(when[conf].max() - when, -1, 1)
    rank = np.argsort(np.argsort(-when)) / max(len(c) - 1, 1)
    cols = [lag, lag_conf, (lag_conf <= 0).astype(float), (lag == 0).astype(float),
            np.log(size / 200), big.astype(float), ratio, np.log(ratio + 1e-3), mean,
            mean / max(mean.max(), 1e-9), last - first, other.max() - other, rank,
            conf.astype(float)]  # fmt: skip
    return np.stack(cols, 1), np.array([d["iou"] for d in c], float)


def rule(q: dict) -> float:
    """The IoU with the shipped rule's instance kept."""
    c = [d for d in q["cands"] if d["size"] >= 200]
    if not c:
        return q["none"]
    top = max(d["mass"] for d in c)
    c = [d for d in c if d["mass"] >= 0.1 * top] or c
    if q["type"] == "last":
        return max(c, key=lambda d: (d["last"], d["aprob"]))["iou"]
    return max(c, key=lambda d: (-d["first"], d["aprob"]))["iou"]


def oracle(q: dict) -> float:
    return max([d["iou"] for d in q["cands"] if d["size"] >= MIN_CELLS] or [q["none"]])


def fit(qs: list[dict], l2: float, hidden: int, steps: int = 300) -> torch.nn.Module:
    torch.manual_seed(0)
    data = [f for f in map(features, qs) if f is not None and f[1].max() > 0]
    nf, width = data[0][0].shape[1], max(len(f) for f, _ in data)
    x = torch.zeros(len(data), width, nf)
    on = torch.zeros(len(data), width, dtype=torch.bool)
    target = torch.zeros(len(data), width)
    for k, (f, iou) in enumerate(data):
        x[k, : len(f)], on[k, : len(f)] = torch.tensor(f, dtype=torch.float32), True
        best = torch.tensor(iou == iou.max(), dtype=torch.float32)
        target[k, : len(f)] = best / best.sum()
    net: torch.nn.Module = torch.nn.Linear(nf, 1)
    if hidden:
        net = torch.nn.Sequential(torch.nn.Linear(nf, hidden), torch.nn.Tanh(),
                                  torch.nn.Linear(hidden, 1))  # fmt: skip
    opt = torch.optim.Adam(net.parameters(), lr=0.03)
    for _ in range(steps):
        opt.zero_grad()
        s = net(x)[..., 0].masked_fill(~on, -1e9)
        loss = -(target * torch.log_softmax(s, 1)).sum(1).mean()
        loss = loss + l2 * sum((p**2).sum() for n, p in net.named_parameters() if "weight" in n)
        loss.backward()
        opt.step()
    return net


def chosen(net: torch.nn.Module, q: dict) -> float:
    """The IoU with the scorer's instance kept."""
    f = features(q)
    if f is None:
        return q["none"]
    with torch.no_grad():
        s = net(torch.tensor(f[0], dtype=torch.float32))[:, 0]
    return float(f[1][int(s.argmax())])


def main(probe: str, out: str) -> None:
    qs = json.loads(Path(probe).read_text())["questions"]
    tours = sorted({q["tour"] for q in qs})
    pct = lambda xs: round(100 * float(np.mean(xs)), 2)  # noqa: E731
    result = {"probe": probe, "questions": len(qs), "tours": tours,
              "none": pct([q["none"] for q in qs]), "rule": pct([rule(q) for q in qs]),
              "oracle": pct([oracle(q) for q in qs]), "learnt_cv": {}}  # fmt: skip
    for hidden in (0, 8):
        for l2 in (1e-3, 1e-2, 1e-1):
            got = []
            for t in tours:  # leave one tour out
                net = fit([q for q in qs if q["tour"] != t], l2, hidden)
                got += [chosen(net, q) for q in qs if q["tour"] == t]
            name = f"{'linear' if not hidden else f'mlp {hidden}'}, l2 {l2:g}"
            result["learnt_cv"][name] = pct(got)
            print(name, result["learnt_cv"][name], flush=True)
    print(json.dumps({k: v for k, v in result.items() if k != "tours"}, indent=1))
    Path(out).write_text(json.dumps(result, indent=1) + "\n")


if __name__ == "__main__":
    main(sys.argv[1], sys.argv[2])
