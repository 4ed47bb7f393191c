"""The χ² and Student-t tail functions the checks use, from :mod:`scipy.special`.

``scipy.stats`` draws the same numbers from these very functions (``chi2.sf`` is ``chdtrc``,
``chi2.ppf`` is ``2·gammaincinv(k/2, q)``, ``t.sf`` is ``stdtr(ν, −t)``: bit for bit the same,
tests/pipeline/test_distributions.py), but importing it costs 0.38 CPU s in each process that
runs a χ² test (issue 22: the import was a tenth of a 1024² session's engine start-up);
:mod:`scipy.special` is already loaded by scipy.optimize.
"""

from __future__ import annotations

from scipy import special


def chi2_sf(x: float, dof: float) -> float:
    """P(X > x) for X ~ χ²(dof): the p-value of a χ² statistic ``x``."""
    return float(special.chdtrc(dof, x))


def chi2_ppf(q: float, dof: float) -> float:
    """The ``q`` quantile of χ²(dof): the bound a χ² statistic exceeds with probability 1 − q."""
    return float(2.0 * special.gammaincinv(0.5 * dof, q))


def chi2_median(dof: float) -> float:
    """The median of χ²(dof) (≈ dof − 2/3)."""
    return chi2_ppf(0.5, dof)


def student_t_sf(t: float, nu: float) -> float:
    """P(T > t) for T ~ Student-t with ``nu`` degrees of freedom."""
    return float(special.stdtr(nu, -t))
