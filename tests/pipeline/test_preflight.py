"""Each stage's preflight (``preflight(session, params)`` in its module), called by ``python -m
pipeline validate``: a session refused by a stage for what its manifest already shows is refused
by ``validate`` too, with the stage's own line (``build_dem``: the DEM grid of ``survey.dem``)."""

from __future__ import annotations

import pytest

from pipeline.common.errors import StageFailure
from pipeline.engine.config import load_pipeline, load_preset, preflight
from pipeline.session.manifest import load_session
from tests.conftest import minimal_manifest, run_cli, write_minimal_session


def _session(tmp_path, x_mm, y_mm, cell_mm):
    m = minimal_manifest()
    m["survey"]["dem"] = {"x_mm": list(x_mm), "y_mm": list(y_mm), "cell_mm": cell_mm}
    return write_minimal_session(tmp_path / "s", m)


def test_validate_refuses_a_dem_grid_build_dem_would_refuse(tmp_path):
    """3000 x 3000 cells of 1 mm (9 million, over build_dem's max_cells 4 million): exit 2 with the
    stage's line, no traceback; before, validate said ok and the run stopped at build_dem."""
    root = _session(tmp_path, (-1500, 1500), (0, 3000), 1.0)
    r = run_cli("validate", str(root))
    assert r.returncode == 2, r.stdout + r.stderr
    assert r.stderr.strip().splitlines()[-1] == "error: session.yaml: survey.dem: 3000x3000 cells exceed 4000000"
    assert "Traceback" not in r.stderr


def test_preflight_uses_the_preset_and_passes_a_usual_grid(tmp_path):
    """The same grid at preset ``fast`` (cells twice as large: 1500 x 1500) passes; a 3 x 3 grid (the
    spike filter would remove it whole) is refused; the bench's usual grid passes."""
    big = load_session(_session(tmp_path / "a", (-1500, 1500), (0, 3000), 1.0))
    preflight(load_pipeline(None, load_preset("fast")), big)
    with pytest.raises(StageFailure) as ei:
        preflight(load_pipeline(), big)
    assert ei.value.where == "session.yaml: survey.dem"
    tiny = load_session(_session(tmp_path / "b", (0, 15), (500, 515), 5.0))
    with pytest.raises(StageFailure, match="3x3 cells: the spike filter"):
        preflight(load_pipeline(), tiny)
    preflight(load_pipeline(), load_session(_session(tmp_path / "c", (-600, 600), (450, 1250), 5.0)))
    assert run_cli("validate", str(tmp_path / "c" / "s")).returncode == 0
