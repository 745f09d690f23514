"""Temporal features: in which of 20 equal segments of the tour each cell was observed.

The paper stacks, per cell, one bit per tour segment (20 equal-length segments). The tour length
``T`` is unknown while a tour is being ingested, so each cell keeps a bounded summary instead of a
per-frame record: a bitmask over ``n_bins`` (default 256) time bins of ``w = 2**shift`` frames
each (bin of frame t: ``t >> shift``). When a frame falls past the last bin, the bin width doubles
and neighbouring bins merge (OR) in pairs, so ``ceil(T / w) <= n_bins`` always and memory is
``n_bins / 8`` bytes a cell whatever the tour length.

Segment bits are read off the bins with the ideal boundaries rounded to bin edges: segment s
starts at frame ``e_s = ceil(s*T/20)`` (so frame t belongs to ``floor(20*t/T)``), rounded to the
nearest bin edge ``w*round(e_s/w)`` (halves up); the last segment ends at the end of the last
bin used. Tolerance: every boundary moves by at most ``w/2`` frames, and ``w < 2*T/n_bins``
(``w = 1``, hence **exact**, while ``T <= n_bins``). For a 2,500-frame tour (w = 16) a boundary
moves by at most 8 frames of a 125-frame segment. `segment_frame_bounds` gives the boundaries used.
"""

from __future__ import annotations

import itertools
from dataclasses import dataclass

import torch

__all__ = ["N_SEGMENTS", "TemporalState", "segment_frame_bounds"]

N_SEGMENTS = 20
_CHUNK_CELLS = 16384


def _pair_or_lut() -> torch.Tensor:
    """(256,) uint8: byte b -> 4-bit value whose bit i = bit 2i | bit 2i+1 of b."""
    b = torch.arange(256)
    out = torch.zeros(256, dtype=torch.int64)
    for i in range(4):
        out |= (((b >> (2 * i)) | (b >> (2 * i + 1))) & 1) << i
    return out.to(torch.uint8)


def _bin_bounds(n_frames: int, shift: int, n_segments: int) -> list[int]:
    """Bin index where each segment starts, plus the end: (n_segments + 1) ints."""
    w = 1 << shift
    used = -(-n_frames // w)
    starts = [
        ((s * n_frames + n_segments - 1) // n_segments + w // 2) // w for s in range(n_segments)
    ]
    return [min(b, used) for b in starts] + [used]


def segment_frame_bounds(n_frames: int, shift: int, n_segments: int = N_SEGMENTS) -> list[int]:
    """Frame where each segment starts as `TemporalState.segments` rounds it, plus ``n_frames``."""
    w = 1 << shift
    return [min(b * w, n_frames) for b in _bin_bounds(n_frames, shift, n_segments)]


@dataclass
class TemporalState:
    """Per-cell observation bitmask over time bins (see the module docstring).

    bits: (n_cells, n_bins // 8) uint8, bit j of byte i = bin 8*i + j; shift: log2 of the bin
    width in frames; n_frames: frames seen so far.
    """

    bits: torch.Tensor
    shift: int = 0
    n_frames: int = 0

    @classmethod
    def empty(cls, n_cells: int, n_bins: int = 256, device: str | torch.device = "cpu"):
        """No frame yet; ``n_bins`` a multiple of 16 (two bins merge into one per doubling)."""
        if n_bins < 16 or n_bins % 16:
            raise ValueError(f"n_bins must be a positive multiple of 16, not {n_bins}")
        return cls(torch.zeros(n_cells, n_bins // 8, dtype=torch.uint8, device=device))

    @property
    def n_bins(self) -> int:
        return self.bits.shape[1] * 8

    def _merge_pairs(self) -> None:
        """Double the bin width: new bin i = old bin 2i OR old bin 2i+1."""
        lut = _pair_or_lut().to(self.bits.device)
        pairs = self.bits.long().reshape(self.bits.shape[0], -1, 2)  # (n_cells, n_bytes/2, 2)
        half = lut[pairs[..., 0]] | (lut[pairs[..., 1]] << 4)  # (n_cells, n_bytes/2)
        self.bits = torch.cat([half, torch.zeros_like(half)], dim=1)  # (n_cells, n_bytes)
        self.shift += 1

    def add_frames(self, frame: torch.Tensor, cell: torch.Tensor, n_new: int) -> None:
        """Record ``n_new`` frames following those seen: frame (N,) int64 in [0, n_new) relative
        to the first new frame, cell (N,) int64 flat cells it observed; (frame, cell) unique."""
        last = self.n_frames + n_new - 1
        while n_new and (last >> self.shift) >= self.n_bins:
            self._merge_pairs()
        t = frame.to(self.bits.device) + self.n_frames  # (N,) absolute frame index
        b = t >> self.shift  # (N,) bin
        cell = cell.to(self.bits.device)
        # Distinct (cell, bin) pairs, then each byte gets the sum of its distinct bits (= OR).
        uniq = torch.unique(cell * self.n_bins + b)  # (M,) flat bit index, byte = uniq >> 3
        byte, inv = torch.unique(uniq >> 3, return_inverse=True)  # (K,) distinct bytes touched
        val = torch.zeros_like(byte).index_add_(0, inv, torch.ones_like(uniq) << (uniq & 7))
        flat = self.bits.view(-1)  # (n_cells * n_bins/8,) view of the bitmask
        flat[byte] |= val.to(torch.uint8)
        self.n_frames += n_new

    def segments(self, n_segments: int = N_SEGMENTS) -> torch.Tensor:
        """(n_cells, n_segments) bool: observed during each segment of the tour so far."""
        bounds = _bin_bounds(self.n_frames, self.shift, n_segments)
        if self.bits.shape[1] % 8 == 0 and self.bits.is_contiguous():
            return self._segments_by_words(bounds)
        bounds_t = torch.tensor(bounds)
        lo, hi = bounds_t[:-1].to(self.bits.device), bounds_t[1:].to(self.bits.device)
        shifts = torch.arange(8, dtype=torch.uint8, device=self.bits.device)
        out = []
        for part in self.bits.split(_CHUNK_CELLS):
            on = (part.unsqueeze(-1) >> shifts) & 1  # (n, n_bytes, 8)
            on = on.reshape(part.shape[0], -1).to(torch.int32)  # (n, n_bins), bin 8*i + j
            cs = torch.nn.functional.pad(on.cumsum(1), (1, 0))  # (n, n_bins + 1)
            out.append((cs[:, hi] - cs[:, lo]) > 0)  # (n, n_segments)
        if not out:
            return torch.zeros(0, n_segments, dtype=torch.bool, device=self.bits.device)
        return torch.cat(out)

    def _segments_by_words(self, bounds: list[int]) -> torch.Tensor:
        """`segments` on 64-bit words: a segment's bins are a bit range in each word, so a
        cell saw the segment when any word ANDed with its range mask is non-zero (~50x faster
        than unpacking the bins)."""
        n_words = self.bits.shape[1] // 8
        masks = torch.zeros(n_words, len(bounds) - 1, dtype=torch.int64)
        for s, (lo, hi) in enumerate(itertools.pairwise(bounds)):
            for w in range(n_words):
                a, b = max(lo - 64 * w, 0), min(hi - 64 * w, 64)
                if a < b:
                    m = ((1 << (b - a)) - 1) << a
                    masks[w, s] = m - (1 << 64) if m >= 1 << 63 else m  # as a signed int64
        words = self.bits.view(torch.int64).to(masks.device)  # (n, n_words), little-endian
        out = torch.zeros(words.shape[0], masks.shape[1], dtype=torch.bool)
        for w in range(n_words):
            out |= (words[:, w : w + 1] & masks[w]) != 0
        return out.to(self.bits.device)
