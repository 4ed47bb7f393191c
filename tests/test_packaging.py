"""The project installed into .venv/ (``make setup``, editable): ``lunapipe`` and
``python -m pipeline`` work from any folder, with no PYTHONPATH."""

from __future__ import annotations

import os
import subprocess
from pathlib import Path

import pytest

from tests.conftest import ROOT

VENV = ROOT / ".venv" / "bin"


def _clean_env() -> dict[str, str]:
    env = {k: v for k, v in os.environ.items() if k not in ("PYTHONPATH", "VIRTUAL_ENV")}
    env["PATH"] = os.pathsep.join(p for p in env.get("PATH", "").split(os.pathsep) if ".venv" not in p)
    return env


@pytest.fixture(scope="module")
def venv() -> Path:
    if not (VENV / "lunapipe").exists():
        pytest.skip("no .venv/bin/lunapipe: run `make setup` (make test does)")
    return VENV


def test_lunapipe_from_another_folder(venv: Path, minimal_session: Path, tmp_path: Path):
    elsewhere = tmp_path / "elsewhere"
    elsewhere.mkdir()
    r = subprocess.run([str(venv / "lunapipe"), "validate", str(minimal_session)], cwd=elsewhere,
                       env=_clean_env(), capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr
    assert r.stdout.startswith("ok: minimal-0001:")
    r = subprocess.run([str(venv / "python"), "-m", "pipeline", "validate", str(tmp_path / "none")], cwd=elsewhere,
                       env=_clean_env(), capture_output=True, text=True, timeout=300)
    assert r.returncode == 2 and r.stderr.strip().endswith("session folder does not exist"), r.stderr


def test_the_venv_imports_this_checkout(venv: Path, tmp_path: Path):
    r = subprocess.run([str(venv / "python"), "-c", "import pipeline, stages, simulator; print(pipeline.__file__)"],
                       cwd=tmp_path, env=_clean_env(), capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr
    assert Path(r.stdout.strip()) == ROOT / "pipeline" / "__init__.py"
