"""Tests that the models take their class count from their configuration, not the category list:
the shipped 13-class weights load beside the 30 categories, and a 31-class model runs."""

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
def test_the_shipped_13_class_weights_load_and_know_the_papers_categories():
    """test that the shipped weights load with 30 categories listed and say they know the
    paper's 12 only."""
    pipe = Pipeline.from_dir(WEIGHTS)
    assert pipe.memory_model.config.num_classes == PAPER_NUM_CLASSES
    assert pipe.encoder.config.num_classes == PAPER_NUM_CLASSES
    assert pipe.categories == PAPER_CATEGORIES
