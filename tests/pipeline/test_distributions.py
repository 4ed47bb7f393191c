"""pipeline.common.distributions: the same numbers as scipy.stats, bit for bit (the checks'
bounds and p-values did not move when scipy.stats' import went)."""
from __future__ import annotations

import pytest
from scipy import stats

from pipeline.common.distributions import chi2_median, chi2_ppf, chi2_sf, student_t_sf


@pytest.mark.parametrize("dof", [1, 2, 3, 7, 12, 33, 120])
def test_chi2_as_scipy_stats(dof: int) -> None:
    for x in (0.01, 0.7, 2.0, 17.3, 250.0):
        assert chi2_sf(x, dof) == float(stats.chi2.sf(x, dof))
    for q in (0.5, 0.9, 0.99, 0.999, 0.9999, 1 - 1e-7):
        assert chi2_ppf(q, dof) == float(stats.chi2.ppf(q, dof))
    assert chi2_median(dof) == float(stats.chi2.median(dof))


@pytest.mark.parametrize("nu", [1.0, 2.5, 9.0, 60.0])
def test_student_t_as_scipy_stats(nu: float) -> None:
    for t in (0.0, 0.3, 2.5, 9.0):
        assert student_t_sf(t, nu) == float(stats.t.sf(t, nu))


def test_no_scipy_stats_in_the_stages() -> None:
    """No stage module pulls scipy.stats in (its import was 0.38 CPU s per process)."""
    import subprocess
    import sys

    code = ("import sys, stages.detect_marks, stages.orient, stages.register_arm, stages.build_dem, "
            "stages.build_manual_dem, stages.compute_targets, stages.map_placement, stages.align_lazma, "
            "stages.render_report, pipeline.qa.history; print('scipy.stats' in sys.modules)")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "False"
