"""Pieces of the training recipe that can be checked without training."""

import numpy as np

from models.train import _class_weights


def test_class_weights_keep_void_at_one_and_bound_rare_classes():
    """test that void weighs 1, rarer classes weigh more, and no weight exceeds the bound."""
    labels = np.zeros(10000, np.uint8)
    labels[:100] = 3  # 1% cushion
    labels[100:110] = 7  # 0.1% table
    w = _class_weights(labels, max_weight=4.0).numpy()
    assert w[0] == 1.0
    assert 1.0 < w[3] < w[7] <= 4.0
    assert w[5] == 4.0  # absent classes get the bound
