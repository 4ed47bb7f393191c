"""The first screen: verdicts against the requirements (predicted 3σ, and the evaluated
error on simulated sessions), per-target verdicts, warnings, what failed and how to resume.

Every verdict shown is one a stage wrote (``metrics/<stage>.json: verdicts``, and per target
``targets.json: targets.<id>.verdict``); the report computes none."""

from __future__ import annotations

from typing import Any

from pipeline.qa.evaluate import is_simulated
from pipeline.qa.report.blocks import Section, cell, details, fmt, listing, note, table, verdict_cell
from pipeline.qa.report.checks import checks_blocks
from pipeline.qa.report.inputs import Ctx


def stage_verdict(ctx: Ctx, name: str) -> tuple[str | None, str | None]:
    """(verdict, stage) for a named verdict: the stage that declares it (``verdicts:`` in the
    pipeline definition) and what that stage wrote (``metrics/<stage>.json``); ``not run``
    when it has not written it yet."""
    by = next((s.name for s in ctx.pipe.stages.values() if name in s.verdicts), None)
    if by is None:
        return None, None
    rec = ctx.metrics.get(by)
    return (rec.verdicts.get(name, "not run") if rec is not None else "not run"), by


def section_first(ctx: Ctx) -> Section:
    sec = Section("summary", "Verdicts", [])
    m = ctx.manifest
    req = m.requirements
    fail = ctx.run.failure
    if fail is not None:
        sid = ctx.session_root.as_posix() if ctx.session_root else "SESSION"
        sec.blocks.append(note(
            f"Stage {fail.stage or '?'} failed — {fail.where}: {fail.what}. Fix that, then resume with "
            f"`python -m pipeline run {sid}`: finished stages are cached, {fail.stage or 'the failed stage'} "
            "and the stages after it run again.", "error"))
        sec.status = "failed"
    ev = ctx.src.evaluation()
    tg = ctx.src.artifact("targets")
    lz = ctx.src.artifact("lazma")
    head = ev.headline if ev is not None else {}

    def ev_cell(keys: tuple[str, ...], bound: float) -> dict[str, str]:
        if ev is None:
            return cell("not evaluated (real session, or run python -m pipeline evaluate)", "muted")
        vals = [(k, float(v)) for k in keys if k in head and (v := head[k].value) is not None]
        if not vals:
            return cell("no figure in evaluation.json", "muted")
        ok = all(v <= bound for _, v in vals)
        return cell("; ".join(f"{k.replace('_mm', '')} {fmt(v)} mm" for k, v in vals), "pass" if ok else "fail")

    rows = []
    v, by = stage_verdict(ctx, "target")
    reach = [t for t in (tg.targets.values() if tg else []) if t.reachable]
    radii = [t.placement_radius_3sigma_mm for t in reach if t.placement_radius_3sigma_mm is not None]
    rows.append(["target accuracy: GZU centre to target", f"{req.target_error_mm:g} mm", verdict_cell(v),
                 cell(f"max {fmt(max(radii))} mm over {len(reach)} reachable targets" if radii else
                      ctx.stage_line(ctx.producer("targets")), "num" if radii else "muted"),
                 ev_cell(("target_err_max_mm", "command_miss_max_mm"), req.target_error_mm)])
    v, by = stage_verdict(ctx, "lazma")
    rows.append(["LAZMA alignment: GZU centre to window centre", f"{req.lazma_error_mm:g} mm", verdict_cell(v),
                 cell(f"{fmt(lz.radius_3sigma_mm)} mm" + (
                     f" (if control_command is the image's: confirmed to {fmt(lz.control_command_confirmed_mm)} mm)"
                     if lz.control_command_confirmed_mm is not None else " (control_command unchecked)")
                      if lz is not None and lz.radius_3sigma_mm is not None
                      else ctx.stage_line(ctx.producer("lazma")), "num" if lz is not None else "muted"),
                 ev_cell(("lazma_miss_mm",), req.lazma_error_mm)])
    for k in ctx.pipe.verdict_names:
        if k not in ("target", "lazma"):
            val, st = stage_verdict(ctx, k)
            rows.append([f"{k} ({st})", "—", verdict_cell(val), cell(""), cell("")])
    sec.blocks.append(table("Requirements", ["requirement", "bound", "verdict", "predicted 3σ",
                                             "evaluated error (simulated sessions)"], rows, id="verdicts",
                            note="Verdicts are the stages' own (metrics/<stage>.json): pass when the predicted "
                                 "3σ placement radius is within the bound."))
    if tg is not None and tg.targets:
        per = ev.per_target() if ev is not None else {}
        trows = []
        for tid, t in tg.targets.items():
            e = per.get(tid)
            trows.append([tid, t.source, cell(t.verdict.upper() if t.verdict else "—",
                                              {"pass": "pass", "fail": "fail"}.get(t.verdict or "", "muted"),
                                              t.verdict or ""),
                          t.placement_radius_3sigma_mm, e.command_miss_mm if e else None, e.err_mm if e else None,
                          cell(t.reason or "", "muted")])
        sec.blocks.append(table("Targets", ["id", "source", "verdict", "predicted 3σ, mm",
                                            "evaluated miss, mm", "evaluated position error, mm", "reason"],
                                trows, id="target-verdicts",
                                note="verdict and 3σ from targets.json; evaluated miss: where the command "
                                     "puts the GZU vs the true target (evaluation.json)."))
    if head:
        sec.blocks.append(evaluated_figures(head))
    sec.blocks += checks_blocks(ctx)
    warnings = list(ctx.run.warnings)
    for st, rec in ctx.metrics.items():
        warnings += [f"{st}: {w}" for w in rec.warnings]
    warnings += [f"session: {w}" for w in ctx.session_warnings]
    warnings = list(dict.fromkeys(warnings))
    if warnings:
        sec.blocks.append(listing(f"Warnings ({len(warnings)})", warnings[:6]))
        if len(warnings) > 6:
            sec.blocks.append(details(f"{len(warnings) - 6} more warnings", [listing("", warnings[6:])]))
    else:
        sec.blocks.append(note("No warnings."))
    if ev is None and ctx.session_root is not None and is_simulated(ctx.session_root):
        sec.blocks.append(note(f"This is a simulated session: `python -m pipeline evaluate "
                               f"{ctx.session_root.as_posix()}` adds the evaluated errors.", "muted"))
    return sec


def evaluated_figures(head: dict[str, Any]) -> dict[str, Any]:
    """``evaluation.json: headline`` folded: every evaluated figure with its goal and the verdict
    the evaluation gave it; the title counts them and names the misses."""
    judged = {k: h for k, h in head.items() if h.verdict in ("meets", "misses")}
    misses = [k for k, h in judged.items() if h.verdict == "misses"]
    rows = [[k, h.value, h.goal, cell(h.verdict or "—", {"meets": "pass", "misses": "fail"}.get(h.verdict, "muted"),
                                      h.verdict)] for k, h in head.items()]
    title = (f"Evaluated against the simulator: {len(judged) - len(misses)} of {len(judged)} figures meet "
             f"their goals" + (f"; misses: {', '.join(misses)}" if misses else ""))
    return details(title, [table("", ["figure", "value", "goal", "verdict"], rows, id="evaluated",
                                 note="From evaluation.json (python -m pipeline evaluate), with its verdicts.")])


def stage_chips(ctx: Ctx) -> list[dict[str, Any]]:
    """One chip per declared stage: status, seconds (the final stage, which draws this page, has
    no record of its own yet)."""
    out = []
    for name in ctx.pipe.stages:
        st = ctx.run.stages.get(name)
        status = st.status if st else ("this page" if name == ctx.pipe.final_stage else "no record")
        cls = {"failed": "fail", "ran": "pass", "skipped": "pass", "earlier": "pass", "stale": "warn"}.get(status,
                                                                                                        "muted")
        secs = f" {st.seconds:.1f} s" if st and st.seconds else ""
        out.append({"name": name, "status": status, "cls": cls, "text": f"{status}{secs}",
                    "reason": (st.reason or "") if st else ""})
    return out
