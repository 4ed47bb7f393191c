"""The real bench_small report in Chromium (issue 14): the first screen shows the verdicts,
the page is at most about 8 screens tall with every <details> closed, no console error, no
request leaves the file, every image decodes, the per-target verdicts are targets.json's,
and a click on the target explorer shows the command that compute_targets gives for that
point through survey/dem_picks.csv."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest

from pipeline.artifacts import read_dem_meta, read_targets
from pipeline.common.io import read_float_tif
from tests.browser import open_page
from tests.conftest import ROOT, run_cli

SCREEN = 900            # px, the viewport height open_page uses (1280 × 900)
MAX_SCREENS = 8

_VERDICTS_JS = """JSON.stringify(Array.from(document.querySelectorAll('#%s tbody tr')).map(
  r => [r.cells[0].textContent.trim(), r.querySelector('td[data-v]') ? r.querySelector('td[data-v]').dataset.v : null]))"""

_FIRST_SCREEN_JS = """(() => {
  const v = document.querySelector('#verdicts'), t = document.querySelector('#target-verdicts');
  return JSON.stringify({verdicts_bottom: v.getBoundingClientRect().bottom + window.scrollY,
                         targets_bottom: t.getBoundingClientRect().bottom + window.scrollY,
                         text: v.innerText});
})()"""

_CLICK_JS = """(() => {
  const ex = document.querySelector('.explorer'), img = ex.querySelector('img.ex-map');
  const b = img.getBoundingClientRect();
  img.dispatchEvent(new MouseEvent('click', {clientX: b.left + %r * b.width, clientY: b.top + %r * b.height,
                                              bubbles: true}));
  return JSON.stringify(Object.assign({}, ex.dataset, {readout: ex.querySelector('.ex-readout').innerText,
                                                       line_field: ex.querySelector('input.ex-line').value}));
})()"""


def _click_fraction(out: Path) -> tuple[float, float]:
    """A point on the map whose four DEM cells are known, a little off a cell centre, near the
    middle of the known area: its fraction of the map's width and height (+Y up)."""
    meta = read_dem_meta(out / "dem" / "dem.json")
    dem = read_float_tif(out / "dem" / "dem.tif")
    rows, cols = dem.shape
    ok = np.isfinite(dem[:-1, :-1]) & np.isfinite(dem[1:, :-1]) & np.isfinite(dem[:-1, 1:]) & np.isfinite(dem[1:, 1:])
    rr, cc = np.nonzero(ok)
    k = int(np.argmin((rr - rows * 0.45) ** 2 + (cc - cols * 0.55) ** 2))
    r, c = rr[k] + 0.37, cc[k] + 0.61            # fractional cell index (cell centres at integers)
    assert meta.shape == [rows, cols]
    return float((c + 0.5) / cols), float(1.0 - (r + 0.5) / rows)


@pytest.fixture(scope="module")
def page(sample_run: Path, tmp_path_factory):
    fx, fy = _click_fraction(sample_run)
    shot = ROOT / ".cache" / "screenshots" / "bench_small_report.png"
    rep = open_page(sample_run / "report.html", shot, evaluate={
        "height": "document.documentElement.scrollHeight",
        "open_details": "document.querySelectorAll('details[open]').length",
        "first": _FIRST_SCREEN_JS,
        "summary_verdicts": _VERDICTS_JS % "target-verdicts",
        "table_verdicts": _VERDICTS_JS % "targets-table",
        "click": _CLICK_JS % (fx, fy),
    })
    return rep


def test_no_console_error_no_request_images_decode(page):
    assert page.errors == []
    assert page.external_requests == []
    assert page.images and all(i["ok"] for i in page.images)
    assert page.screenshot is not None and page.screenshot.stat().st_size > 50_000


def test_first_screen_shows_the_verdicts(page):
    first = json.loads(page.evaluations["first"])
    assert first["verdicts_bottom"] <= SCREEN
    assert first["targets_bottom"] <= SCREEN
    assert "PASS" in first["text"] or "FAIL" in first["text"]
    assert "15 mm" in first["text"] and "4 mm" in first["text"]


def test_page_height_with_details_closed(page):
    assert page.evaluations["open_details"] == 0
    assert page.evaluations["height"] <= MAX_SCREENS * SCREEN, page.evaluations["height"]


def test_per_target_verdicts_are_the_artifacts(page, sample_run):
    tg = read_targets(sample_run / "targets.json")
    want = [[tid, t.verdict] for tid, t in tg.targets.items()]
    assert all(v in ("pass", "fail", "unreachable") for _, v in want)
    assert json.loads(page.evaluations["summary_verdicts"]) == want
    assert json.loads(page.evaluations["table_verdicts"]) == want


def test_explorer_click_gives_compute_targets_command(page, sample_run, tmp_path):
    """The dem_picks.csv line the explorer offers, rerun through compute_targets, gives the command
    the explorer showed (0.01 mm, 0.001°), and the same reachability."""
    shown = json.loads(page.evaluations["click"])
    assert shown["ok"] == "1", shown
    line = shown["line"]
    assert line == shown["line_field"]
    tid, kind, x, y = line.split(",")
    assert kind == "target" and float(x) == pytest.approx(float(shown["x"]), abs=1e-9)
    work = tmp_path / "s"
    shutil.copytree(sample_run.parent, work)
    picks = work / "survey" / "dem_picks.csv"
    text = picks.read_text() if picks.exists() else "id,kind,x_oskm,y_oskm\n"
    picks.write_text(text.rstrip("\n") + "\n" + line + "\n")
    r = run_cli("run", str(work), "--only", "compute_targets")
    assert r.returncode == 0, r.stderr[-3000:]
    t = read_targets(work / "out" / "targets.json").targets[tid]
    assert t.source == "dem" and t.command is not None
    assert abs(t.command.az_deg - float(shown["az"])) <= 0.001
    assert abs(t.command.r_mm - float(shown["r"])) <= 0.01
    assert abs(t.command.h_mm - float(shown["h"])) <= 0.01
    assert abs(t.xyz_oskm[2] - float(shown["z"])) <= 0.01
    assert t.reachable == (shown["reachable"] == "1")
    # the explorer's predicted 3σ and height σ come from the coarse grid of the same model
    # (targets.json: placement_grid) for the chain part, the pick's own height σ computed at the point
    assert t.placement_radius_3sigma_mm is not None and t.sigma_mm is not None
    print("explorer 3σ", shown["r3"], "compute_targets", t.placement_radius_3sigma_mm,
          "height σ", shown["sz"], t.sigma_mm)
    assert float(shown["r3"]) == pytest.approx(t.placement_radius_3sigma_mm, rel=0.02)
    assert float(shown["sz"]) == pytest.approx(t.sigma_mm, rel=0.02)
