"""The shipped weights against ground truth: a real regression test, small enough for CI."""

from pathlib import Path

import pytest

from lab.evaluate import evaluate, tour_files

WEIGHTS = Path(__file__).resolve().parents[2] / "weights"
# the shipped weights measured with these very settings: Ours+temporal 0.301, SMNetDecoder 0.273
# over the 39 questions of test houses 1000 and 1001; the bounds leave a margin below that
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
@pytest.mark.slow
def test_shipped_weights_reach_the_stated_iou(result, method):
    """test that the shipped weights reach the stated top-down IoU on two held-out houses."""
    got = result["methods"][method]["topdown"]["iou"]
    assert got >= MIN_TOPDOWN_IOU[method], (method, got)
