"""Consistency checks (issue 20): one shape for every stage's "what I could predict, against what
the images show".

A check is built by a pure function of the photogrammetry layer that measures one thing and
returns one :class:`pipeline.artifacts.CheckRec` through :func:`at_most` / :func:`at_least`
(or :func:`skipped` when there is nothing to measure). The stage writes the records into its
artifact (``checks``), turns ``warn`` results into warnings (:func:`warnings_of`) and refuses
the input on a ``fail`` (:func:`enforce`: an :class:`InputFileError` naming the files and the
evidence, so exit 2). The report lists every check of every artifact on its first screen.

A threshold comes from the σ of what is compared (say which in ``threshold_basis``); a check
with a warning level below its refusal level warns between the two.
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Sequence
from typing import Literal

from pipeline.artifacts.base import CheckRec
from pipeline.common.errors import InputFileError

__all__ = ["at_most", "at_least", "skipped", "enforce", "warnings_of", "check_line"]


def _finite(x: float | None) -> float | None:
    if x is None:
        return None
    v = float(x)
    return v if math.isfinite(v) else None


def _judge(ok: bool, ok_warn: bool, refuse: bool) -> Literal["pass", "warn", "fail"]:
    """pass / warn / fail from the threshold test, the warning-level test and the check's mode."""
    if ok:
        return "pass" if ok_warn else "warn"
    return "fail" if refuse else "warn"


def _evidence(result: str, evidence: str, pass_evidence: str) -> str:
    """The evidence a record carries: ``evidence`` (what a miss suggests) unless it passed."""
    return pass_evidence if result == "pass" else evidence


def at_most(name: str, compares: str, measured: float, threshold: float, unit: str, *,
            warn_at: float | None = None, refuse: bool = True, threshold_basis: str = "",
            evidence: str = "", files: Sequence[str] = (), pass_evidence: str = "") -> CheckRec:
    """A check that passes when ``measured <= threshold``.

    Parameters
    ----------
    name : dotted name, stage first (``align_lazma.control_position``)
    compares : what is compared with what, in words
    measured, threshold : in ``unit``; a non-finite ``measured`` fails (it could not be measured
        although it should have been: use :func:`skipped` when there is nothing to measure)
    warn_at : a lower level above which the check warns (None: no warning level)
    refuse : False makes a miss a warning instead of a failure
    threshold_basis : where the threshold comes from (which σ, how many)
    evidence : one sentence for the operator, recorded when the result is not pass (what the miss
        suggests: a pass never carries it, so the record never reads as a failure on a pass)
    files : the session-relative input files the check is about
    pass_evidence : the sentence recorded instead on a pass (default none: the measured figure,
        threshold and basis say it)
    """
    m = _finite(measured)
    ok = m is not None and m <= threshold
    okw = ok and (warn_at is None or m <= warn_at)  # type: ignore[operator]
    res = _judge(ok, okw, refuse)
    return CheckRec(name=name, compares=compares, measured=m, threshold=float(threshold), unit=unit, result=res,
                    sense="at_most", threshold_basis=threshold_basis, evidence=_evidence(res, evidence, pass_evidence),
                    files=list(files))


def at_least(name: str, compares: str, measured: float, threshold: float, unit: str, *,
             warn_at: float | None = None, refuse: bool = True, threshold_basis: str = "",
             evidence: str = "", files: Sequence[str] = (), pass_evidence: str = "") -> CheckRec:
    """A check that passes when ``measured >= threshold`` (see :func:`at_most`; ``warn_at`` is
    then a higher level below which it warns)."""
    m = _finite(measured)
    ok = m is not None and m >= threshold
    okw = ok and (warn_at is None or m >= warn_at)  # type: ignore[operator]
    res = _judge(ok, okw, refuse)
    return CheckRec(name=name, compares=compares, measured=m, threshold=float(threshold), unit=unit, result=res,
                    sense="at_least", threshold_basis=threshold_basis, evidence=_evidence(res, evidence, pass_evidence),
                    files=list(files))


def skipped(name: str, compares: str, unit: str, why: str, files: Sequence[str] = ()) -> CheckRec:
    """A check with nothing to measure on this session (``why`` says so)."""
    return CheckRec(name=name, compares=compares, measured=None, threshold=None, unit=unit, result="skipped",
                    evidence=why, files=list(files))


def check_line(c: CheckRec) -> str:
    """One line: name, measured against threshold, and the evidence when it is not pass."""
    if c.result == "skipped":
        return f"{c.name}: not measured ({c.evidence})"
    op = "<=" if c.sense == "at_most" else ">="
    meas = "not measurable" if c.measured is None else f"{c.measured:.4g} {c.unit}"
    text = f"{c.name}: {meas}, must be {op} {c.threshold:.4g} {c.unit} ({c.compares})"
    return f"{text}: {c.evidence}" if c.result != "pass" and c.evidence else text


def warnings_of(checks: Iterable[CheckRec]) -> list[str]:
    """The warning lines of the checks that warn (for ``StageResult.warnings``)."""
    return [check_line(c) for c in checks if c.result == "warn"]


def enforce(checks: Iterable[CheckRec]) -> list[CheckRec]:
    """Refuse on the first failed check; return the checks unchanged otherwise.

    Raises
    ------
    InputFileError
        Naming the check's files (or the check) and the evidence with the measured value and
        its threshold, e.g. ``lazma/reference_left.png, lazma/control_left.png: the GZU is 23 mm
        from where control_command puts it, sigma 0.6 mm: are reference and control swapped?``.
    """
    out = list(checks)
    for c in out:
        if c.result == "fail":
            where = ", ".join(c.files) if c.files else c.name
            op = "<=" if c.sense == "at_most" else ">="
            meas = "not measurable" if c.measured is None else f"{c.measured:.4g} {c.unit}"
            what = f"{c.evidence} ({c.name}: {meas}, must be {op} {c.threshold:.4g} {c.unit}: {c.compares})"
            raise InputFileError(where, what.strip())
    return out
