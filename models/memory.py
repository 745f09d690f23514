"""SMNet scene memory: a grid of per-cell GRU states, updated where a frame lands, and its decoder.

`SceneMemory` is the state of one tour: the map geometry, the memory ``features (rows*cols, C)``
(HWC: gathering the touched cells' rows is what an update does, and rows of an HWC tensor are
contiguous), the OR-accumulated ``observed (rows*cols,)`` mask and the `TemporalState`. The map
grows with the tour (`SceneMemory.grow_to_include`) by whole blocks of cells, on the lattice of
the existing cells, so a cell keeps its world position and contents.

`SceneMemoryModel` holds the learnt parts: one ``GRUCell(feat_dim -> mem_dim)`` shared by every
cell, weights U(-0.01, 0.01) as SMNet, updating only the cells a frame observed (the winning
pixel's feature is the input, the cell's memory the hidden state), and SMNet's top-down decoder
(a 7x7 conv then 3x3 convs with BN + ReLU, 1x1 to the 13 classes), slimmed by default, with
an optional top-down context branch (`MemoryConfig.context_widths`): SMNet's decoder sees a few
cells around each cell; the branch, a bias-free U-Net over the memory, lets a cell's class depend
on the shape of what surrounds it over a metre or more (a bed's rectangle, a sofa's outline),
and an optional height input (`MemoryConfig.height_input`): the decoder also reads each observed
cell's highest point above the floor (`SceneMemory.height_map`), which tells a bed (about 0.5 m)
from a table (0.75 m) or a counter (0.9 m) whatever the piece looks like.

A memory may also keep **class evidence** (`SceneMemory.evidence`): per cell, the sum of the
encoder's class probabilities at the pixels that won the cell, frame after frame, on a grid of
1 / `EVIDENCE_SCALE`, restarted when a higher surface is seen and deaf to points under the
height gate (`SceneMemoryModel.update`). Its normalised rows (`SceneMemory.evidence_probs`) are a
top-down semantic map that needs no learning: every view of a cell votes, where the decoder
reads what the GRU kept.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np
import torch
from safetensors.torch import load_file, safe_open, save_file
from torch import nn

from models._checkpoint import Checkpointable
from models.projection import Projection
from models.temporal import N_SEGMENTS, TemporalState
from storage.conventions import CELL_M, PAPER_NUM_CLASSES, MapGeometry

__all__ = [
    "EVIDENCE_SCALE",
    "GROW_BLOCK_CELLS",
    "ContextBranch",
    "MemoryConfig",
    "SceneMemory",
    "SceneMemoryModel",
    "quantise_probs",
]

GROW_BLOCK_CELLS = 50  # 1 m at 0.02 m cells
# the floor is the most common top height of the observed cells, binned this finely
FLOOR_BIN_MM = 20
# heights above the floor, in metres, are clipped to this range for the decoder
HEIGHT_RANGE_M = (-0.5, 2.5)
# class evidence: probabilities are added as integers in 1/255ths; a cell whose largest sum
# would pass EVIDENCE_MAX has all its sums halved (an older view then counts half), so the sums
# are int16 in memory and on disk and every update is exact integer arithmetic (a reloaded
# memory answers bit-identically)
EVIDENCE_SCALE = 255
EVIDENCE_MAX = 32767


def quantise_probs(logits: torch.Tensor) -> torch.Tensor:
    """(N, K) class logits -> (N, K) int32 softmax probabilities in 1 / `EVIDENCE_SCALE`ths
    (what `SceneMemoryModel.update` adds to a cell's evidence)."""
    return torch.round(torch.softmax(logits.float(), 1) * EVIDENCE_SCALE).to(torch.int32)


def _regrid(x: torch.Tensor, old: MapGeometry, new: MapGeometry, r0: int, c0: int) -> torch.Tensor:
    """Copy a per-cell tensor (old.rows*old.cols, ...) into a zeroed (new.rows*new.cols, ...) one,
    old cell (r, c) landing at (r + r0, c + c0)."""
    out = x.new_zeros((new.rows, new.cols, *x.shape[1:]))  # (R, C, ...)
    out[r0 : r0 + old.rows, c0 : c0 + old.cols] = x.reshape(old.rows, old.cols, *x.shape[1:])
    return out.reshape(new.rows * new.cols, *x.shape[1:])  # (R*C, ...) flat cells


def _add_evidence(
    evidence: torch.Tensor,
    cells: torch.Tensor,
    probs: torch.Tensor,
    height_mm: torch.Tensor,
    top_mm: torch.Tensor,
    seen: torch.Tensor,
    gate_mm: int | None,
) -> None:
    """One frame's points into the class evidence (`SceneMemoryModel.update`): evidence
    (n_cells, K) int16, cells (n,) distinct, probs (n, K) int32, height_mm their heights,
    top_mm / seen the cells' highest point and observed flag before this frame. The sums are
    made in int32 and halved before they are stored back."""
    if gate_mm is None:
        restart, add = ~seen, seen
    else:
        restart = ~seen | (height_mm > top_mm + gate_mm)
        add = ~restart & (height_mm >= top_mm - gate_mm)
    evidence[cells[restart]] = probs[restart].to(evidence.dtype)
    if bool(add.any()):
        c = cells[add]
        total = evidence[c].to(torch.int32) + probs[add]
        full = total.amax(1) > EVIDENCE_MAX
        if bool(full.any()):
            total[full] = torch.div(total[full], 2, rounding_mode="floor")
        evidence[c] = total.to(evidence.dtype)


def _grown_axis(lo_cell: int, hi_cell: int, n: int, block: int) -> tuple[int, int]:
    """New (first cell, count) along one axis, relative to the old first cell, covering the old
    cells [0, n) and [lo_cell, hi_cell], padding by whole blocks."""
    if n == 0:
        first = math.floor(lo_cell / block) * block
        return first, math.ceil((hi_cell + 1 - first) / block) * block
    first = 0 if lo_cell >= 0 else math.floor(lo_cell / block) * block
    end = n if hi_cell < n else n + math.ceil((hi_cell + 1 - n) / block) * block
    return first, end - first


@dataclass
class SceneMemory:
    """The memory of one tour (see the module docstring).

    geom: the grid; features: (rows*cols, C) float32, zero where never observed; observed:
    (rows*cols,) bool; temporal: per-cell time bins (`TemporalState`).
    """

    geom: MapGeometry
    features: torch.Tensor
    observed: torch.Tensor
    temporal: TemporalState
    # (rows*cols,) int32: the highest point seen in each observed cell, in millimetres (the
    # height gate's reference, `SceneMemoryModel.step`); meaningless where never observed
    top_mm: torch.Tensor | None = None
    # (rows*cols, num_classes) int16 or None: each cell's class evidence (module docstring),
    # kept by memories made with it (`create(..., evidence_classes=K)`); zero where never seen
    evidence: torch.Tensor | None = None
    # what the heads derive from this memory, keyed by its version (`Pipeline.answer_many`)
    cache: dict = field(default_factory=dict, repr=False, compare=False)

    @classmethod
    def create(
        cls,
        mem_dim: int,
        geom: MapGeometry | None = None,
        n_bins: int = 256,
        device: str | torch.device = "cpu",
        evidence_classes: int = 0,
    ) -> SceneMemory:
        """An empty memory; without ``geom`` a 0 x 0 map on the lattice of world (0, 0);
        ``evidence_classes`` > 0: it keeps that many classes' evidence."""
        geom = geom or MapGeometry(0.0, 0.0, CELL_M, 0, 0)
        n = geom.rows * geom.cols
        evidence = None
        if evidence_classes:
            evidence = torch.zeros(n, evidence_classes, dtype=torch.int16, device=device)
        return cls(
            geom,
            torch.zeros(n, mem_dim, device=device),
            torch.zeros(n, dtype=torch.bool, device=device),
            TemporalState.empty(n, n_bins, device),
            torch.zeros(n, dtype=torch.int32, device=device),
            evidence,
        )

    def __post_init__(self) -> None:
        if self.top_mm is None:  # a memory from before the height gate: nothing known
            self.top_mm = torch.zeros(
                self.observed.shape[0], dtype=torch.int32, device=self.observed.device
            )

    def copy(self) -> SceneMemory:
        """An independent copy of the state (features, observed cells, time bins, the
        height gate's tops and the class evidence); the derived ``cache`` starts empty."""
        t = self.temporal
        ev = None if self.evidence is None else self.evidence.clone()
        return SceneMemory(self.geom, self.features.clone(), self.observed.clone(),
                           TemporalState(t.bits.clone(), t.shift, t.n_frames),
                           self.top_mm.clone(), ev)  # fmt: skip

    @property
    def n_frames(self) -> int:
        return self.temporal.n_frames

    @property
    def mem_dim(self) -> int:
        return self.features.shape[1]

    def grow_to_include(
        self,
        xmin: float,
        ymin: float,
        xmax: float,
        ymax: float,
        block_cells: int = GROW_BLOCK_CELLS,
    ) -> bool:
        """Grow the map (by whole ``block_cells`` blocks) to cover a world rectangle; True if it
        grew. Existing cells keep their world position and contents; new cells are empty."""
        g = self.geom
        c_lo = math.floor((xmin - g.origin_x) / g.cell_m)
        c_hi = math.floor((xmax - g.origin_x) / g.cell_m)
        r_lo = math.floor((ymin - g.origin_y) / g.cell_m)
        r_hi = math.floor((ymax - g.origin_y) / g.cell_m)
        empty = g.rows == 0 or g.cols == 0
        c0, cols = _grown_axis(c_lo, c_hi, 0 if empty else g.cols, block_cells)
        r0, rows = _grown_axis(r_lo, r_hi, 0 if empty else g.rows, block_cells)
        if (c0, cols, r0, rows) == (0, g.cols, 0, g.rows):
            return False
        new = replace(
            g, origin_x=g.origin_x + c0 * g.cell_m, origin_y=g.origin_y + r0 * g.cell_m,
            rows=rows, cols=cols,
        )  # fmt: skip
        old = replace(g, rows=0, cols=0) if empty else g
        self.features = _regrid(self.features, old, new, -r0, -c0)
        self.observed = _regrid(self.observed, old, new, -r0, -c0)
        self.temporal.bits = _regrid(self.temporal.bits, old, new, -r0, -c0)
        self.top_mm = _regrid(self.top_mm, old, new, -r0, -c0)
        if self.evidence is not None:
            self.evidence = _regrid(self.evidence, old, new, -r0, -c0)
        self.geom = new
        return True

    def record(self, proj: Projection, features: torch.Tensor) -> None:
        """Take the features after an update by ``proj`` and mark its cells observed."""
        self.features = features
        self.observed[proj.cell] = True
        self.temporal.add_frames(proj.frame, proj.cell, proj.n_frames)

    def feature_map(self) -> torch.Tensor:
        """(1, C, rows, cols) memory features as an image for the convolutional heads."""
        g = self.geom
        return self.features.reshape(1, g.rows, g.cols, -1).permute(0, 3, 1, 2)  # (1, C, R, Cc)

    def temporal_map(
        self, n_segments: int = N_SEGMENTS, box: tuple[int, int, int, int] | None = None
    ) -> torch.Tensor:
        """(1, n_segments, rows, cols) float multi-hot of the segments each cell was seen in;
        ``box = (r0, r1, c0, c1)``: only those rows and columns."""
        g = self.geom
        r0, r1, c0, c1 = box or (0, g.rows, 0, g.cols)
        t = self.temporal
        if box is not None:
            bits = t.bits.reshape(g.rows, g.cols, -1)[r0:r1, c0:c1].reshape(
                (r1 - r0) * (c1 - c0), -1
            )
            t = TemporalState(bits.contiguous(), t.shift, t.n_frames)
        seg = t.segments(n_segments).to(self.features.dtype)  # (cells, S)
        return seg.reshape(1, r1 - r0, c1 - c0, n_segments).permute(0, 3, 1, 2)  # (1, S, R, Cc)

    def observed_map(self) -> torch.Tensor:
        """(rows, cols) bool."""
        return self.observed.reshape(self.geom.rows, self.geom.cols)  # (R, Cc)

    def evidence_probs(self, box: tuple[int, int, int, int] | None = None) -> torch.Tensor:
        """(1, K, rows, cols) float32 the class evidence normalised per cell (each observed
        cell's rows sum to 1; zero where never observed); ``box = (r0, r1, c0, c1)``: those
        rows and columns only. Raises ValueError for a memory without evidence."""
        if self.evidence is None:
            raise ValueError("this memory keeps no class evidence")
        g = self.geom
        r0, r1, c0, c1 = box or (0, g.rows, 0, g.cols)
        ev = self.evidence.reshape(g.rows, g.cols, -1)[r0:r1, c0:c1].to(torch.float32)
        total = ev.sum(-1, keepdim=True)
        p = torch.where(total > 0, ev / total.clamp_min(1.0), 0.0)
        return p.permute(2, 0, 1).unsqueeze(0)  # (1, K, R, Cc)

    def floor_mm(self) -> int:
        """The floor's height in world millimetres: the most common highest point of the
        observed cells (the median of those in the fullest `FLOOR_BIN_MM` bin; 0 with nothing
        observed). In a home seen from eye height most observed cells are floor, and the
        estimate needs no knowledge of where the world's origin is."""
        tops = self.top_mm[self.observed]
        if tops.numel() == 0:
            return 0
        bins = torch.div(tops - tops.min(), FLOOR_BIN_MM, rounding_mode="floor")
        mode = torch.bincount(bins).argmax()
        return int(tops[bins == mode].median())

    def height_map(self, box: tuple[int, int, int, int] | None = None) -> torch.Tensor:
        """(1, 1, rows, cols) each observed cell's highest point above `floor_mm`, in metres
        clipped to `HEIGHT_RANGE_M`, 0 where never observed (``box = (r0, r1, c0, c1)``: those
        rows and columns only). A memory loaded from a file without heights (format
        ``sparse-2``) reads as all floor."""
        g = self.geom
        top = self.top_mm.to(torch.float32) - float(self.floor_mm())
        h = (top / 1000.0).clamp(*HEIGHT_RANGE_M) * self.observed.to(torch.float32)
        h = h.reshape(1, 1, g.rows, g.cols)
        if box is not None:
            h = h[..., box[0] : box[1], box[2] : box[3]]
        return h.to(self.features.dtype)

    def save(self, path: str | Path, quant: int = 0) -> None:
        """Write to safetensors; `load` gives back bit-identical tensors. Only observed cells
        are stored (the others are zero by construction); ``quant`` (the `update` grid, at most
        127) stores the features as int8 multiples of 1 / quant: 1 byte a channel, exact for a
        memory built with that grid (checked: anything off the grid is refused)."""
        obs = self.observed.cpu()
        feats = self.features.detach().cpu()[obs]  # (n_obs, C)
        tensors = {
            "observed_packed": torch.from_numpy(np.packbits(obs.numpy(), bitorder="little")),
            "temporal_bits": self.temporal.bits.cpu()[obs].contiguous(),
            "top_mm": self.top_mm.cpu()[obs].contiguous(),
        }
        if self.evidence is not None:  # int16 sums (never past EVIDENCE_MAX), 2 bytes a class
            tensors["evidence"] = self.evidence.cpu()[obs].contiguous()
        meta = {
            "format": "sparse-3" if self.evidence is None else "sparse-4",
            "geom": json.dumps(self.geom.to_dict()),
            "temporal_shift": str(self.temporal.shift),
            "n_frames": str(self.temporal.n_frames),
            "mem_dim": str(self.features.shape[1]),
            "quant": str(quant),
        }
        if quant:
            if not 0 < quant <= 127:
                raise ValueError(f"quant must be in 1..127 for int8, not {quant}")
            q = torch.round(feats * quant)
            if not torch.equal(q / quant, feats):
                raise ValueError(
                    f"memory features are not on the 1/{quant} grid; save with quant=0"
                )
            tensors["features_q"] = q.to(torch.int8).contiguous()
        else:
            tensors["features"] = feats.contiguous()
        save_file(tensors, str(path), metadata=meta)

    @classmethod
    def load(cls, path: str | Path, device: str | torch.device = "cpu") -> SceneMemory:
        with safe_open(str(path), framework="pt") as f:
            meta = f.metadata() or {}
        t = load_file(str(path))
        geom = MapGeometry(**json.loads(meta["geom"]))
        shift, n_frames = int(meta["temporal_shift"]), int(meta["n_frames"])
        if meta.get("format") not in ("sparse-2", "sparse-3", "sparse-4"):  # the first: dense
            temporal = TemporalState(t["temporal_bits"].to(device), shift, n_frames)
            return cls(geom, t["features"].to(device), t["observed"].to(device), temporal)
        n = geom.rows * geom.cols
        obs = np.unpackbits(t["observed_packed"].numpy(), count=n, bitorder="little")
        observed = torch.from_numpy(obs.astype(bool))
        quant = int(meta["quant"])
        feats = t["features_q"].float() / quant if quant else t["features"]
        features = torch.zeros(n, int(meta["mem_dim"]))
        features[observed] = feats
        bits = torch.zeros(n, t["temporal_bits"].shape[1], dtype=torch.uint8)
        bits[observed] = t["temporal_bits"]
        temporal = TemporalState(bits.to(device), shift, n_frames)
        top = torch.zeros(n, dtype=torch.int32)
        if "top_mm" in t:  # sparse-3 and after
            top[observed] = t["top_mm"]
        evidence = None
        if "evidence" in t:  # sparse-4
            evidence = torch.zeros(n, t["evidence"].shape[1], dtype=torch.int16)
            evidence[observed] = t["evidence"]
            evidence = evidence.to(device)
        return cls(geom, features.to(device), observed.to(device), temporal, top.to(device),
                   evidence)  # fmt: skip


@dataclass(frozen=True)
class MemoryConfig:
    """feat_dim: egocentric feature channels in; mem_dim: memory channels; decoder_widths: the
    decoder's conv widths (SMNet: 128, 64, 48, 48), the first with a ``first_kernel`` kernel;
    batch_norm: BN after each conv as SMNet (False: conv biases only, so a cell's class does not
    depend on how much unobserved map a batch happened to hold, which BN's batch statistics do);
    context_widths: the context branch's widths, one stride-2 level each (empty: none), see
    `ContextBranch`; height_input: the decoder (and the branch) also read
    `SceneMemory.height_map` as one more input channel, after the memory's."""

    feat_dim: int = 64
    mem_dim: int = 64
    decoder_widths: tuple[int, ...] = (64, 48, 48)
    first_kernel: int = 7
    num_classes: int = PAPER_NUM_CLASSES  # void + the categories it knows (checkpoints keep theirs)
    batch_norm: bool = True
    context_widths: tuple[int, ...] = ()
    height_input: bool = False


class ContextBranch(nn.Module):
    """Top-down context for the memory decoder: a U-Net over the memory (per level a stride-2
    3x3 conv and a 3x3 conv, ReLU after each; back up by 2x2 transposed convs with additive
    skips), whose full-resolution output is added to the decoder's last hidden layer.

    No biases anywhere, so an all-zero (never observed) region of the memory stays exactly
    zero through the branch: a crop holding every observed cell, its corner on the
    ``2 ** levels`` lattice, gives the whole map's values whatever the branch's reach (the fast
    answer path decodes such a crop). The last transposed conv starts at zero, so a decoder
    that gains the branch computes what it did before."""

    def __init__(self, cin: int, widths: tuple[int, ...], out: int) -> None:
        super().__init__()
        self.down = nn.ModuleList()
        c = cin
        for w in widths:
            self.down.append(nn.Sequential(
                nn.Conv2d(c, w, 3, 2, 1, bias=False), nn.ReLU(True),
                nn.Conv2d(w, w, 3, 1, 1, bias=False), nn.ReLU(True)))  # fmt: skip
            c = w
        outs = (out, *widths[:-1])
        self.up = nn.ModuleList(
            nn.ConvTranspose2d(widths[i], outs[i], 2, 2, bias=False) for i in range(len(widths))
        )
        nn.init.zeros_(self.up[0].weight)

    @property
    def levels(self) -> int:
        return len(self.down)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        skips = [x]
        for d in self.down:
            skips.append(d(skips[-1]))
        h = skips.pop()
        for i in reversed(range(self.levels)):
            s = skips.pop()
            h = self.up[i](h)[..., : s.shape[-2], : s.shape[-1]]
            if i:  # the full-resolution output is added to the decoder's hidden layer
                h = torch.relu(h + s)
        return h


class SceneMemoryModel(nn.Module, Checkpointable):
    """Shared per-cell GRU update and the top-down semantic decoder (see the module docstring)."""

    config_class = MemoryConfig

    def __init__(self, config: MemoryConfig | None = None) -> None:
        super().__init__()
        self.config = cfg = config or MemoryConfig()
        self.gru = nn.GRUCell(cfg.feat_dim, cfg.mem_dim)
        for p in self.gru.parameters():
            nn.init.uniform_(p, -0.01, 0.01)
        layers: list[nn.Module] = []
        cin = self.in_channels
        for i, w in enumerate(cfg.decoder_widths):
            k = cfg.first_kernel if i == 0 else 3
            layers.append(nn.Conv2d(cin, w, k, 1, k // 2, bias=not cfg.batch_norm))
            if cfg.batch_norm:
                layers.append(nn.BatchNorm2d(w))
            layers.append(nn.ReLU(True))
            cin = w
        layers.append(nn.Conv2d(cin, cfg.num_classes, 1))
        self.decoder = nn.Sequential(*layers)
        self.context = (
            ContextBranch(self.in_channels, cfg.context_widths, cin) if cfg.context_widths else None
        )

    @property
    def in_channels(self) -> int:
        """The decoder's input channels: the memory's, and the height map's if it reads it."""
        return self.config.mem_dim + int(self.config.height_input)

    def decoder_input(
        self, state: SceneMemory, box: tuple[int, int, int, int] | None = None
    ) -> torch.Tensor:
        """(1, in_channels, rows, cols) what `decode` reads of a memory: its features and, with
        ``height_input``, its `SceneMemory.height_map` (``box``: those rows and columns only).
        Zero on never-observed cells, as the memory is."""
        x = state.feature_map()
        if box is not None:
            x = x[..., box[0] : box[1], box[2] : box[3]]
        if not self.config.height_input:
            return x
        return torch.cat([x, state.height_map(box)], dim=1)

    def step(
        self,
        state: SceneMemory,
        proj: Projection,
        quant: int = 0,
        gate_m: float | None = None,
        probs: torch.Tensor | None = None,
    ) -> torch.Tensor:
        """`update` ``state`` by ``proj`` and `SceneMemory.record` it: the one way frames enter
        a memory. ``probs`` (N, K) int32: the winning pixels' `quantise_probs`, required by a
        memory that keeps class evidence and refused by one that does not. Returns the new
        features (differentiable when grad is enabled)."""
        if (state.evidence is None) != (probs is None):
            raise ValueError(
                "a memory with class evidence needs the winners' probabilities"
                if probs is None
                else "this memory keeps no class evidence"
            )
        new = self.update(state.features, proj, quant, state.observed, state.top_mm, gate_m,
                          state.evidence, probs)  # fmt: skip
        state.record(proj, new)
        return new

    def update(
        self,
        features: torch.Tensor,
        proj: Projection,
        quant: int = 0,
        observed: torch.Tensor | None = None,
        top_mm: torch.Tensor | None = None,
        gate_m: float | None = None,
        evidence: torch.Tensor | None = None,
        probs: torch.Tensor | None = None,
    ) -> torch.Tensor:
        """Run the GRU on each frame's observed cells in frame order.

        features: (n_cells, mem_dim) memory; proj: a `Projection` of ``feat_dim`` features;
        quant: > 0 snaps each new state to multiples of 1 / quant (GRU states lie in (-1, 1),
        so 127 is exactly int8: `SceneMemory.save` then stores 1 byte a channel, losslessly).
        observed, top_mm: the memory's (n_cells,) observed mask (read) and highest points in
        mm (updated in place, frame by frame; both or neither); with ``gate_m`` a cell already
        observed is updated only by a point at most ``gate_m`` below the highest it has seen
        (the map is of top surfaces, as the ground truth's: the floor seen under a table's
        edge does not overwrite the table). Returns the new (n_cells, mem_dim) memory;
        unobserved cells unchanged. Out of place (differentiable) when grad is enabled, in
        place otherwise.

        evidence (n_cells, K) int16, with ``probs`` (N, K) int32 (`quantise_probs` of the
        winning pixels, ``proj``'s rows), and observed and top_mm: the class evidence, updated
        in place frame by frame: a cell seen for the first time, or by a point more than
        ``gate_m`` above the highest it has seen (a surface over what was seen before, which
        the earlier views were of), starts again from the point's probabilities; one within
        ``gate_m`` of its highest adds them; one lower (under the gate) is ignored, as the GRU
        ignores it. Without ``gate_m`` every later point adds. A cell whose largest sum passes
        `EVIDENCE_MAX` has its sums halved.
        """
        if (observed is None) != (top_mm is None) or (gate_m is not None and top_mm is None):
            raise ValueError("give the memory's observed mask and top_mm together (the height "
                             "gate needs both)")  # fmt: skip
        if (evidence is None) != (probs is None) or (evidence is not None and top_mm is None):
            raise ValueError("class evidence needs the winners' probabilities, the observed "
                             "mask and top_mm")  # fmt: skip
        gate_mm = None if gate_m is None else round(gate_m * 1000.0)
        bounds = proj.frame_bounds().tolist()
        inplace = not torch.is_grad_enabled()
        x_all = proj.feats.to(features.dtype)
        height_mm = None
        if top_mm is not None:
            height_mm = torch.round(proj.height_m * 1000.0).to(torch.int32)
            seen = observed.clone()
        for i in range(proj.n_frames):
            lo, hi = bounds[i], bounds[i + 1]
            if lo == hi:
                continue
            cells, x = proj.cell[lo:hi], x_all[lo:hi]
            if height_mm is not None:
                hm, old, was = height_mm[lo:hi], top_mm[cells], seen[cells]
                top_mm[cells] = torch.where(was, torch.maximum(old, hm), hm)
                seen[cells] = True
                if evidence is not None:
                    _add_evidence(evidence, cells, probs[lo:hi], hm, old, was, gate_mm)
                if gate_mm is not None:
                    keep = ~was | (hm >= old - gate_mm)
                    if not bool(keep.all()):
                        cells, x = cells[keep], x[keep]
                        if cells.numel() == 0:
                            continue
            h = self.gru(x, features[cells])  # (n, mem_dim)
            if quant:
                h = torch.round(h * quant) / quant
            if inplace:
                features.index_copy_(0, cells, h)
            else:
                features = features.index_copy(0, cells, h)
        return features

    def decode(self, memory_map: torch.Tensor) -> torch.Tensor:
        """memory_map: (B, in_channels, H, W), `decoder_input` -> top-down class logits (B,
        num_classes, H, W)."""
        if self.context is None:
            return self.decoder(memory_map)
        hidden = self.decoder[:-1](memory_map) + self.context(memory_map)
        return self.decoder[-1](hidden)

    def class_probs(self, memory_map: torch.Tensor, observed: torch.Tensor) -> torch.Tensor:
        """The decoded map as the LingUNet's semantic input: (B, num_classes, H, W) softmax
        probabilities, zero on unobserved cells (``observed``: (B, H, W) or (H, W) bool), so a
        crop holding every observed cell with a margin of at least the local decoder's reach (4
        cells; the context branch's is unbounded, but it maps zeros to zeros: its corner on the
        branch's lattice) gives the whole map's values."""
        probs = torch.softmax(self.decode(memory_map).float(), dim=1)
        return probs * observed.reshape(-1, 1, *observed.shape[-2:]).to(probs.dtype)
