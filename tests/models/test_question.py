from __future__ import annotations

import pytest
import torch

from models.question import (
    VOCAB,
    VOCAB_12,
    QuestionConfig,
    QuestionEncoder,
    QuestionError,
    QuestionType,
    Tokenizer,
    parse_question,
)
from storage.conventions import CATEGORIES
from tests.models._model_helpers import assert_all_grads

SYNONYM_CASES = {
    "couch": "sofa", "settee": "sofa", "bookcase": "shelving", "bookshelf": "shelving",
    "shelf": "shelving", "shelves": "shelving", "dresser": "drawers",
    "chest of drawers": "drawers", "washbasin": "sink", "basin": "sink", "pillow": "cushion",
    "armchair": "chair", "stool": "chair", "desk": "table", "dining table": "table",
    "cupboard": "cabinet", "wardrobe": "cabinet", "flower": "plant", "houseplant": "plant",
    "countertop": "counter", "kitchen counter": "counter", "fireplace": "fireplace",
    "hearth": "fireplace", "bed": "bed",
}  # fmt: skip


@pytest.mark.parametrize(("word", "category"), sorted(SYNONYM_CASES.items()))
def test_parse_question_maps_synonyms_onto_categories(word: str, category: str) -> None:
    """test that each synonym maps onto its category."""
    assert parse_question(f"Where did you see the {word}?").category == category


@pytest.mark.parametrize(
    ("text", "kind", "category"),
    [
        ("where did you see the couch?", QuestionType.SPATIAL, "sofa"),
        ("Where did you first see the bed?", QuestionType.FIRST, "bed"),
        ("where did you last see the sink", QuestionType.LAST, "sink"),
        ("Where is my couch?", QuestionType.SPATIAL, "sofa"),
        ("When did you last see a bookcase?", QuestionType.LAST, "shelving"),
        ("when did you first see an armchair?", QuestionType.FIRST, "chair"),
    ],
)
def test_parse_question_reads_the_three_forms(text: str, kind: QuestionType, category: str) -> None:
    """test that spatial, first and last questions in each template parse."""
    parsed = parse_question(text)
    assert (parsed.type, parsed.category) == (kind, category)


def test_parse_question_names_the_unknown_word_or_form() -> None:
    """test that an unknown object or an untemplated question raises a ValueError naming it."""
    with pytest.raises(QuestionError, match="'spaceship'"):
        parse_question("where did you see the spaceship?")
    with pytest.raises(ValueError, match="cannot parse 'what is love'"):
        parse_question("what is love")


def test_tokenizer_lowercases_and_maps_unknown_words() -> None:
    """test that tokens are case-insensitive and out-of-vocabulary words become <unk>."""
    tok = Tokenizer()
    assert tok.encode("Where is my COUCH?") == tok.encode("where is my couch")
    assert tok.encode("where is my zebra")[-1] == tok.unk
    tokens, lengths = tok.batch(["where is my couch", "where did you first see the bed"])
    assert tokens.shape == (2, 7) and lengths.tolist() == [4, 7] and tokens[0, 4:].eq(0).all()


def test_question_encoder_shapes_padding_and_gradients() -> None:
    """test that embeddings are (Q, 64), unaffected by padding, and grads reach every weight."""
    enc = QuestionEncoder()
    texts = ["where is my couch?", "when did you last see a bookcase?"]
    emb = enc.encode_texts(texts)
    assert emb.shape == (2, 64) and torch.isfinite(emb).all()
    assert torch.allclose(emb[0], enc.encode_texts(texts[:1])[0], atol=1e-6)
    emb.sum().backward()
    assert_all_grads(enc)


def test_the_shipped_vocabulary_reads_the_paper_templates_and_no_new_word() -> None:
    """test that an encoder of the shipped vocab_size reads every paper category's template
    without <unk>, the added categories' words lie beyond it, and the full vocabulary has
    them all."""
    short = QuestionEncoder(QuestionConfig(vocab_size=VOCAB_12)).tokenizer
    full = QuestionEncoder().tokenizer
    assert len(short) == VOCAB_12 == 87 and short.vocab == VOCAB[:VOCAB_12]
    for cat in CATEGORIES[:12]:  # the paper's
        assert short.unk not in short.encode(f"where did you first see the {cat}?")
    for cat in CATEGORIES[12:]:
        assert short.unk in short.encode(f"where did you see the {cat}?")
    for cat in CATEGORIES:
        assert full.unk not in full.encode(f"where did you last see the {cat}?")
    with pytest.raises(ValueError, match="vocab_size"):
        QuestionEncoder(QuestionConfig(vocab_size=len(VOCAB) + 1))
