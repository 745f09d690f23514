"""The shipped weights against ground truth: a real regression test, small enough for CI."""

from pathlib import Path

import pytest

from models.evaluate import evaluate, tour_files

WEIGHTS = Path(__file__).resolve().parents[2] / "weights"
# measured with these very settings for the shipped weights (session 25's: session 24's with
# the class weights that calibrate fitted on 800-frame val tours): Ours+temporal 0.301,
# SMNetDecoder 0.273 over the 39 questions of test houses 1000 and 1001 (session 24's, the
# answers reading the decoder's map blended with the class evidence, 0.337 and 0.273, better
# here though worse over Table 1's 97 questions; session 23's weights,
# with the encoder's test-time mirroring, 0.320 and 0.274; session 22's 0.311 and 0.274,
# session 20's 0.297 and 0.269; two houses
# since session 20: session 19's weights
# gave 0.283 and 0.240 here, and 0.224 and 0.186 on house 1000 alone, better over Table 1's 97
# questions but worse on that one house); the bounds leave a margin below that.
# House 1000 alone before: session 17's weights 0.287 and 0.211; session 13's: 0.239
# and 0.209; session 7's weights: 0.278 and 0.235 on this house, though worse over Table 1's 97
# questions; without the instance timing Ours+temporal 0.239; before the decoder prior 0.181
# and 0.235; 0.195 and 0.220 before the height gate; before the memory decoder's phase 0.189 and
# 0.164; the first ones 0.053, 0.043)
MIN_TOPDOWN_IOU = {"Ours+temporal": 0.28, "SMNetDecoder": 0.23}

pytestmark = pytest.mark.skipif(
    not (WEIGHTS / "pipeline.json").exists(), reason="no trained weights in weights/"
)


@pytest.fixture(scope="module")
def result(tmp_path_factory):
    cache = tmp_path_factory.mktemp("heldout")
    tours = tour_files("test", 2, 1000, cache, max_frames=300)
    return evaluate(tours, WEIGHTS, methods=["Ours+temporal", "SMNetDecoder"])


@pytest.mark.parametrize("method", sorted(MIN_TOPDOWN_IOU))
def test_shipped_weights_reach_the_stated_iou(result, method):
    """test that the shipped weights reach the stated top-down IoU on two held-out houses."""
    got = result["methods"][method]["topdown"]["iou"]
    assert got >= MIN_TOPDOWN_IOU[method], (method, got)
