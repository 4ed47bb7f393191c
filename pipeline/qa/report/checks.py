"""The consistency checks (issue 20) on the report's first screen: one line per check that a
stage wrote into its artifact (``checks``), with what it compares, the measured value, its
threshold and the stage's own result. The report judges nothing itself."""

from __future__ import annotations

from typing import Any

from pipeline.artifacts import SCHEMAS
from pipeline.artifacts.base import CheckRec
from pipeline.photogrammetry.checks import check_line
from pipeline.qa.report.blocks import cell, details, fmt, listing, table
from pipeline.qa.report.inputs import Ctx

_CLS = {"pass": "pass", "fail": "fail", "warn": "warn", "skipped": "muted"}


def collected_checks(ctx: Ctx) -> list[tuple[str, CheckRec]]:
    """(artifact file, check) for every check in every artifact present, in pipeline order."""
    out: list[tuple[str, CheckRec]] = []
    for name in SCHEMAS:
        art = ctx.src.artifact(name) if ctx.src.path(name) is not None else None
        for c in (getattr(art, "checks", None) or []):
            out.append((SCHEMAS[name].path, c))
    return out


def check_row(path: str, c: CheckRec) -> list[Any]:
    op = "≤" if c.sense == "at_most" else "≥"
    unit = f" {c.unit}" if c.unit else ""
    thr = "—" if c.threshold is None else f"{op} {fmt(c.threshold)}{unit}"
    meas = "—" if c.measured is None else f"{fmt(c.measured)}{unit}"
    return [cell(c.name), cell(c.compares), cell(meas, "num"), cell(thr, "num"),
            cell(c.result.upper(), _CLS.get(c.result, "muted"), c.result),
            cell(c.evidence if c.result != "pass" else (c.threshold_basis or ""), "muted"), cell(path, "muted")]


def checks_blocks(ctx: Ctx) -> list[dict[str, Any]]:
    """Every consistency check: the title counts them and how many did not pass; the checks that
    warn or fail are listed one line each (:func:`~pipeline.photogrammetry.checks.check_line`'s
    words, from the record); the whole table (one row per check) is folded beneath, so the
    first screen stays short. Nothing when no artifact holds any."""
    found = collected_checks(ctx)
    if not found:
        return []
    rows = [check_row(p, c) for p, c in found]
    bad = [(p, c) for p, c in found if c.result in ("fail", "warn")]
    n_pass = sum(1 for _, c in found if c.result == "pass")
    n_skip = sum(1 for _, c in found if c.result == "skipped")
    title = (f"Consistency checks: {n_pass} of {len(found)} passed"
             + (f", {n_skip} not measured" if n_skip else "")
             + (f", {len(bad)} warn or fail" if bad else ""))
    tab = table("", ["check", "compares", "measured", "threshold", "result", "evidence / basis", "artifact"],
                rows, id="checks", note="Each stage checks what it can predict from what came before it; "
                                        "the results are the stages' own (the artifact's checks).")
    blocks = []
    if bad:
        blocks.append(listing(title, [f"{c.result.upper()} {check_line(c)}" for _, c in bad]))
    blocks.append(details(title if not bad else f"All {len(found)} checks", [tab]))
    return blocks
