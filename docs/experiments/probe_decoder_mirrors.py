"""The memory decoder averaged over the map's four mirrors (test-time augmentation), on val.

    python3 docs/experiments/probe_decoder_mirrors.py plain|mirrors WEIGHTS OUT.json TOUR...

Runs `models.evaluate.evaluate` for SMNetDecoder, Ours and Ours+temporal on the tours, with
``mirrors`` the decoder's logits averaged over the identity and the three flips of the map
(the decoded map is what SMNetDecoder answers with and what the heads' prior and instance
timing read). Prints each method's top-down IoU (all, by type) and egocentric IoU, percent.
"""

from __future__ import annotations

import json
import sys

import models.memory as memory
from models.evaluate import evaluate

_decode = memory.SceneMemoryModel.decode


def _mirrored(self, x):
    out = _decode(self, x)
    for dims in ((-1,), (-2,), (-2, -1)):
        out = out + _decode(self, x.flip(dims)).flip(dims)
    return out / 4


def main(mode: str, weights: str, out: str, tours: list[str]) -> None:
    if mode == "mirrors":
        memory.SceneMemoryModel.decode = _mirrored
    r = evaluate(tours, weights, methods=["SMNetDecoder", "Ours", "Ours+temporal"])
    for m, v in r["methods"].items():
        types = {t: round(100 * x["iou"], 2) for t, x in v["by_type"].items()}
        print(mode, m, round(100 * v["topdown"]["iou"], 2), types,
              round(100 * v["egocentric"]["iou"], 2))  # fmt: skip
    with open(out, "w") as f:
        json.dump(r, f, indent=1)


if __name__ == "__main__":
    main(sys.argv[1], sys.argv[2], sys.argv[3], sys.argv[4:])
