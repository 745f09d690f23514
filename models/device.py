"""Where the models run: the ``--device`` setting (``auto``, ``cpu``, ``cuda``, ``cuda:N``).

``auto`` is CUDA's first device when this torch build has CUDA and a device is visible, else the
CPU. Asking for CUDA where there is none is an error that says why (`DeviceUnavailable`), never
a silent fall back to the CPU; a spec that is none of the forms names the accepted ones
(`DeviceSpecError`). Both are ``ValueError``\\s, so a CLI maps them to exit 2 with the message.
"""

from __future__ import annotations

import re

import torch

__all__ = [
    "DEVICE_FORMS",
    "DeviceSpecError",
    "DeviceUnavailable",
    "check_device_spec",
    "describe_device",
    "resolve_device",
]

DEVICE_FORMS = "auto, cpu, cuda or cuda:N (N a device index)"
_SPEC = re.compile(r"auto|cpu|cuda(?::(\d+))?")


class DeviceSpecError(ValueError):
    """A ``--device`` value that is none of the accepted forms."""

    def __init__(self, spec: str) -> None:
        super().__init__(f"--device {spec!r}: expected {DEVICE_FORMS}")
        self.spec = spec


class DeviceUnavailable(ValueError):
    """A CUDA device asked for where this machine or this torch build has none."""

    def __init__(self, spec: str, reason: str) -> None:
        super().__init__(f"--device {spec}: {reason}")
        self.spec = spec
        self.reason = reason


def check_device_spec(spec: str) -> str:
    """``spec`` normalised (stripped, lower case) when it is one of the accepted forms;
    `DeviceSpecError` otherwise. Does not look for a device (settings validate with it)."""
    norm = spec.strip().lower()
    if _SPEC.fullmatch(norm) is None:
        raise DeviceSpecError(spec)
    return norm


def resolve_device(spec: str) -> torch.device:
    """The torch device for ``spec`` (module docstring): ``auto`` -> ``cuda:0`` when CUDA is
    usable, else ``cpu``; ``cuda`` / ``cuda:N`` -> that device, or `DeviceUnavailable` naming
    why it is not there (a CPU-only torch build, no visible device, an index past the count)."""
    norm = check_device_spec(spec)
    if norm == "cpu":
        return torch.device("cpu")
    if norm == "auto":
        return torch.device("cuda", 0) if torch.cuda.is_available() else torch.device("cpu")
    m = _SPEC.fullmatch(norm)
    assert m is not None
    index = int(m.group(1)) if m.group(1) is not None else 0
    if torch.version.cuda is None:
        raise DeviceUnavailable(norm, f"this torch build has no CUDA (torch {torch.__version__})")
    count = torch.cuda.device_count() if torch.cuda.is_available() else 0
    if count == 0:
        raise DeviceUnavailable(norm, f"no CUDA device is visible (torch {torch.__version__}, "
                                      f"CUDA {torch.version.cuda})")  # fmt: skip
    if index >= count:
        raise DeviceUnavailable(norm, f"CUDA device {index} asked for, {count} visible "
                                      f"(cuda:0 to cuda:{count - 1})")  # fmt: skip
    return torch.device("cuda", index)


def describe_device(device: torch.device) -> dict[str, str | int | float]:
    """What the JSONs record of a device: ``{"device": "cpu"}``, or for CUDA its index, name,
    memory (GiB), compute capability and the CUDA version torch was built with."""
    if device.type != "cuda":
        return {"device": str(device)}
    index = device.index if device.index is not None else torch.cuda.current_device()
    props = torch.cuda.get_device_properties(index)
    return {
        "device": f"cuda:{index}",
        "gpu": props.name,
        "gpu_memory_gib": round(props.total_memory / 2**30, 1),
        "compute_capability": f"{props.major}.{props.minor}",
        "cuda": str(torch.version.cuda),
    }
