"""Options for the whole suite: ``--device`` (where the model tests run)."""

from __future__ import annotations

import pytest
import torch

from models.device import resolve_device


def pytest_addoption(parser: pytest.Parser) -> None:
    parser.addoption("--device", default="cpu",
                     help="where the model tests run: cpu (default), auto, cuda or cuda:N; "
                          "asking for CUDA where there is none stops the run with why")  # fmt: skip


def pytest_configure(config: pytest.Config) -> None:
    try:
        resolve_device(config.getoption("--device"))
    except ValueError as e:
        raise pytest.UsageError(str(e)) from None


@pytest.fixture(scope="session")
def device(pytestconfig: pytest.Config) -> torch.device:
    """The ``--device`` the tests that take it run their models on. On CUDA, TF32 is off for
    the session: the tests compare the fast path with the fp32 reference to 1e-5."""
    dev = resolve_device(pytestconfig.getoption("--device"))
    if dev.type == "cuda":
        torch.backends.cudnn.allow_tf32 = False
        torch.backends.cuda.matmul.allow_tf32 = False
    return dev
