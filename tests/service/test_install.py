"""A non-editable install: the wheel carries the shipped weights and the service finds them."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]
SOURCES = ("service", "models", "lab", "storage", "sim", "weights")
# run by the installed interpreter from a folder outside the repository
HEALTH = """
import json, sys
from pathlib import Path
from fastapi.testclient import TestClient
import service
from service.app import create_app
from service.settings import DEFAULT_WEIGHTS_DIR, Settings
with TestClient(create_app(Settings(data_dir=Path(sys.argv[1])))) as c:
    health = c.get("/health").json()
print(json.dumps({"service": service.__file__, "weights": str(DEFAULT_WEIGHTS_DIR),
                  "model": health["model"]}))
"""


@pytest.mark.slow
@pytest.mark.skipif(not (ROOT / "weights" / "pipeline.json").is_file(), reason="no weights")
def test_an_installed_wheel_serves_the_shipped_weights(tmp_path: Path) -> None:
    """test that `pip install` of the built wheel into a fresh venv (outside the repository)
    finds the trained weights inside the installed package: /health names them, not an
    untrained random-init model."""
    src = tmp_path / "src"
    src.mkdir()
    for name in ("pyproject.toml", "README.md"):
        shutil.copy(ROOT / name, src)
    skip = shutil.ignore_patterns("__pycache__", ".train", "*.mcap", "*.egg-info")
    for name in SOURCES:
        shutil.copytree(ROOT / name, src / name, ignore=skip)
    run = {"check": True, "capture_output": True, "text": True, "timeout": 300}
    subprocess.run([sys.executable, "-m", "pip", "wheel", str(src), "--no-deps",
                    "--no-build-isolation", "-q", "-w", str(tmp_path / "dist")], **run)  # fmt: skip
    (wheel,) = (tmp_path / "dist").glob("emqa-*.whl")
    # torch and the other dependencies from this interpreter's packages, not downloaded again
    venv = tmp_path / "venv"
    subprocess.run([sys.executable, "-m", "venv", "--system-site-packages", "--without-pip",
                    str(venv)], **run)  # fmt: skip
    python = venv / "bin" / "python"
    subprocess.run([str(python), "-m", "pip", "install", "-q", "--no-deps", "--no-index",
                    "--force-reinstall", str(wheel)], **run)  # fmt: skip
    env = {k: v for k, v in os.environ.items() if k != "PYTHONPATH"}
    out = subprocess.run([str(python), "-c", HEALTH, str(tmp_path / "data")], cwd=tmp_path,
                         env=env, **run)  # fmt: skip
    got = json.loads(out.stdout.strip().splitlines()[-1])
    assert Path(got["service"]).is_relative_to(venv), got  # the installed copy, not the repo's
    assert Path(got["weights"]).is_relative_to(venv), got
    assert not got["model"].startswith("random-init"), got
    assert got["model"].startswith("weights-"), got
