"""The QA report (stage render_report): self-contained, complete, safe, written after failures.

Pages are opened in headless Chromium (tests/browser.py, DevTools protocol over a pipe, no
network) to check what a QA engineer's browser would do with them.
"""

from __future__ import annotations

import base64
import importlib.util
import io
import logging
import re
from html.parser import HTMLParser
from pathlib import Path

import pytest

from pipeline.session.manifest import load_session
from pipeline.engine.stage import StageContext
from stages import render_report
from tests.browser import open_page
from tests.conftest import ROOT, minimal_manifest, write_minimal_session
from tests.stages.report_fixtures import report_inputs, write_outputs

XSS = "<script>alert(1)</script>"
SECTIONS = ["summary", "detection", "orientation", "registration", "dem", "targets", "lazma"]


class _Refs(HTMLParser):
    """Every src/href/srcset/action attribute, and the inline <script> bodies."""

    def __init__(self) -> None:
        super().__init__()
        self.refs: list[tuple[str, str, str]] = []
        self.scripts: list[str] = []
        self._in_script = False

    def handle_starttag(self, tag, attrs):
        for k, v in attrs:
            if k in ("src", "href", "srcset", "action", "poster", "data") and v is not None:
                self.refs.append((tag, k, v))
        self._in_script = tag == "script"

    def handle_endtag(self, tag):
        self._in_script = False

    def handle_data(self, data):
        if self._in_script:
            self.scripts.append(data)


def _session(tmp: Path, size: int = 512, description: str = f"bench run {XSS} & co", **kw) -> Path:
    m = minimal_manifest(size)
    m["description"] = description
    m["lazma"]["gzu_roi_px"] = [int(size * 0.35), int(size * 0.35), int(size * 0.6), int(size * 0.6)]
    root = write_minimal_session(tmp, m, size)
    write_outputs(root, size, **kw)
    return root


def _render(root: Path, inputs: dict[str, Path] | None = None, **params) -> tuple[Path, object]:
    """Run the stage as the engine would (a staging folder for the output)."""
    staging = root / "out" / ".staging"
    staging.mkdir(parents=True, exist_ok=True)
    ctx = StageContext(name="render_report", session=load_session(root, check_images=False),
                       inputs=report_inputs(root) if inputs is None else inputs,
                       outputs={"report": staging / "report.html"}, params=render_report.Params(**params),
                       seed=0, log=logging.getLogger("test"))
    result = render_report.run(ctx)
    return staging / "report.html", result


@pytest.fixture(scope="module")
def full(tmp_path_factory) -> tuple[Path, object]:
    root = _session(tmp_path_factory.mktemp("full") / "s")
    return _render(root)


@pytest.fixture(scope="module")
def full_page(full, tmp_path_factory):
    shot = tmp_path_factory.mktemp("shots") / "report.png"
    rep = open_page(full[0], shot, evaluate={
        "text": "document.body.innerText",
        "scripts": "document.scripts.length",
        "sections": "Array.from(document.querySelectorAll('section[id]')).map(s => s.id)"})
    return rep


@pytest.fixture(scope="module")
def failed(tmp_path_factory) -> tuple[Path, object]:
    """Outputs up to orient; register_arm failed."""
    root = _session(tmp_path_factory.mktemp("failed") / "s", upto="orient")
    return _render(root)


def test_report_has_every_section_without_problems(full):
    """On complete inputs every section is drawn and nothing was reported as a problem."""
    path, result = full
    html = path.read_text()
    for sid in SECTIONS:
        assert f'<section id="{sid}"' in html
    assert result.metrics["problems"] == 0, result.warnings
    for needle in ("Correlation of the adjusted parameters", "Residual vector field per camera",
                   "Cross-check against cv2.stereoCalibrate", "Per-pose GZU residuals", "Hillshade", "Height map",
                   "3D view", "Dense − manual DEM", "Targets on the orthoimage", "Targets on the left survey image",
                   "Reference and control crops", "Offset vector at the control point", "Rejected detections (6)",
                   "Parameters: relative orientation", "Parameters: BSK → OSK", "Parameters: test-object positions",
                   "Interior orientation", "Stage timings", "Versions"):
        assert needle in html, needle


def test_report_verdicts_and_evaluation(full):
    """Summary shows the stage verdicts against 15 mm / 4 mm and the evaluated errors from evaluation.json."""
    html = full[0].read_text()
    summary = html.split('<section id="summary"', 1)[1].split("</section>", 1)[0]
    assert "15 mm" in summary and "4 mm" in summary
    assert summary.count(">PASS<") == 2
    assert "target_error_max_mm = 4.100 (pass)" in summary
    assert "lazma_error_mm = 1.100 (pass)" in summary
    assert "1 of 8 stages were cache hits" in summary


def test_report_is_self_contained(full):
    """Every src/href is a data: URI or an in-page anchor; no script at all."""
    p = _Refs()
    p.feed(full[0].read_text())
    assert p.refs
    for tag, attr, val in p.refs:
        assert val.startswith("data:image/") or val.startswith("#"), (tag, attr, val[:80])
    assert not p.scripts
    assert not re.search(r"https?://", full[0].read_text())


def test_report_images_decode_in_python(full):
    """Every embedded image is a valid PNG/JPEG that PIL decodes to a non-empty picture."""
    from PIL import Image

    p = _Refs()
    p.feed(full[0].read_text())
    uris = [v for t, k, v in p.refs if t == "img"]
    assert len(uris) >= 15
    for u in uris:
        head, b64 = u.split(",", 1)
        assert head in ("data:image/png;base64", "data:image/jpeg;base64"), head
        im = Image.open(io.BytesIO(base64.b64decode(b64)))
        im.load()
        assert im.size[0] > 10 and im.size[1] > 10


def test_report_in_chromium_no_console_errors(full_page):
    """Headless Chromium loads the page with no console error and no uncaught exception."""
    assert full_page.errors == []
    assert [c for c in full_page.console if c["level"] in ("error", "warning")] == []


def test_report_in_chromium_no_request_leaves_the_file(full_page):
    """The only request is the file itself (data: URIs aside)."""
    assert full_page.requests and full_page.requests[0].startswith("file://")
    assert full_page.external_requests == []


def test_report_in_chromium_every_image_decodes(full_page):
    """Every <img> decodes (img.decode() resolves, naturalWidth > 0)."""
    assert len(full_page.images) >= 15
    assert [i for i in full_page.images if not i["ok"]] == []


def test_report_in_chromium_screenshot(full_page):
    """A full-page screenshot is written (a real PNG, page taller than a screen)."""
    import cv2

    img = cv2.imread(str(full_page.screenshot))
    assert img is not None and img.shape[1] >= 1200 and img.shape[0] > 3000


def test_description_script_is_shown_as_text(full, full_page):
    """A description holding <script>alert(1)</script> is escaped: shown as text, never run."""
    html = full[0].read_text()
    assert XSS not in html
    assert "&lt;script&gt;alert(1)&lt;/script&gt;" in html
    assert full_page.dialogs == []
    assert full_page.evaluations["scripts"] == 0
    assert XSS in full_page.evaluations["text"]


def test_all_sections_rendered_in_browser(full_page):
    """The browser sees the seven sections in order."""
    assert full_page.evaluations["sections"] == SECTIONS


def test_failure_report_names_stage_and_reason(failed, tmp_path):
    """After register_arm failed: the page names the stage and its one-line reason, shows what exists
    (detection, orientation) and says what is missing."""
    path, result = failed
    html = path.read_text()
    assert "Stage register_arm failed" in html
    assert "too few usable poses: 2 &lt; 3" in html
    assert "registration/pose_03/left.png" in html
    assert "Correlation of the adjusted parameters" in html           # orient's outputs exist
    targets = html.split('<section id="targets"', 1)[1].split("</section>", 1)[0]
    assert "Not available" in targets and "compute_targets: not_run" in targets
    rep = open_page(path, tmp_path / "failed.png")
    assert rep.errors == [] and rep.external_requests == [] and all(i["ok"] for i in rep.images)


def test_report_with_no_outputs_at_all(tmp_path):
    """Nothing but the session (no stage ran, no run record): the page is still written and says so."""
    m = minimal_manifest(128)
    root = write_minimal_session(tmp_path / "s", m, 128)
    inputs = {"session:survey/left.png": root / "survey" / "left.png", "session:lazma": root / "lazma"}
    path, result = _render(root, inputs)
    html = path.read_text()
    for sid in SECTIONS:
        assert f'<section id="{sid}"' in html
    assert "run record (run.json): stage statuses unknown" in html
    assert html.count("Not available") >= 6


def test_report_survives_corrupt_input(tmp_path):
    """A corrupt orientation.json is named on the page; the other sections are still drawn."""
    root = _session(tmp_path / "s", size=256, n_overlays=1)
    (root / "out" / "orientation.json").write_text("{not json")
    path, result = _render(root)
    html = path.read_text()
    assert "orientation.json: cannot read JSON" in html
    assert result.metrics["problems"] >= 1
    assert "Height map" in html and "Offset vector at the control point" in html


def test_bench_sized_report_under_15_mb(tmp_path):
    """2048² images, 16 overlays, a 160×240 DEM: the page stays under 15 MB."""
    import numpy as np

    from pipeline.common.io import write_float_tif

    root = _session(tmp_path / "s", size=2048, n_overlays=16)
    dem = np.random.default_rng(0).normal(-40, 5, (160, 240)).astype(np.float32)
    for name in ("dem.tif", "manual_dem.tif", "dem_sigma.tif", "dem_flags.tif"):
        write_float_tif(root / "out" / "dem" / name, dem if name != "dem_flags.tif" else np.zeros_like(dem))
    (root / "out" / "dem" / "dem.json").write_text(
        '{"format": "stereo-session/1", "origin_mm": [-600, 450], "cell_mm": 5, "shape": [160, 240], "frame": "oskm"}')
    import cv2
    cv2.imwrite(str(root / "out" / "dem" / "ortho.png"),
                np.random.default_rng(1).integers(0, 255, (160, 240), dtype=np.uint8))
    path, result = _render(root)
    size_mb = path.stat().st_size / 1e6
    assert result.metrics["problems"] == 0, result.warnings
    assert size_mb < 15.0, size_mb


def _pipeline_complete() -> list[str]:
    import yaml

    cfg = yaml.safe_load((ROOT / "configs" / "pipeline.yaml").read_text())
    return [s["module"] for s in cfg["stages"].values() if importlib.util.find_spec(s["module"]) is None]


@pytest.mark.skipif(bool(_pipeline_complete()), reason=f"stage modules not written yet: {_pipeline_complete()}")
def test_sample_run_report_in_chromium(sample_run, tmp_path):
    """The report of a real bench_small run: no console error, no request leaves the file, every image
    decodes, a screenshot is written, every section is drawn without problems."""
    path = sample_run / "report.html"
    assert path.is_file()
    shot = ROOT / ".cache" / "screenshots" / "bench_small_report.png"
    rep = open_page(path, shot, evaluate={"problems": "document.querySelectorAll('section.problems').length"})
    assert rep.errors == []
    assert rep.external_requests == []
    assert rep.images and all(i["ok"] for i in rep.images)
    assert shot.is_file() and shot.stat().st_size > 50_000
    assert rep.evaluations["problems"] == 0
