"""The consistency-check record (issue 20): pass / warn / fail / skipped, the refusal's one line,
and the artifact round trip."""

from __future__ import annotations

import math

import pytest

from pipeline.artifacts import Lazma, read_lazma, write_artifact
from pipeline.common.errors import InputFileError
from pipeline.photogrammetry.checks import at_least, at_most, check_line, enforce, skipped, warnings_of

FILES = ("lazma/reference_left.png", "lazma/control_left.png")


def test_at_most_levels():
    kw = dict(compares="a against b", unit="mm", files=FILES)
    assert at_most("s.x", measured=1.0, threshold=3.0, warn_at=2.0, **kw).result == "pass"
    assert at_most("s.x", measured=2.5, threshold=3.0, warn_at=2.0, **kw).result == "warn"
    assert at_most("s.x", measured=3.5, threshold=3.0, warn_at=2.0, **kw).result == "fail"
    assert at_most("s.x", measured=3.5, threshold=3.0, refuse=False, **kw).result == "warn"
    assert at_most("s.x", measured=math.nan, threshold=3.0, **kw).result == "fail"


def test_at_least_levels():
    kw = dict(compares="matched fraction against the rig's", unit="", files=("survey/",))
    assert at_least("s.f", measured=0.9, threshold=0.2, warn_at=0.5, **kw).result == "pass"
    assert at_least("s.f", measured=0.3, threshold=0.2, warn_at=0.5, **kw).result == "warn"
    assert at_least("s.f", measured=0.1, threshold=0.2, warn_at=0.5, **kw).result == "fail"


def test_enforce_names_files_and_evidence():
    ok = at_most("a.ok", "x", 0.1, 1.0, "mm")
    bad = at_most("align_lazma.control_position", "the GZU's position against control_command's", 23.0, 1.8,
                  "mm", evidence="are reference and control swapped?", files=FILES)
    assert enforce([ok]) == [ok]
    with pytest.raises(InputFileError) as e:
        enforce([ok, bad])
    line = e.value.line()
    assert line.startswith("error: lazma/reference_left.png, lazma/control_left.png: are reference and control")
    assert "23 mm" in line and "1.8 mm" in line
    assert "\n" not in line


def test_warning_lines():
    w = at_most("b.x", "a against b", 2.5, 3.0, "px", warn_at=2.0, evidence="look at it")
    s = skipped("b.y", "a against b", "px", "no gzu_roi_px in the manifest")
    assert warnings_of([w, s]) == [check_line(w)]
    assert "look at it" in check_line(w) and "not measured" in check_line(s)


def test_checks_round_trip_in_an_artifact(tmp_path):
    c = at_most("align_lazma.x", "a against b", 0.4, 1.0, "mm", threshold_basis="5 sigma", files=FILES)
    art = Lazma.build({"image_shift_px": [1, 2], "offset_oskm_mm": [0.1, 0.2],
                       "final_command": {"az_deg": 1, "r_mm": 400, "h_mm": -250}, "sigma_mm": 0.2,
                       "checks": [c]}, session_id="s1")
    write_artifact(tmp_path / "lazma.json", art)
    back = read_lazma(tmp_path / "lazma.json")
    assert back.checks is not None and back.checks[0] == c
