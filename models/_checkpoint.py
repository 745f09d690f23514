"""Checkpoint files shared by every model: safetensors with the config as JSON in the metadata.

A checkpoint holds ``{"config": asdict(cfg), "state_dict": module.state_dict()}``; on disk the
state dict is the safetensors payload and the config sits in the metadata under ``"config"``
(JSON), next to ``"kind"`` (the model's class name), so a file names what it holds.
"""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path
from typing import Any, Self, TypeVar

import torch
from safetensors.torch import load_file, safe_open, save_file
from torch import nn

__all__ = [
    "CheckpointError",
    "Checkpointable",
    "config_from_dict",
    "load_checkpoint",
    "save_checkpoint",
]


C = TypeVar("C")


class CheckpointError(ValueError):
    """A checkpoint file that is not for the model asked to load it."""


def config_from_dict(cls: type[C], d: dict[str, Any]) -> C:
    """Rebuild a frozen config dataclass from its ``asdict`` form (JSON lists back to tuples)."""
    names = {f.name for f in dataclasses.fields(cls)}  # type: ignore[arg-type]
    unknown = sorted(set(d) - names)
    if unknown:
        raise CheckpointError(f"{cls.__name__} has no fields {unknown}")
    return cls(**{k: tuple(v) if isinstance(v, list) else v for k, v in d.items()})


def save_checkpoint(path: str | Path, module: nn.Module, config: Any) -> None:
    """Write ``module``'s state dict and ``asdict(config)`` to a safetensors file."""
    state = {k: v.detach().contiguous().cpu() for k, v in module.state_dict().items()}
    meta = {"config": json.dumps(dataclasses.asdict(config)), "kind": type(module).__name__}
    save_file(state, str(path), metadata=meta)


def load_checkpoint(
    path: str | Path, device: str | torch.device = "cpu"
) -> tuple[str, dict[str, Any], dict[str, torch.Tensor]]:
    """Read ``(kind, config dict, state dict)`` from a file written by `save_checkpoint`, the
    tensors read straight onto ``device``."""
    with safe_open(str(path), framework="pt") as f:
        meta = f.metadata() or {}
    if "config" not in meta:
        raise CheckpointError(f"{path}: no config in the safetensors metadata")
    state = load_file(str(path), device=str(torch.device(device)))
    return meta.get("kind", ""), json.loads(meta["config"]), state


class Checkpointable:
    """Mixin for an ``nn.Module`` built from one frozen config held as ``self.config``."""

    config: Any
    config_class: type

    def save_checkpoint(self, path: str | Path) -> None:
        """Write this model (config + weights) to ``path`` (safetensors)."""
        assert isinstance(self, nn.Module)
        save_checkpoint(path, self, self.config)

    @classmethod
    def from_checkpoint(cls, path: str | Path, map_location: str | torch.device = "cpu") -> Self:
        """Build the model from a checkpoint's config and load its weights (strictly) on
        ``map_location``: the tensors are read onto it and the model moved there first, so
        the weights cross to a GPU once."""
        kind, cfg, state = load_checkpoint(path, map_location)
        if kind and kind != cls.__name__:
            raise CheckpointError(f"{path} holds a {kind}, not a {cls.__name__}")
        model = cls(config_from_dict(cls.config_class, cfg))  # type: ignore[call-arg]
        assert isinstance(model, nn.Module)
        model.to(map_location)
        model.load_state_dict(state, strict=True)
        return model
