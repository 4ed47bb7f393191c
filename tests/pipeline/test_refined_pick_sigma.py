"""The refined pick's σ against the simulator's truth (issue 20: no command beyond its own 3σ).

``refine_right_pick`` adds to the fit's σ the disagreement of its second-order and affine
warps beyond their noise (``model_disagreement_px``). On gzu_sectors_small (1024², rendered)
the fit's own σ missed T01's error by 4.1 σ (0.42 px, σ 0.10 px) and the session's command
for it landed 1.08 × its stated 3σ radius away; here every pick of the session with a true
point (5 targets, 40 manual picks) is refined on the true rig and compared with truth.
"""
from __future__ import annotations

import importlib.util
import math
from pathlib import Path

import numpy as np
import pytest

from pipeline.photogrammetry.targets import Refinement, _Fit, model_disagreement_px
from tests.conftest import rendered

ROOT = Path(__file__).resolve().parents[2]


def _fit(s: float, sigma: float) -> _Fit:
    return _Fit(s, sigma, np.zeros(2), np.array([1.0, 0.0]), np.eye(2), 0.99)


def test_model_disagreement_counts_only_what_the_noise_does_not_explain():
    """Nested fits differing by their noise (Δ² = σ₁² − σ₂²) add nothing; a larger Δ adds its excess."""
    assert model_disagreement_px(_fit(0.1, 0.10), _fit(0.1 - math.sqrt(0.10 ** 2 - 0.06 ** 2), 0.06)) == \
        pytest.approx(0.0, abs=1e-9)
    assert model_disagreement_px(_fit(0.42, 0.10), _fit(0.12, 0.06)) == \
        pytest.approx(math.sqrt(0.3 ** 2 - (0.10 ** 2 - 0.06 ** 2)))
    assert model_disagreement_px(_fit(0.42, 0.10), None) == 0.0


@pytest.fixture(scope="module")
def sectors_rows() -> list[dict]:
    spec = importlib.util.spec_from_file_location("trust_picks", ROOT / "bench" / "trust_picks.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod.true_rig_errors(rendered(str(ROOT / "bench" / "scenes" / "gzu_sectors_small.yaml"), truth_only=True))


def test_refined_picks_within_their_sigma_on_gzu_sectors_small(sectors_rows):
    """Every refined pick's error along the epipolar curve within 3 of its stated σ, their RMS
    ≤ 1.2 σ, and no σ above 0.5 px (measured: RMS 0.61, max 1.36, median σ 0.15 px; the fit's
    own σ: RMS 0.91, max 4.09 (T01))."""
    rows = [r for r in sectors_rows if "pipeline" in r]
    assert len(rows) >= 40
    z = np.array([abs(r["pipeline"]["along_px"]) / r["pipeline"]["sigma_px"] for r in rows])
    sig = np.array([r["pipeline"]["sigma_px"] for r in rows])
    assert z.max() < 3.0, [(r["id"], round(float(v), 2)) for r, v in zip(rows, z) if v >= 3.0]
    assert math.sqrt(float(np.mean(z ** 2))) <= 1.2
    assert sig.max() < 0.5 and float(np.median(sig)) < 0.25
    t01 = next(r for r in rows if r["id"] == "T01")["pipeline"]
    assert abs(t01["along_px"]) / t01["fit_sigma_px"] > 3.0       # the case the added part is for
    assert abs(t01["along_px"]) / t01["sigma_px"] < 2.0


def test_refinement_record_keeps_its_model_part():
    """The record says how much of its σ is the warps' disagreement (0 by default)."""
    r = Refinement(True, None, np.zeros(2), 0.0, 0.1, 0.99, np.array([1.0, 0.0]))
    assert r.model_sigma_px == 0.0
