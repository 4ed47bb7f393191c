"""The QA report (stage render_report): self-contained, complete, safe, written after failures.

Pages are opened in headless Chromium (tests/browser.py, DevTools protocol over a pipe, no
network) to check what a QA engineer's browser would do with them.
"""

from __future__ import annotations

import base64
import io
import logging
import re
from html.parser import HTMLParser
from pathlib import Path

import pytest

from pipeline.engine.stage import StageContext
from pipeline.session.manifest import load_session
from stages import render_report
from tests.browser import open_page
from tests.conftest import minimal_manifest, write_minimal_session
from tests.stages.report_fixtures import report_inputs, write_outputs

XSS = "<script>alert(1)</script>"
# the first screen, then one section per stage in the pipeline's execution order (configs/pipeline.yaml)
SECTIONS = ["summary", "detection", "orientation", "registration", "dem", "lazma", "targets"]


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
    """On complete inputs every section is drawn, with its figures, and nothing was reported as a problem."""
    path, result = full
    html = path.read_text()
    for sid in SECTIONS:
        assert f'<section id="{sid}"' in html
    assert result.metrics["problems"] == 0, result.warnings
    assert "vs the nominal rig of session.yaml and vs the adjusted rig" in html    # what the stereo check compares
    assert "vs the adjusted rig)" not in html
    for needle in ("Detections on each image", "Residual vectors on the image", "Normalized residuals vs N(0, 1)",
                   "Stereo check per calibration position", "Correlation of the estimated parameters",
                   "Cross-check against cv2.stereoCalibrate", "GZU residual per pose", "Working area, top view",
                   "DEM maps", "On the left survey image", "On the orthoimage", "Target explorer",
                   "Reference and control crops", "Offset at the control point", "Refused detections (6)",
                   "All adjusted parameters (42)", "Interior orientation with σ"):
        assert needle in html, needle
    assert "no figure" not in html


def _page(html: str) -> str:
    """The page without the time it was generated."""
    return re.sub(r"\d{4}-\d\d-\d\d \d\d:\d\d UTC", "", html)


def test_sections_drawn_in_threads_are_the_same(full):
    """The sections drawn in several threads (as on two free cores) give the page drawn in one
    thread, figure for figure, with the same problems."""
    from pipeline.qa.report import render_report as render

    root = full[0].parents[2]
    session, inputs = load_session(root, check_images=False), report_inputs(root)
    alone, problems = render(session, inputs, threads=1)
    both, problems_both = render(session, inputs, threads=3)
    assert _page(both) == _page(alone)
    assert problems_both == problems == []


def test_the_stage_module_imports_matplotlib_ahead():
    """Importing the stage's module (which the engine does ahead, in its idle time) imports the
    sections' modules and matplotlib's figure and both canvases the figures are drawn on, so that
    none is imported while the page is drawn; the page's module alone imports no matplotlib; the
    builders' names are those of the sections."""
    import subprocess
    import sys

    code = ("import sys, pipeline.qa.report; "
            "assert 'matplotlib' not in sys.modules, 'matplotlib imported by the page'; "
            "import stages.render_report; "
            "mods = ('pipeline.qa.report.sections', 'matplotlib.figure', 'matplotlib.backends.backend_agg', "
            "'matplotlib.backends.backend_svg'); "
            "assert all(m in sys.modules for m in mods), [m for m in mods if m not in sys.modules]; "
            "from pipeline.qa.report import SECTION_NAMES, builders; "
            "assert tuple(builders()) == SECTION_NAMES")
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert r.returncode == 0, r.stderr[-2000:]


def test_section_stages_come_from_the_pipeline(full):
    """Each section names the stages that write what it shows, as configs/pipeline.yaml declares them."""
    html = full[0].read_text()
    for sid, stages in (("dem", ["build_dem", "build_manual_dem", "map_placement"]), ("targets", ["compute_targets"]),
                        ("lazma", ["align_lazma"]), ("orientation", ["orient"])):
        head = html.split(f'<section id="{sid}"', 1)[1].split("</h2>", 1)[0]
        assert re.findall(r'stage-tag">([a-z_]+):', head) == stages, head


def test_report_verdicts_and_evaluation(full):
    """The first screen shows the stages' verdicts against 15 mm / 4 mm, the predicted 3σ, the evaluated
    errors, and per target the verdict targets.json holds (never one of its own)."""
    html = full[0].read_text()
    summary = html.split('<section id="summary"', 1)[1].split("</section>", 1)[0]
    assert "15 mm" in summary and "4 mm" in summary
    verdicts = summary.split('id="verdicts"', 1)[1].split("</table>", 1)[0]
    assert re.findall(r'data-v="([a-z]+)"', verdicts) == ["fail", "pass"]      # metrics/<stage>.json
    assert "max 16.500 mm over 2 reachable targets" in verdicts and "1.800 mm" in verdicts
    assert "target_err_max 4.100 mm; command_miss_max 4.400 mm" in verdicts and "lazma_miss 1.100 mm" in verdicts
    per = summary.split('id="target-verdicts"', 1)[1].split("</table>", 1)[0]
    assert re.findall(r'data-v="([a-z]+)"', per) == ["pass", "fail", "unreachable"]    # targets.json
    table = html.split('id="targets-table"', 1)[1].split("</table>", 1)[0]
    assert re.findall(r'data-v="([a-z]+)"', table) == ["pass", "fail", "unreachable"]
    assert "few matches: 15" in summary                                        # a stage's warning
    # every evaluated figure folded under one line that counts them and names the misses
    assert "Evaluated against the simulator: 2 of 3 figures meet their goals; misses: lazma_miss_mm" in summary
    ev = summary.split('id="evaluated"', 1)[1].split("</table>", 1)[0]
    assert re.findall(r'data-v="([a-z]+)"', ev) == ["meets", "meets", "misses"]       # evaluation.json


def test_report_is_self_contained(full):
    """Every src/href is a data: URI or an in-page anchor; the only scripts are inline (the explorer's
    data and code), and nothing names a network location or a fetch."""
    html = full[0].read_text()
    p = _Refs()
    p.feed(html)
    assert p.refs
    for tag, attr, val in p.refs:
        assert val.startswith("data:image/") or val.startswith("#"), (tag, attr, val[:80])
    assert len(p.scripts) == 2
    code = p.scripts[1]
    for bad in ("fetch(", "XMLHttpRequest", "WebSocket", "import(", "localStorage", "eval("):
        assert bad not in code, bad
    assert not re.search(r"https?://", html)
    assert "script-src 'unsafe-inline'" in html and "default-src 'none'" in html


def test_report_images_decode_in_python(full):
    """Every embedded image is a valid PNG/JPEG that PIL decodes to a non-empty picture, or one
    of matplotlib's SVG figures (the line plots: XML that parses, a size, text as text, every
    reference inside the figure itself or a data URI)."""
    import xml.etree.ElementTree as ET

    from PIL import Image

    p = _Refs()
    p.feed(full[0].read_text())
    uris = [v for t, k, v in p.refs if t == "img"]
    assert len(uris) >= 12
    svgs = []
    for u in uris:
        head, b64 = u.split(",", 1)
        if head == "data:image/svg+xml;base64":
            root = ET.fromstring(base64.b64decode(b64))
            assert root.tag == "{http://www.w3.org/2000/svg}svg"
            assert all(float(root.get(k).removesuffix("pt")) > 10 for k in ("width", "height"))
            texts = ["".join(t.itertext()) for t in root.iter("{http://www.w3.org/2000/svg}text")]
            refs = [v for el in root.iter() for k, v in el.attrib.items() if k.endswith("href")]
            assert all(r.startswith(("#", "data:image/")) for r in refs), refs[:5]
            svgs.append(texts)
            continue
        assert head in ("data:image/png;base64", "data:image/jpeg;base64"), head
        im = Image.open(io.BytesIO(base64.b64decode(b64)))
        im.load()
        assert im.size[0] > 10 and im.size[1] > 10
    assert len(svgs) == 4      # normalized residuals, pose bars, working area, offset
    assert ["density", "GZU residual, mm", "Y_OSKM, mm", "ΔY_OSKM, mm"] == [
        next(t for t in ts if t in ("density", "GZU residual, mm", "Y_OSKM, mm", "ΔY_OSKM, mm")) for ts in svgs]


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
    assert len(full_page.images) >= 12
    assert [i for i in full_page.images if not i["ok"]] == []


def test_report_in_chromium_screenshot(full_page):
    """A full-page screenshot is written (a real PNG, page taller than a screen)."""
    import cv2

    img = cv2.imread(str(full_page.screenshot))
    assert img is not None and img.shape[1] >= 1200 and 3000 < img.shape[0] <= 8 * 900


def test_description_script_is_shown_as_text(full, full_page):
    """A description holding <script>alert(1)</script> is escaped: shown as text, never run."""
    html = full[0].read_text()
    assert XSS not in html
    assert "&lt;script&gt;alert(1)&lt;/script&gt;" in html
    assert full_page.dialogs == []
    assert full_page.evaluations["scripts"] == 2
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
    assert "Correlation of the estimated parameters" in html          # orient's outputs exist
    assert "resume with `python -m pipeline run" in html               # how to resume, on the first screen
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
    assert "run state: stage statuses unknown" in html
    assert html.count("Not available") >= 6
    # the final stage draws this very page: it has no record yet, and its chip says so
    assert "render_report: this page</span>" in html and "orient: no record</span>" in html


def test_report_survives_corrupt_input(tmp_path):
    """A corrupt orientation.json is named on the page; the other sections are still drawn."""
    root = _session(tmp_path / "s", size=256, n_overlays=1)
    (root / "out" / "orientation.json").write_text("{not json")
    path, result = _render(root)
    html = path.read_text()
    assert "orientation.json: cannot read JSON" in html
    assert result.metrics["problems"] >= 1
    assert "DEM maps" in html and "Offset at the control point" in html


def test_a_figure_without_data_says_why(tmp_path):
    """No overlay images, no DEM σ: each missing figure is one line saying why, never a blank image."""
    root = _session(tmp_path / "s", size=256, n_overlays=0)
    (root / "out" / "dem" / "dem_sigma.tif").unlink()
    path, _ = _render(root)
    html = path.read_text()
    assert "Detections on each image: no figure — no overlay image was written." in html
    assert "height σ: no figure — dem/dem_sigma.tif is missing or empty." in html


def test_schema_violation_is_named_on_the_page(tmp_path):
    """A lazma.json without final_command (a spec field) is named, field and file, and the page is drawn."""
    import json

    root = _session(tmp_path / "s", size=256, n_overlays=1)
    p = root / "out" / "lazma.json"
    d = json.loads(p.read_text())
    d.pop("final_command")
    p.write_text(json.dumps(d))
    path, result = _render(root)
    html = path.read_text()
    assert "lazma.json: final_command: Field required" in html
    assert result.metrics["problems"] >= 1


def test_bench_sized_report_under_15_mb(tmp_path):
    """2048² images, 16 overlays, a 160×240 DEM: the page stays under 15 MB."""
    import numpy as np

    from pipeline.common.io import write_float_tif

    root = _session(tmp_path / "s", size=2048, n_overlays=16)
    dem = np.random.default_rng(0).normal(-40, 5, (160, 240)).astype(np.float32)
    for name in ("dem.tif", "manual_dem.tif", "dem_sigma.tif", "dem_flags.tif", "diff.tif", "placement_3sigma.tif"):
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


# The real bench_small report in Chromium: tests/qa/test_report_browser.py.


def test_rasters_on_the_dem_grid_are_read_once_and_kept_read_only(full):
    """The DEM section, the targets section and the explorer read the same rasters and the
    orthoimage: Sources reads each once and hands out one read-only array."""
    import numpy as np

    from pipeline.qa.report.inputs import Sources

    root = full[0].parents[2]
    src = Sources(report_inputs(root))
    dem = src.tif("dem")
    assert dem is not None and src.tif("dem") is dem and not dem.flags.writeable
    ortho = src.grid_image("ortho")
    assert ortho is not None and src.grid_image("ortho") is ortho and not ortho.flags.writeable
    with pytest.raises(ValueError):
        dem[0, 0] = np.float32(1.0)
