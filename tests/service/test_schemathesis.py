"""schemathesis against the OpenAPI document of the real server: every check but the one that
wants schema-valid input accepted (a question or an MCAP file can be well-typed and still
meaningless: those answer 4xx by design). CI runs a small number of cases; the full run is
``schemathesis run http://HOST/openapi.json --checks all --max-examples 60`` (docs/api.md)."""

from __future__ import annotations

import os
import shutil
import subprocess
from pathlib import Path

import pytest

from service._local_server import local_server

EXAMPLES = int(os.environ.get("EMQA_SCHEMATHESIS_EXAMPLES", "8"))


@pytest.mark.slow
def test_no_server_errors_and_responses_as_documented(tmp_path: Path) -> None:
    exe = shutil.which("schemathesis")
    if exe is None:
        if os.environ.get("CI"):
            pytest.fail("schemathesis missing: it is in the dev extra")
        pytest.skip("schemathesis not installed")
    args = ["--data-dir", str(tmp_path / "data"), "--allow-untrained", "--random-init-preset",
            "tiny", "--weights-dir", str(tmp_path / "none")]  # fmt: skip
    with local_server(args, tmp_path / "server.log") as client:
        run = subprocess.run(
            [exe, "run", f"{str(client.base_url).rstrip('/')}/openapi.json", "--checks", "all",
             "--exclude-checks", "positive_data_acceptance", "--max-examples", str(EXAMPLES),
             "--seed", "1"],
            capture_output=True, text=True, timeout=600,
        )  # fmt: skip
    assert run.returncode == 0, run.stdout[-4000:]
    assert "generated" in run.stdout
