"""Fixtures for the simulator tests: one cached bench_small render per code version."""
from __future__ import annotations

import json
from pathlib import Path

import pytest
import yaml

from tests.conftest import rendered


class Session:
    """A rendered session folder with its manifest and truth loaded."""

    def __init__(self, path: Path) -> None:
        self.path = path
        self.manifest = yaml.safe_load((path / "session.yaml").read_text())
        self.truth = json.loads((path / "truth" / "truth.json").read_text())


@pytest.fixture(scope="session")
def small() -> Session:
    """The bench_small session (rendered once, then cached under .cache/sessions)."""
    return Session(rendered("bench_small"))
