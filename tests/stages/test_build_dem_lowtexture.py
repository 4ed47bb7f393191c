"""build_dem on a low-texture render (``bench/scenes/lowtex10_small.yaml``: bench_small with the
terrain's albedo contrast at a tenth), with the true geometry: the DEM keeps its completeness with an
honest σ (the σ floor of the texture's bound and the slopes' uncertainty), and with the texture
test (``min_signal_z = 3``, off by default) the LAZMA box's plain grey top, where SGBM fills the
disparity by its smoothness penalties, gets (almost) no height. Bounds from ``bench/dem_texture.py`` and
``bench/dem_completeness.py`` on this render (BENCHMARKS.md, "Low texture")."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

import stages.build_dem as build_dem
from pipeline.artifacts import read_dem_raster
from pipeline.common.io import read_json
from pipeline.qa.evaluate import score_dem
from pipeline.session.manifest import load_session
from tests.conftest import ROOT, rendered
from tests.stages.test_build_dem import make_ctx, truth_on_grid, write_true_geometry

SCENE = ROOT / "tests" / "scenes" / "lowtex10_survey.yaml"
"""``bench/scenes/lowtex10_small.yaml`` with three registration poses instead of six: its survey pair,
picks and true DEM are byte-identical to lowtex10_small's (the test uses no registration image),
and it renders 14 images, not 20 (32.8 s CPU)."""
BOX_TOP_Z = -600.0
"""The LAZMA box's top face, OSKM Z (mm): ``lazma.window_center_oskm_mm`` of the scene."""


@pytest.fixture(scope="module")
def lowtex(tmp_path_factory) -> Path:
    """The rendered low-texture session (rendered once, then taken from the render cache)."""
    return rendered(str(SCENE), truth_only=True)


def _run(session_root: Path, work: Path, **params) -> tuple[dict, np.ndarray, np.ndarray]:
    """build_dem with the true geometry and ``params``: the DEM score, heights and true heights."""
    geom = write_true_geometry(session_root, work / "geometry")
    out = work / "out"
    build_dem.run(make_ctx(load_session(session_root, check_images=False), geom, out, build_dem.Params(**params)))
    truth = json.loads((session_root / "truth" / "truth.json").read_text())
    zt, _ = truth_on_grid(out, session_root)
    z = read_dem_raster(out / "dem" / "dem.tif", read_json(out / "dem" / "dem.json"))
    return score_dem(out, session_root / "truth", truth), z, zt


@pytest.fixture(scope="module")
def default_run(lowtex: Path, tmp_path_factory):
    return _run(lowtex, tmp_path_factory.mktemp("lowtex_default"))


@pytest.fixture(scope="module")
def tested_run(lowtex: Path, tmp_path_factory):
    """The same with the texture test (``min_signal_z = 3``)."""
    return _run(lowtex, tmp_path_factory.mktemp("lowtex_tested"), min_signal_z=3.0)


def test_low_texture_dem_is_complete_and_its_sigma_honest(default_run, tested_run):
    """Completeness ≥ 0.96 (measured 0.975), RMSE ≤ 4 mm (3.57), err/σ RMS in [0.85, 1.10] (0.976;
    1.36 before the texture bound on σ and the slopes' uncertainty: cells the matcher had filled
    smoothly, with σ of 0.04–2 mm for errors of 6–15 mm), beyond 3σ ≤ 0.8 % (0.37 %); with the
    texture test the same bounds hold (0.973, 3.54, 0.97, 0.36 %)."""
    for sc, _, _ in (default_run, tested_run):
        assert sc["completeness"] >= 0.96, sc
        assert sc["rmse_mm"] <= 4.0, sc
        assert 0.85 <= sc["normalized_rms"] <= 1.10, sc
        assert sc["frac_over_3sigma"] <= 0.008, sc


def test_plain_box_top_gets_no_guessed_heights_with_the_texture_test(default_run, tested_run):
    """Of the 310 cells on the box's plain top, ≤ 2 % get a height with the texture test (measured
    none), against ≥ 15 % without it, the default (61: 19.7 %), which are low on average by more
    than 1.5 mm (2.83 mm: the smoothness fill's bias)."""
    _, z, zt = tested_run
    _, z_off, _ = default_run
    top = np.abs(zt - BOX_TOP_Z) < 0.5
    assert top.sum() >= 300
    assert np.isfinite(z[top]).mean() <= 0.02
    kept = top & np.isfinite(z_off)
    assert kept.mean() / top.mean() >= 0.15
    assert float(np.mean(z_off[kept] - zt[kept])) < -1.5
