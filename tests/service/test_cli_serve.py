"""`emqa serve` and the service without trained weights: refused unless untrained models are
asked for."""

from __future__ import annotations

import shutil
from pathlib import Path

import pytest
from fastapi.testclient import TestClient

from service.app import create_app
from service.cli import main
from service.engine import WeightsMissing
from service.settings import DEFAULT_WEIGHTS_DIR, Settings
from tests.service._helpers import make_settings


def _no_checkpoints(tmp_path: Path) -> Path:
    """A folder with the shipped pipeline.json and none of the checkpoints."""
    d = tmp_path / "half"
    d.mkdir()
    shutil.copy(DEFAULT_WEIGHTS_DIR / "pipeline.json", d)
    return d


@pytest.mark.skipif(not (DEFAULT_WEIGHTS_DIR / "pipeline.json").is_file(), reason="no weights")
def test_serve_without_trained_weights_exits_2_naming_the_folder_and_what_it_lacks(
    tmp_path: Path, capsys
) -> None:
    """test that `emqa serve` with a missing folder, a file, an empty folder or a folder
    without the checkpoints exits 2 with a sentence naming the path and what is missing."""
    (tmp_path / "empty").mkdir()
    (tmp_path / "file").write_text("")
    cases = {
        tmp_path / "nonexistent": "the folder does not exist",
        tmp_path / "file": "it is not a folder",
        tmp_path / "empty": "it holds none of pipeline.json, encoder.safetensors",
        _no_checkpoints(tmp_path): "encoder.safetensors, memory.safetensors, "
        "lingunet.safetensors, question.safetensors missing",
    }
    for wdir, why in cases.items():
        args = ["serve", "--data-dir", str(tmp_path / "data"), "--weights-dir", str(wdir)]
        assert main(args) == 2
        err = capsys.readouterr().err
        assert f"no trained weights in {wdir}: {why}" in err, err
        assert "--allow-untrained" in err
    assert not (tmp_path / "data").exists()  # refused before the data folder is touched


def test_the_service_refuses_missing_weights_unless_untrained_models_are_allowed(
    tmp_path: Path,
) -> None:
    """test that the app raises WeightsMissing (naming the folder) without trained weights,
    and with allow_untrained serves untrained models that /health names as random-init."""
    refused = make_settings(tmp_path / "data", allow_untrained=False)
    with pytest.raises(WeightsMissing, match="no-weights: the folder does not exist"):
        create_app(refused)
    allowed = make_settings(tmp_path / "data2", allow_untrained=True)
    with TestClient(create_app(allowed)) as c:
        assert c.get("/health").json()["model"].startswith("random-init-")


def test_settings_refuse_untrained_models_by_default() -> None:
    """test that untrained models must be asked for: Settings' allow_untrained is off."""
    assert Settings().allow_untrained is False
