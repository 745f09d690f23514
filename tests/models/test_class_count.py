"""Tests that the models take their class count from their configuration, not the category list:
the shipped weights load knowing the categories of their class count, and a 31-class model
runs."""

from __future__ import annotations

from pathlib import Path

import pytest
import torch

from models.encoder import EncoderConfig, RGBDEncoder
from models.memory import MemoryConfig
from models.pipeline import Pipeline
from storage.conventions import (
    CATEGORIES,
    NUM_CLASSES,
    PAPER_CATEGORIES,
    PAPER_NUM_CLASSES,
    categories_for,
)

WEIGHTS = Path(__file__).resolve().parents[2] / "weights"


def test_categories_for_a_class_count():
    """test that a model of K classes knows the first K - 1 categories, and bad counts fail."""
    assert categories_for(PAPER_NUM_CLASSES) == PAPER_CATEGORIES
    assert categories_for(NUM_CLASSES) == CATEGORIES and len(CATEGORIES) == 30
    with pytest.raises(ValueError, match="num_classes"):
        categories_for(NUM_CLASSES + 1)


def test_a_31_class_encoder_runs_a_forward_pass():
    """test that an encoder built for all 30 categories gives 31 finite logits per pixel."""
    enc = RGBDEncoder(EncoderConfig(stem_width=8, feat_dim=8, num_classes=NUM_CLASSES)).eval()
    with torch.no_grad():
        logits, _ = enc(torch.rand(1, 3, 48, 64), torch.rand(1, 1, 48, 64) * 3)
    assert logits.shape[:2] == (1, NUM_CLASSES) and torch.isfinite(logits).all()


def test_a_31_class_pipeline_answers_about_an_added_category():
    """test that an untrained pipeline of 31 classes knows the 30 categories and decodes
    31-class maps."""
    enc = EncoderConfig(stem_width=8, feat_dim=8, num_classes=NUM_CLASSES)
    mem = MemoryConfig(feat_dim=8, mem_dim=8, decoder_widths=(8,), num_classes=NUM_CLASSES)
    pipe = Pipeline.random_init(enc, mem, lingunet_width=8)
    assert pipe.categories == CATEGORIES
    logits = pipe.memory_model.decode(torch.zeros(1, 8, 6, 7))
    assert logits.shape == (1, NUM_CLASSES, 6, 7) and torch.isfinite(logits).all()


@pytest.mark.skipif(not (WEIGHTS / "pipeline.json").exists(), reason="no shipped weights")
def test_the_shipped_weights_know_the_categories_their_classes_cover():
    """test that the shipped weights' encoder and memory agree on their class count, one of the
    two category sets (the paper's 12, 13 classes, or all 30, 31 classes), and that the pipeline
    lists the categories of that count."""
    pipe = Pipeline.from_dir(WEIGHTS)
    n = pipe.memory_model.config.num_classes
    assert pipe.encoder.config.num_classes == n
    assert n in (PAPER_NUM_CLASSES, NUM_CLASSES)
    assert pipe.categories == (PAPER_CATEGORIES if n == PAPER_NUM_CLASSES else CATEGORIES)
