"""Questions: the templates' parser, a fixed-vocabulary tokenizer and the 64-d LSTM encoder.

`parse_question` is what the service reports and what the baselines use: the question type
(`QuestionType`) and one of the 12 categories, through a synonym table. The answering model sees
the question through `QuestionEncoder` (token embeddings -> one-layer LSTM, final hidden state).
"""

from __future__ import annotations

import re
from dataclasses import dataclass
from enum import StrEnum

import torch
from torch import nn

from models._checkpoint import Checkpointable
from storage.conventions import CATEGORIES, category_id

__all__ = [
    "SYNONYMS",
    "VOCAB",
    "ParsedQuestion",
    "QuestionConfig",
    "QuestionEncoder",
    "QuestionError",
    "QuestionType",
    "Tokenizer",
    "parse_question",
    "question_category_ids",
]


class QuestionType(StrEnum):
    SPATIAL = "spatial"  # where did you see the X? / where is my X?
    FIRST = "first"  # where / when did you first see the X?
    LAST = "last"  # where / when did you last see the X?


class QuestionError(ValueError):
    """A question outside the templates or about an unknown object."""


# Object words (singular and the usual plurals) onto the 12 categories.
SYNONYMS: dict[str, str] = {
    **{c: c for c in CATEGORIES},
    "shelf": "shelving", "shelves": "shelving", "bookcase": "shelving", "bookcases": "shelving",
    "bookshelf": "shelving", "bookshelves": "shelving",
    "dresser": "drawers", "dressers": "drawers", "chest of drawers": "drawers",
    "beds": "bed",
    "pillow": "cushion", "pillows": "cushion", "cushions": "cushion",
    "hearth": "fireplace", "fireplaces": "fireplace",
    "couch": "sofa", "couches": "sofa", "settee": "sofa", "settees": "sofa", "sofas": "sofa",
    "desk": "table", "desks": "table", "dining table": "table", "tables": "table",
    "armchair": "chair", "armchairs": "chair", "stool": "chair", "stools": "chair",
    "chairs": "chair",
    "cupboard": "cabinet", "cupboards": "cabinet", "wardrobe": "cabinet", "wardrobes": "cabinet",
    "cabinets": "cabinet",
    "flower": "plant", "flowers": "plant", "houseplant": "plant", "houseplants": "plant",
    "plants": "plant",
    "countertop": "counter", "countertops": "counter", "kitchen counter": "counter",
    "counters": "counter",
    "washbasin": "sink", "washbasins": "sink", "basin": "sink", "basins": "sink", "sinks": "sink",
}  # fmt: skip

_TEMPLATE_WORDS = [
    "where",
    "when",
    "did",
    "do",
    "you",
    "i",
    "first",
    "last",
    "see",
    "saw",
    "seen",
    "notice",
    "find",
    "the",
    "a",
    "an",
    "my",
    "any",
    "is",
    "are",
    "was",
    "were",
    "it",
    "they",
]
SPECIALS = ("<pad>", "<unk>")
VOCAB: tuple[str, ...] = SPECIALS + tuple(
    dict.fromkeys(_TEMPLATE_WORDS + [w for k in SYNONYMS for w in k.split()])
)

_WORD = re.compile(r"[a-z]+")
_ARTICLE = r"(?:(?:the|a|an|my|any)\s+)?"
_FORMS = (
    re.compile(rf"^(?:where|when) did you (?:(first|last) )?(?:see|notice|find) {_ARTICLE}(.+?)"
               rf"(?: (first|last))?$"),
    re.compile(rf"^where (?:is|are|was|were) {_ARTICLE}(.+)$"),
)  # fmt: skip


@dataclass(frozen=True)
class ParsedQuestion:
    type: QuestionType
    category: str


def parse_question(text: str) -> ParsedQuestion:
    """Type and category of a templated question; raises `QuestionError` (a ValueError) naming
    the unknown object or the unparsed question."""
    norm = " ".join(_WORD.findall(text.lower()))
    for form in _FORMS:
        m = form.match(norm)
        if m is None:
            continue
        groups = m.groups()
        if len(groups) == 3:
            when, obj, when_after = groups
            kind = QuestionType(when or when_after) if (when or when_after) else None
        else:
            (obj,), kind = groups, None
        if kind is None and norm.startswith("when"):
            kind = QuestionType.LAST  # "when did you see the X" asks for the latest sighting
        if obj not in SYNONYMS:
            raise QuestionError(
                f"unknown object {obj!r} in {text!r}; known categories: {', '.join(CATEGORIES)} "
                "(and their synonyms in models.question.SYNONYMS)"
            )
        return ParsedQuestion(kind or QuestionType.SPATIAL, SYNONYMS[obj])
    raise QuestionError(
        f"cannot parse {text!r}: expected 'where did you (first|last) see the X?', "
        "'where is my X?' or 'when did you (first|last) see the X?'"
    )


def question_category_ids(texts: list[str]) -> torch.Tensor:
    """(Q,) int64 class id of each question's category (`parse_question`; raises as it does)."""
    return torch.tensor([category_id(parse_question(t).category) for t in texts], dtype=torch.long)


class Tokenizer:
    """Lower-case word split onto `VOCAB` ids; unknown words -> ``<unk>``; ``<pad>`` is 0."""

    def __init__(self, vocab: tuple[str, ...] = VOCAB) -> None:
        self.vocab = vocab
        self.index = {w: i for i, w in enumerate(vocab)}
        self.unk = self.index["<unk>"]

    def __len__(self) -> int:
        return len(self.vocab)

    def encode(self, text: str) -> list[int]:
        return [self.index.get(w, self.unk) for w in _WORD.findall(text.lower())]

    def batch(self, texts: list[str]) -> tuple[torch.Tensor, torch.Tensor]:
        """(tokens (Q, L) int64 padded with 0, lengths (Q,) int64 >= 1)."""
        ids = [self.encode(t) or [self.unk] for t in texts]
        tokens = torch.zeros(len(ids), max(map(len, ids)), dtype=torch.int64)
        for i, seq in enumerate(ids):
            tokens[i, : len(seq)] = torch.tensor(seq)
        return tokens, torch.tensor([len(s) for s in ids])


@dataclass(frozen=True)
class QuestionConfig:
    vocab_size: int = len(VOCAB)
    embed_dim: int = 32
    hidden_dim: int = 64


class QuestionEncoder(nn.Module, Checkpointable):
    """Token embeddings -> single-layer LSTM; the embedding is the last valid hidden state."""

    config_class = QuestionConfig

    def __init__(self, config: QuestionConfig | None = None) -> None:
        super().__init__()
        self.config = cfg = config or QuestionConfig()
        self.tokenizer = Tokenizer()
        if cfg.vocab_size != len(self.tokenizer):
            raise ValueError(f"vocab_size {cfg.vocab_size} != tokenizer's {len(self.tokenizer)}")
        self.embed = nn.Embedding(cfg.vocab_size, cfg.embed_dim, padding_idx=0)
        self.lstm = nn.LSTM(cfg.embed_dim, cfg.hidden_dim, num_layers=1, batch_first=True)

    def forward(self, tokens: torch.Tensor, lengths: torch.Tensor) -> torch.Tensor:
        """tokens: (Q, L) int64, lengths: (Q,) -> (Q, hidden_dim) question embeddings."""
        packed = nn.utils.rnn.pack_padded_sequence(
            self.embed(tokens), lengths.cpu(), batch_first=True, enforce_sorted=False
        )
        _, (h, _) = self.lstm(packed)  # h: (1, Q, hidden_dim)
        return h[0]

    def encode_texts(self, texts: list[str]) -> torch.Tensor:
        """(Q, hidden_dim) embeddings of raw question strings."""
        tokens, lengths = self.tokenizer.batch(texts)
        return self(tokens.to(self.embed.weight.device), lengths)
