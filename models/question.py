"""Questions: a fixed-vocabulary tokenizer and the 64-d LSTM encoder (the parser of free
phrasing is `models.phrasing`, re-exported here).

`parse_question` is what the service reports and what the baselines use: the question type
(`QuestionType`), its category and, for free phrasing, its kind. The answering model sees the
question through `QuestionEncoder` (token embeddings -> one-layer LSTM, final hidden state),
always as the question engine's template (`ParsedQuestion.template`: the service gives it
"where did you see the sofa?" for "where's the couch"), so its vocabulary is the templates'
words; the shipped encoder knows the first `VOCAB_12` of them.
"""

from __future__ import annotations

import re
from dataclasses import dataclass

import torch
from torch import nn

from models._checkpoint import Checkpointable
from models.phrasing import (
    ParsedQuestion,
    QuestionError,
    QuestionKind,
    QuestionType,
    object_words,
    parse_question,
)
from storage.conventions import CATEGORIES, category_id

__all__ = [
    "SYNONYMS",
    "VOCAB",
    "VOCAB_12",
    "ParsedQuestion",
    "QuestionConfig",
    "QuestionEncoder",
    "QuestionError",
    "QuestionKind",
    "QuestionType",
    "Tokenizer",
    "parse_question",
    "question_category_ids",
]


# Every word of the 12 categories' names and synonyms (singular and plural) as they were when
# the shipped question encoder was trained (its 87 embeddings), then the words of the 18
# categories added after it; a `QuestionEncoder` of ``vocab_size`` n knows the first n words.
_VOCAB_12 = (
    "<pad> <unk> where when did do you i first last see saw seen notice find the a an my any "
    "is are was were it they shelving drawers bed cushion fireplace sofa table chair cabinet "
    "plant counter sink shelf shelves bookcase bookcases bookshelf bookshelves dresser dressers "
    "chest of beds pillow pillows cushions hearth fireplaces couch couches settee settees sofas "
    "desk desks dining tables armchair armchairs stool stools chairs cupboard cupboards "
    "wardrobe wardrobes cabinets flower flowers houseplant houseplants plants countertop "
    "countertops kitchen counters washbasin washbasins basin basins sinks"
)
SPECIALS = ("<pad>", "<unk>")
_WORD = re.compile(r"[a-z]+")
VOCAB: tuple[str, ...] = tuple(
    dict.fromkeys(_VOCAB_12.split() + [w for c in CATEGORIES for w in c.split("_")])
)
VOCAB_12 = len(_VOCAB_12.split())  # the shipped question encoder's vocab_size

# Object words (singular and plural) onto the categories (`models.phrasing`'s table).
SYNONYMS: dict[str, str] = object_words().objects


def question_category_ids(texts: list[str]) -> torch.Tensor:
    """(Q,) int64 class id of each question's (first) category (`parse_question`; raises as it
    does, and for a question that names no object)."""
    ids = []
    for t in texts:
        cat = parse_question(t).category
        if cat is None:
            raise QuestionError(f"{t!r} names no object")
        ids.append(category_id(cat))
    return torch.tensor(ids, dtype=torch.long)


class Tokenizer:
    """Lower-case word split onto `VOCAB` ids (or the first words of it that ``vocab`` is);
    unknown words -> ``<unk>``; ``<pad>`` is 0."""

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
        if not len(SPECIALS) < cfg.vocab_size <= len(VOCAB):
            raise ValueError(f"vocab_size must be in {len(SPECIALS) + 1}..{len(VOCAB)}, "
                             f"got {cfg.vocab_size}")  # fmt: skip
        self.tokenizer = Tokenizer(VOCAB[: cfg.vocab_size])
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
