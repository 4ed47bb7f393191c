"""The summary page across sessions (pipeline.qa.summary.write_summary): rows, verdicts, links, sorting."""

from __future__ import annotations

import json
import os
import re
from pathlib import Path

import pytest
import yaml

from pipeline.qa.summary import write_summary
from tests.browser import open_page


def _out(tmp: Path, sid: str, *, target: str | None, rms: float | None, failed: str | None = None,
         err: float | None = None, description: str = "", report: bool = True) -> Path:
    """A session folder with the engine's out/ files (metrics.json, run.json, report.html)."""
    root = tmp / sid
    out = root / "out"
    out.mkdir(parents=True)
    (root / "session.yaml").write_text(yaml.safe_dump({"id": sid, "description": description}))
    metrics = {"format": "stereo-session/1", "session_id": sid, "verdict.target": target or "unknown",
               "verdict.lazma": "pass", "orient.seconds": 2.0}
    if rms is not None:
        metrics["orient.rms_px"] = rms
    (out / "metrics.json").write_text(json.dumps(metrics))
    last = {"detect_marks": {"status": "skipped", "reason": "unchanged", "seconds": 3.0, "cache_key": "k"},
            "orient": {"status": "ran", "reason": "inputs changed", "seconds": 2.0, "cache_key": "k"}}
    if failed:
        last[failed] = {"status": "failed", "reason": "too few usable poses: 2 < 3", "seconds": 0.1, "cache_key": None}
    (out / "run.json").write_text(json.dumps({"format": "stereo-session/1", "session_id": sid, "stages": {},
                                              "last_run": last}))
    if err is not None:
        (out / "evaluation.json").write_text(json.dumps({
            "format": "stereo-session/1", "session_id": sid,
            "headline": {"target_err_max_mm": {"value": err, "goal": "≤ 15 mm", "verdict": "meets"}}}))
    if report:
        (out / "report.html").write_text("<!DOCTYPE html><title>r</title>")
    return out


@pytest.fixture
def summary(tmp_path) -> Path:
    outs = [_out(tmp_path, "s-b", target="pass", rms=0.30, err=4.0, description="second <b>bold</b>"),
            _out(tmp_path, "s-a", target="fail", rms=0.10, err=9.5),
            _out(tmp_path, "s-c", target=None, rms=None, failed="register_arm", report=False),
            _out(tmp_path, "s-d", target="pass", rms=0.20)]
    return write_summary(outs, tmp_path / "pages" / "summary.html")


def test_summary_rows_verdicts_and_failure(summary):
    """One row per session with its verdicts, key metric, evaluated error and failed stage."""
    html = summary.read_text()
    rows = re.findall(r"<tr>.*?</tr>", html, re.S)[1:]
    assert len(rows) == 4
    assert ">PASS<" in rows[0] and ">0.3<" in rows[0] and ">4<" in rows[0]
    assert ">FAIL<" in rows[1] and ">9.5<" in rows[1]
    assert "register_arm: too few usable poses: 2 &lt; 3" in rows[2] and "no report" in rows[2]
    assert "orient.rms_px" in html and "eval: target_err_max_mm" in html
    assert "second &lt;b&gt;bold&lt;/b&gt;" in html


def test_summary_links_to_each_report(summary):
    """Each existing report is linked by a relative path that resolves to the file."""
    links = re.findall(r'href="([^"]+)"', summary.read_text())
    assert len(links) == 3
    for link in links:
        assert not re.match(r"[a-z]+://", link)
        assert (summary.parent / link).resolve().is_file()
    assert os.path.relpath(summary.parent.parent / "s-b" / "out" / "report.html", summary.parent) in links


def test_summary_sorts_in_chromium(summary, tmp_path):
    """Clicking a heading sorts the rows (numeric column: unknown last; twice: descending);
    no console error, no request leaves the file."""
    col = "Array.from(document.querySelectorAll('#sessions th')).findIndex(h => h.textContent.trim() == 'orient.rms_px')"
    ids = "Array.from(document.querySelectorAll('#sessions tbody tr')).map(r => r.cells[0].textContent)"
    click = f"(() => {{ document.querySelectorAll('#sessions th')[{col}].click(); return {ids}; }})()"
    rep = open_page(summary, tmp_path / "summary.png", evaluate={"before": ids, "asc": click, "desc": click})
    assert rep.errors == []
    assert rep.external_requests == []
    assert rep.evaluations["before"] == ["s-b", "s-a", "s-c", "s-d"]
    assert rep.evaluations["asc"] == ["s-a", "s-d", "s-b", "s-c"]
    assert rep.evaluations["desc"] == ["s-b", "s-d", "s-a", "s-c"]
    assert rep.screenshot is not None and rep.screenshot.stat().st_size > 5000


def test_summary_of_missing_folder(tmp_path):
    """A folder that does not exist still gets a row that says so."""
    page = write_summary([tmp_path / "nowhere" / "out"], tmp_path / "s.html")
    html = page.read_text()
    assert "output folder does not exist" in html and "no report" in html


def test_summary_shows_the_reports_verdicts(tmp_path):
    """The row carries what the report's first screen shows: per-target verdict counts from
    targets.json, the largest reachable 3σ placement radius, the LAZMA 3σ, evaluated errors."""
    from pipeline.artifacts import Lazma, Targets, write_artifact

    out = _out(tmp_path, "s-t", target="fail", rms=0.1, err=3.0)
    cmd = {"az_deg": 0.0, "r_mm": 700.0, "h_mm": -500.0}
    write_artifact(out / "targets.json", Targets.build({"targets": {
        "T1": {"source": "picks", "reachable": True, "command": cmd, "placement_radius_3sigma_mm": 4.0,
               "verdict": "pass"},
        "T2": {"source": "picks", "reachable": True, "command": cmd, "placement_radius_3sigma_mm": 17.5,
               "verdict": "fail"},
        "T3": {"source": "dem", "reachable": False, "reason": "r outside", "placement_radius_3sigma_mm": 30.0,
               "verdict": "unreachable"}}, "requirement_mm": 15.0}, "s-t"))
    write_artifact(out / "lazma.json", Lazma.build({"image_shift_px": [1, 0], "offset_oskm_mm": [1, 0],
                                                    "final_command": cmd, "sigma_mm": 0.1,
                                                    "radius_3sigma_mm": 0.3}, "s-t"))
    html = write_summary([out], tmp_path / "s.html").read_text()
    row = re.findall(r"<tr>.*?</tr>", html, re.S)[1]
    assert ">FAIL<" in row and ">1 / 1 / 1<" in row and ">17.5<" in row and ">0.3<" in row and ">3<" in row
