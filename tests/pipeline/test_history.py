"""Session history on a rendered series (bench/history_series.py: bench_small geometry at
``TEST_SIZE``², one true rig and arm, other noise seeds and test-object placements; some
sessions changed).

Every unchanged consecutive pair must not be flagged in any group, every changed one flagged
in exactly the groups its true change touches; the CLI writes the page and the JSON, and
exits 2 naming a malformed ``taken_at``."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest

from bench.history_series import EXPECTED_GROUPS, TEST_SERIES, TEST_SIZE, prepare
from pipeline.qa.history import DEFAULT_LEVEL, history_summary, load_record, order_records
from tests.conftest import run_cli


@pytest.fixture(scope="module")
def series() -> list[Path]:
    """The test series rendered (render cache) and run through build_manual_dem (engine cache)."""
    return prepare(TEST_SERIES, TEST_SIZE)


@pytest.fixture(scope="module")
def records(series):
    return order_records([load_record(s) for s in reversed(series)])


def test_series_is_ordered_by_taken_at(records):
    assert [r.session_id for r in records] == [s.name for s in TEST_SERIES]


def test_unchanged_pairs_are_not_flagged_and_changed_ones_in_the_right_groups(records):
    _, pairs = history_summary(records, level=DEFAULT_LEVEL)
    seen = set()
    for p in pairs:
        if p.kind != "consecutive":
            continue
        expect = EXPECTED_GROUPS[(p.a, p.b)]
        lines = "\n".join(t.line for t in p.tests.values())
        assert set(p.flagged) == expect, f"{p.a} -> {p.b}: flagged {p.flagged}, expected {sorted(expect)}\n{lines}"
        assert len(p.tests) == 6   # every group, the DEM bias included
        seen.add((p.a, p.b))
    assert seen == set(EXPECTED_GROUPS)


def test_reference_comparison_accumulates_the_changes(records):
    """Against hist_a, every later change shows. The arm's +1 % shows against hist_d; in
    hist_e the registration cannot determine r_scale (one arm mark fits badly after the rig
    turned, RMS ≈ 5 mm) and holds it fixed: then it is not compared, and the line says so."""
    _, pairs = history_summary(records, reference="hist_a", level=DEFAULT_LEVEL)
    ref = {p.b: p for p in pairs if p.kind == "reference"}
    assert set(ref["hist_d"].flagged) == {"relative_orientation", "kinematics"}
    last = ref["hist_e"]
    assert {"relative_orientation", "interior_left", "bsk_to_oskm"} <= set(last.flagged)
    assert "dem_bias" not in last.flagged and "interior_right" not in last.flagged
    kin = last.tests["kinematics"]
    assert kin.flagged or "radial_scale held fixed" in kin.line


def test_flagged_arm_scale_change_predicts_the_placement_change(records):
    """hist_c → hist_d: the arm's radial scale changed by +1 %: the old radial terms with
    today's images put the GZU off by about 1 % of the radius, within 3σ of the estimated
    difference (σ from both sessions' kinematics covariances) plus 0.5 mm."""
    _, pairs = history_summary(records, level=DEFAULT_LEVEL)
    p = [p for p in pairs if (p.a, p.b) == ("hist_c", "hist_d")][0]
    d = p.placement_mm["kinematics"]
    c, dd = records[2], records[3]
    pts = dd.work_points
    r = np.hypot(pts[:, 0], pts[:, 1])
    radial = (d[:, 0] * pts[:, 0] + d[:, 1] * pts[:, 1]) / r
    ka, kb = c.calibration, dd.calibration
    exact = ((r - ka.dr_mm) / ka.r_scale) * kb.r_scale + kb.dr_mm - r
    assert np.allclose(radial, exact, atol=1e-6)
    C = c.groups["kinematics"].cov + dd.groups["kinematics"].cov      # (%, mm)
    J = np.stack([r / 100.0, np.ones_like(r)], 1)
    sigma = np.sqrt(np.einsum("ij,jk,ik->i", J, C, J))
    assert np.all(np.abs(radial - 0.01 * r) < 3 * sigma + 0.5), (radial, 0.01 * r, sigma)
    assert np.abs(d[:, 2]).max() < 1e-6


def test_cli_writes_page_and_json_and_rejects_a_bad_taken_at(series, tmp_path):
    page = tmp_path / "h.html"
    r = run_cli("history", *map(str, series), "--html", str(page), "--reference", "hist_b")
    assert r.returncode == 0, r.stderr
    summary = json.loads(page.with_suffix(".json").read_text())
    assert summary["ordered_by"] == "taken_at" and summary["reference"] == "hist_b"
    assert len(summary["series"]["bsk_to_oskm"]) == len(series)
    html = page.read_text()
    assert "hist_c → hist_d" in html and "data:image/png;base64," in html and "http" not in html.split("<body>")[1]
    bad = tmp_path / "bad"
    shutil.copytree(series[0], bad, ignore=shutil.ignore_patterns("calibration", "registration", "survey", "lazma",
                                                                   "marks", "overlays", "dem", "colmap"))
    text = (bad / "session.yaml").read_text()
    (bad / "session.yaml").write_text(text.replace("taken_at: '2026-03-01T08:00:00Z'", "taken_at: 2026-03-01 08:00"))
    assert "taken_at: 2026-03-01 08:00" in (bad / "session.yaml").read_text()
    r = run_cli("history", str(bad), str(series[1]), "--html", str(tmp_path / "x.html"))
    assert r.returncode == 2
    assert r.stderr.strip().splitlines()[-1].startswith(f"error: {bad / 'session.yaml'}: taken_at:")
    assert not (tmp_path / "x.html").exists() and not (tmp_path / "x.json").exists()
