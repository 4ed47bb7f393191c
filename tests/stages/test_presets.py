"""The shipped presets on a real DEM build (bench_small, true geometry, scored against truth):
``fast`` gives the coarser grid it promises at a usable accuracy, ``careful`` is at least as
accurate as the defaults."""

from __future__ import annotations

from pathlib import Path

import pytest

import stages.build_dem as build_dem
from pipeline.common.io import read_json
from pipeline.engine.config import load_preset
from pipeline.qa.evaluate import score_dem
from tests.stages.test_build_dem import dem_run, dem_score, make_ctx  # noqa: F401  (session fixtures)


def _build(dem_run, preset: str, tmp_path: Path) -> tuple[dict, dict]:  # noqa: F811
    dem_out, _, session = dem_run
    params = build_dem.Params(**load_preset(preset)["build_dem"])
    geom = (dem_out.parent / "geometry" / "orientation.json", dem_out.parent / "geometry" / "registration.json")
    out = tmp_path / "out"
    build_dem.run(make_ctx(session, geom, out, params))
    truth = read_json(session.root / "truth" / "truth.json")      # as dem_score: the truth's cameras and sun
    return read_json(out / "dem/dem.json"), score_dem(out, session.root / "truth", truth)


def test_fast_preset_dem(dem_run, dem_score, bench_small_session: Path, tmp_path: Path):  # noqa: F811
    meta, score = _build(dem_run, "fast", tmp_path)
    assert meta["cell_mm"] == 10.0
    # measured: 1.67 mm RMSE, completeness 0.970 (defaults: 1.62 mm, 0.967)
    assert meta["shape"][0] * 2 == pytest.approx(read_json(dem_run[0] / "dem/dem.json")["shape"][0], abs=1)
    assert score["rmse_mm"] <= 2.5, score
    assert score["completeness"] >= 0.85, score


def test_careful_preset_dem(dem_run, dem_score, bench_small_session: Path, tmp_path: Path):  # noqa: F811
    meta, score = _build(dem_run, "careful", tmp_path)
    assert meta["cell_mm"] == 5.0
    # measured: 1.56 mm against 1.62 mm, completeness 0.971 against 0.967
    assert score["rmse_mm"] <= dem_score["rmse_mm"], (score, dem_score)
    assert score["completeness"] >= dem_score["completeness"] - 0.005, (score, dem_score)
