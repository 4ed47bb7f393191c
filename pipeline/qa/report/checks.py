"""The consistency checks (issue 20) on the report's first screen: one line per check that a
stage wrote into its artifact (``checks``), with what it compares, the measured value, its
threshold and the stage's own result. The report judges nothing itself."""

from __future__ import annotations

from typing import Any

from pipeline.artifacts import SCHEMAS
from pipeline.artifacts.base import CheckRec
from pipeline.qa.report.blocks import cell, fmt, table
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


def checks_block(ctx: Ctx) -> dict[str, Any] | None:
    """The table of every consistency check, or None when no artifact holds any."""
    rows = [check_row(p, c) for p, c in collected_checks(ctx)]
    if not rows:
        return None
    bad = sum(1 for r in rows if r[4]["data"] in ("fail", "warn"))
    title = f"Consistency checks ({len(rows)}" + (f", {bad} not passed)" if bad else ", all passed)")
    return table(title, ["check", "compares", "measured", "threshold", "result", "evidence / basis", "artifact"],
                 rows, id="checks", note="Each stage checks what it can predict from what came before it; "
                                         "the results are the stages' own (the artifact's checks).")
