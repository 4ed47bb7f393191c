"""The survey pair's turn check (``build_dem.survey_yaw``, issue 20): the row model of
:func:`pipeline.photogrammetry.survey_checks.fit_turn` on exact projections of a right camera
turned about the rectified vertical, with pixel noise and gross mismatches."""

from __future__ import annotations

from types import SimpleNamespace

import numpy as np
import pytest

from pipeline.photogrammetry.survey_checks import PairParams, fit_turn, turn_check

F, CX, CY = 725.0, 511.5, 511.5
RECT = SimpleNamespace(f_px=F, cx=CX, cy=CY)   # the three fields fit_turn reads of a Rectification


def _pair_rows(yaw_deg: float, n: int = 2500, noise_px: float = 0.1, outliers: float = 0.05, seed: int = 0):
    """Rectified right positions (N, 2) px and row residuals dy = left row − right row (N,) px of
    matches whose right camera is turned by ``yaw_deg`` about the rectified y axis (rays rotated
    exactly, then projected), with Gaussian noise and a fraction of mismatches off by up to 30 px."""
    rng = np.random.default_rng(seed)
    x, y = rng.uniform(-0.65, 0.65, n), rng.uniform(-0.65, 0.65, n)        # normalized, the 1024² image
    t = np.radians(yaw_deg)
    den = -x * np.sin(t) + np.cos(t)
    xr, yr = (x * np.cos(t) + np.sin(t)) / den, y / den
    dy = F * (y - yr) + rng.normal(0.0, noise_px, n) * np.sqrt(2.0)
    bad = rng.random(n) < outliers
    dy[bad] += rng.uniform(-30.0, 30.0, bad.sum())
    uv = np.stack([F * xr + CX, F * yr + CY], 1)
    return uv, dy


@pytest.mark.parametrize("yaw", [0.0, 0.1, 0.3, -1.0, 2.0])
def test_fit_recovers_the_turn(yaw: float):
    """The estimate is within 5 of its own σ plus 2 % of the turn (the small-angle model) of the
    true turn, and σ is about what 2500 matches at 0.14 px give (below 0.005°)."""
    uv, dy = _pair_rows(yaw)
    fit = fit_turn(dy, uv, np.ones(len(dy), bool), RECT)
    assert fit.sigma_fit_deg < 0.005
    assert abs(fit.yaw_deg - yaw) <= 5 * fit.sigma_fit_deg + 0.02 * abs(yaw), fit
    assert fit.n_used >= 0.9 * len(dy)


def test_check_separates_a_turn_of_0_3_deg_from_none():
    """turn_check: no turn passes with a wide margin, 0.3° fails (the default σ without a rig
    covariance: 0.02° ⊕ 0.02° floor, threshold 5 σ ≈ 0.14°), naming both survey images."""
    for yaw, want in ((0.0, "pass"), (0.3, "fail"), (-0.3, "fail")):
        uv, dy = _pair_rows(yaw, seed=3)
        c = turn_check(fit_turn(dy, uv, np.ones(len(dy), bool), RECT), None)
        assert c.result == want, c
        assert c.name == "build_dem.survey_yaw" and c.files == ["survey/left.png", "survey/right.png"]
    assert 0.1 < c.threshold < 0.2
    assert "right camera moved" in c.evidence


def test_too_few_matches_is_skipped_not_refused():
    uv, dy = _pair_rows(0.0, n=10)
    c = turn_check(fit_turn(dy, uv, np.ones(len(dy), bool), RECT, PairParams()), 0.01)
    assert c.result == "skipped"
