"""``--device``: the accepted forms, CUDA asked for where there is none, and the CLI's exit 2."""

from __future__ import annotations

import subprocess
import sys

import pytest
import torch

from models.device import (
    DeviceSpecError,
    DeviceUnavailable,
    check_device_spec,
    describe_device,
    resolve_device,
)

NO_CUDA = not torch.cuda.is_available()


def test_cpu_and_auto_resolve_to_a_device_that_is_there() -> None:
    """test that ``cpu`` is the CPU, ``auto`` is CUDA's first device exactly when CUDA is
    usable, and the forms are read case- and space-insensitively."""
    assert resolve_device("cpu") == torch.device("cpu")
    assert resolve_device(" CPU ") == torch.device("cpu")
    want = torch.device("cuda", 0) if torch.cuda.is_available() else torch.device("cpu")
    assert resolve_device("auto") == want


@pytest.mark.parametrize("spec", ["gpu", "cuda:", "cuda:x", "cuda:-1", "cuda0", "", "mps", "tpu:0"])
def test_a_spec_that_is_none_of_the_forms_names_them(spec: str) -> None:
    """test that a garbage ``--device`` is refused with a sentence naming the accepted forms."""
    with pytest.raises(DeviceSpecError, match=r"expected auto, cpu, cuda or cuda:N"):
        resolve_device(spec)
    with pytest.raises(DeviceSpecError):
        check_device_spec(spec)


@pytest.mark.skipif(not NO_CUDA, reason="this machine has CUDA")
@pytest.mark.parametrize("spec", ["cuda", "cuda:0", "cuda:3"])
def test_cuda_without_cuda_says_why(spec: str) -> None:
    """test that asking for CUDA on a machine without it raises DeviceUnavailable saying
    whether the torch build lacks CUDA or no device is visible, never falling back."""
    with pytest.raises(DeviceUnavailable) as err:
        resolve_device(spec)
    msg = str(err.value)
    assert msg.startswith(f"--device {spec}: ")
    if torch.version.cuda is None:
        assert f"this torch build has no CUDA (torch {torch.__version__})" in msg
    else:
        assert "no CUDA device is visible" in msg


@pytest.mark.skipif(NO_CUDA, reason="needs CUDA")
def test_a_cuda_index_past_the_count_is_refused() -> None:
    """test that ``cuda:N`` with N past the visible devices names how many there are."""
    n = torch.cuda.device_count()
    with pytest.raises(DeviceUnavailable, match=f"{n} visible"):
        resolve_device(f"cuda:{n}")
    assert resolve_device(f"cuda:{n - 1}") == torch.device("cuda", n - 1)
    info = describe_device(torch.device("cuda", 0))
    assert info["device"] == "cuda:0" and info["gpu"]


def test_describe_names_the_device() -> None:
    """test that the JSONs' record of the CPU is its name."""
    assert describe_device(torch.device("cpu")) == {"device": "cpu"}


@pytest.mark.skipif(not NO_CUDA, reason="this machine has CUDA")
def test_the_cli_exits_2_with_the_sentence_for_cuda_without_cuda() -> None:
    """test that ``emqa bench --device cuda`` on a machine without CUDA exits 2 with the
    sentence saying why, before any work."""
    r = subprocess.run([sys.executable, "-m", "service.cli", "bench", "--device", "cuda",
                        "--quick"], capture_output=True, text=True, timeout=120)  # fmt: skip
    assert r.returncode == 2, r.stderr
    assert "emqa: error: --device cuda: " in r.stderr and "no CUDA" in r.stderr


@pytest.mark.skipif(not NO_CUDA, reason="this machine has CUDA")
@pytest.mark.parametrize("command", [["serve"], ["bench"], ["train", "--data", "nowhere"],
                                     ["eval", "real"]])  # fmt: skip
def test_every_model_command_refuses_cuda_without_cuda(command: list[str], capsys) -> None:
    """test that the commands that run models, given ``--device cuda:0``, exit 2 with the
    sentence through `service.cli.main`, and a garbage device is refused by the parser."""
    from service.cli import main

    assert main([*command, "--device", "cuda:0"]) == 2
    assert "--device cuda:0: " in capsys.readouterr().err
    with pytest.raises(SystemExit) as err:
        main([*command, "--device", "gpu"])
    assert err.value.code == 2 and "expected auto, cpu, cuda or cuda:N" in capsys.readouterr().err
