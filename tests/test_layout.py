"""The layout holds: the served path (a recording through the tour store and the models into a
memory and out as answers) needs neither the synthetic world (`sim/`) nor the lab (`lab/`)."""

from __future__ import annotations

import subprocess
import sys


def test_the_service_and_its_models_import_without_the_world_or_the_lab() -> None:
    """test that importing the app, every model module and the stores loads no module of
    sim/ or lab/ (a fresh interpreter, so nothing imported by other tests counts)."""
    code = (
        "import sys, pkgutil, importlib, models, storage\n"
        "import service.app, service.answers, service.engine, service.ingest, service.routes\n"
        "for pkg in (models, storage):\n"
        "    for m in pkgutil.iter_modules(pkg.__path__):\n"
        "        importlib.import_module(f'{pkg.__name__}.{m.name}')\n"
        "print(sorted(m for m in sys.modules if m.split('.')[0] in ('sim', 'lab')))\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "[]", out.stdout
