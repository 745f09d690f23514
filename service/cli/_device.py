"""``--device`` and ``--cuda-precision``, shared by the commands that run models."""

from __future__ import annotations

import argparse

import torch

from models.device import DEVICE_FORMS, DeviceSpecError, check_device_spec, resolve_device
from models.pipeline import CudaPrecision

__all__ = ["add_device_options", "device_from"]


def _spec(value: str) -> str:
    try:
        return check_device_spec(value)
    except DeviceSpecError as e:
        raise argparse.ArgumentTypeError(str(e)) from None


def add_device_options(p: argparse.ArgumentParser, precision: bool = True) -> None:
    """Add ``--device`` (default auto: CUDA when there is one) and, with ``precision``,
    ``--cuda-precision`` to ``p``."""
    p.add_argument("--device", type=_spec, default="auto",
                   help=f"where the models run: {DEVICE_FORMS}; auto (default): CUDA's first "
                        "device when this machine and torch build have one, else the CPU; "
                        "asking for CUDA where there is none exits 2")  # fmt: skip
    if precision:
        p.add_argument("--cuda-precision", choices=[c.value for c in CudaPrecision],
                       default=CudaPrecision.BF16.value,
                       help="the fast path's autocast on CUDA (fp32: off)")  # fmt: skip


def device_from(args: argparse.Namespace) -> torch.device:
    """The device ``args.device`` names; `DeviceUnavailable` (exit 2 with its sentence, through
    `service.cli.main`) where it is not there."""
    return resolve_device(args.device)
