"""A rendered series of sessions for the session-history check (issue #16).

Each session of a series is ``bench_small`` with a ``history`` block (simulator/config.py:
:class:`~simulator.config.HistoryCfg`): the true rig, arm and terrain come from one
``truth_seed``, the noise (sensor, picks, LAZMA control, GZU texture) from the session's own
seed, the test object stands a little elsewhere each time, and ``change`` moves the true rig
or arm. Scene files are written under ``.cache/history_scenes/``, renders go to the shared
render cache (``$STEREO_CACHE``), pipeline runs to ``.cache/history_runs/<name>/`` (at another
image size, ``.cache/history_runs/<size>px/<name>/``).

``python bench/history_series.py [--names A B ...] [--size PX]`` renders and runs the test series
and prints the session folders (one a line).
"""
from __future__ import annotations

import argparse
import os
import shutil
import subprocess
import sys
from dataclasses import dataclass, field
from pathlib import Path

import yaml

ROOT = Path(__file__).resolve().parent.parent
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

from pipeline.common.io import file_lock  # noqa: E402

SCENES = ROOT / ".cache" / "history_scenes"
RUNS = ROOT / ".cache" / "history_runs"
UNTIL = "build_manual_dem"


@dataclass(frozen=True)
class SeriesSession:
    """One session of a series.

    Attributes
    ----------
    name : str
        Session id and scene-file stem.
    seed : int
        Noise seed of this session.
    taken_at : str
        ISO 8601 time with zone, written to session.yaml.
    change : dict
        :class:`~simulator.config.RigChange` fields, cumulative truth of this session relative
        to the series' rig (deg, px, mm, relative scale).
    to_offset_mm : (2,) tuple
        Shift of every test-object position in OSKM X, Y (mm): the test object stands
        elsewhere in each session, which is no change of the rig.
    to_yaw_deg : float
        Extra yaw of every test-object position (deg).
    """

    name: str
    seed: int
    taken_at: str
    change: dict = field(default_factory=dict)
    to_offset_mm: tuple[float, float] = (0.0, 0.0)
    to_yaw_deg: float = 0.0


RIG_TILT = {"right_rot_deg": [0.1, 0.0, 0.0]}
ARM_SCALE = {"arm_r_scale_rel": 0.01}
LEFT_PP = {"left_dc_px": [0.8, 0.0]}
MAST_YAW = {"rig_rot_deg": [0.0, 0.0, 0.5]}

TEST_SERIES: tuple[SeriesSession, ...] = (
    SeriesSession("hist_a", 11, "2026-03-01T08:00:00Z", {}, (0.0, 0.0), 0.0),
    SeriesSession("hist_b", 12, "2026-03-02T08:00:00+03:00", {}, (15.0, -10.0), 1.5),
    SeriesSession("hist_c", 13, "2026-03-03T08:00:00Z", {**RIG_TILT}, (-12.0, 8.0), -1.0),
    SeriesSession("hist_d", 14, "2026-03-04T08:00:00Z", {**RIG_TILT, **ARM_SCALE}, (8.0, 12.0), 0.5),
    SeriesSession("hist_e", 25, "2026-03-05T08:00:00Z", {**RIG_TILT, **ARM_SCALE, **LEFT_PP, **MAST_YAW},
                  (-6.0, -14.0), -1.5),
)
"""The test series: a, b unchanged; c the right camera tilted 0.1° (about its x axis); d the
arm's radial scale +1 %; e the left principal point +0.8 px and the whole rig turned 0.5° about
OSKM Z (the mast). Each change persists in the sessions after it. The sizes are well above the
smallest change each group detects in 95 % of the pairs on bench_small (bench/history_bench.py):
0.2 % of arm scale would go unnoticed there. (hist_e at seed 15 with a 0.3° yaw had one arm mark
misdetected in pose_04, registration RMS 5.5 mm: r_scale fell back to fixed and the yaw was lost
in the σ inflated by the variance factor 14.6. The cause: ArUco's corner of the turned M2 in the
left image was 2.7 px off, the detector then discarded its right border lines and kept ArUco's
centre, 1.2 px off, with σ 0.1 px; hist_e itself had the same in pose_04, 0.96 px off. Since the
detector keeps those border lines, gives ArUco's centre a σ from the cell size, and register_arm
drops a pose whose marks fail a χ² test against the design geometry, that session registers with
RMS 1.47 mm, σ0 1.06, r_scale estimated, and the history flags bsk_to_oskm.)"""

HIST_X15 = SeriesSession("hist_x15", 15, "2026-03-05T08:00:00Z",
                         {**RIG_TILT, **ARM_SCALE, **LEFT_PP, "rig_rot_deg": [0.0, 0.0, 0.3]}, (-6.0, -14.0), -1.5)
"""hist_e at seed 15 with 0.3° of mast yaw (not part of the test series): the session whose
pose_04 left M2 ArUco placed 1.2 px off (see :data:`TEST_SERIES`); used by bench/mark_sigma.py."""

EXPECTED_GROUPS: dict[tuple[str, str], set[str]] = {
    ("hist_a", "hist_b"): set(),
    ("hist_b", "hist_c"): {"relative_orientation"},
    ("hist_c", "hist_d"): {"kinematics"},
    ("hist_d", "hist_e"): {"interior_left", "bsk_to_oskm"},
}
"""Which groups each consecutive pair of :data:`TEST_SERIES` changes (others are unchanged)."""


TEST_SIZE = 896
"""Image size (px) of the series tests/pipeline/test_history.py renders: bench_small's geometry
at 896² (0.77× the pixels). At 768² the floor board's dots in calibration/to_left/right.png are
2.9 px in radius, below the detector's 3 px, and detect_marks refuses the board (exit 2).
BENCHMARKS.md "Test suite, session 10" has every pair's test statistics at 1024² and at 896².
``make bench`` (bench/history_bench.py) keeps 1024²."""


def scaled_image(data: dict, size: int) -> None:
    """Scene ``data`` (square images) rendered at ``size``² instead: the same field of view and
    lens (nominal focal length and principal point scaled, the true cameras' errors in px as
    they are), as tests/scenes/*_768.yaml are to bench/scenes/*_small.yaml."""
    img, nom = data["image"], data["cameras"]["nominal"]
    k = size / float(img["width"])
    if img["width"] != img["height"] or k <= 0:
        raise ValueError(f"scaled_image: square images only, not {img['width']} x {img['height']} to {size}")
    img["width"] = img["height"] = int(size)
    nom["fx"], nom["fy"] = nom["fx"] * k, nom["fy"] * k
    nom["cx"] = nom["cy"] = (size - 1) / 2.0


def scene_text(s: SeriesSession, base: str = "bench_small", truth_seed: int = 1, size: int | None = None) -> str:
    """The scene.yaml text of one series session (``base`` with a ``history`` block; at ``size``²
    when given, see :func:`scaled_image`)."""
    from simulator.config import scene_path
    data = yaml.safe_load(scene_path(base).read_text())
    if size is not None:
        scaled_image(data, size)
    data["id"] = s.name
    data["seed"] = int(s.seed)
    data["description"] = f"history series session {s.name} (bench_small geometry" + \
        (f" at {size} px)" if size is not None else ")")
    for pos in data["test_object"]["positions"].values():
        o = pos["origin_oskm_mm"]
        pos["origin_oskm_mm"] = [o[0] + s.to_offset_mm[0], o[1] + s.to_offset_mm[1], o[2]]
        pos["yaw_deg"] = float(pos.get("yaw_deg", 0.0)) + s.to_yaw_deg
    data["history"] = {"truth_seed": truth_seed, "taken_at": s.taken_at, "change": dict(s.change)}
    return yaml.safe_dump(data, sort_keys=False)


def _scenes(size: int | None) -> Path:
    """The folder of the scene files (one per image size: the render is named by the file's stem)."""
    return SCENES if size is None else SCENES / f"{size}px"


def write_scene(s: SeriesSession, base: str = "bench_small", size: int | None = None) -> Path:
    """Write the scene file (unchanged bytes when it exists already, so the render cache applies)."""
    p = _scenes(size) / f"{s.name}.yaml"
    p.parent.mkdir(parents=True, exist_ok=True)
    text = scene_text(s, base, size=size)
    if not p.is_file() or p.read_text() != text:
        p.write_text(text)
    return p


def render(s: SeriesSession, size: int | None = None) -> Path:
    """The rendered session folder (from the render cache, rendered on first use; one process
    at a time writes the scene and renders it); at ``size``² when given."""
    from simulator import ensure_session
    with file_lock(_scenes(size) / f".{s.name}.lock"):
        return Path(ensure_session(str(write_scene(s, size=size))))


def working_copy(src: Path, root: Path = RUNS) -> Path:
    """A copy of a rendered session under ``root/<name>`` (its out/ kept while the render is the same)."""
    work = root / src.name.rsplit("-", 1)[0]
    with file_lock(root / f".{work.name}.lock"):
        if work.exists() and (work / "session.yaml").read_bytes() != (src / "session.yaml").read_bytes():
            shutil.rmtree(work)
        if not work.exists():
            shutil.copytree(src, work, ignore=shutil.ignore_patterns("out"))
    return work


def run_pipeline(session: Path, until: str = UNTIL) -> None:
    """``python -m pipeline run SESSION --until UNTIL`` (raises on a non-zero exit)."""
    r = subprocess.run([sys.executable, "-m", "pipeline", "run", str(session), "--until", until], cwd=ROOT,
                       capture_output=True, text=True, env={**os.environ, "PYTHONPATH": str(ROOT)})
    if r.returncode != 0:
        raise RuntimeError(f"pipeline run {session} failed ({r.returncode}): {r.stderr[-2000:]}")


_RUN_ALL = """\
import sys
from pipeline.__main__ import _exit, main   # (pipeline/__main__.py's environment for BLAS first)
for session in sys.argv[2:]:
    rc = main(["run", session, "--until", sys.argv[1]])
    if rc != 0:
        print(f"pipeline run {session} failed ({rc})", file=sys.stderr)
        _exit(rc)
_exit(0)
"""


def run_pipelines(sessions: list[Path], until: str = UNTIL) -> None:
    """``python -m pipeline run S --until UNTIL`` for every session in turn, in one process (the
    CLI's ``main`` once per session, so the stages' modules are imported, and detect_marks's
    forkserver started, once for the series); raises on a non-zero exit."""
    if not sessions:
        return
    r = subprocess.run([sys.executable, "-c", _RUN_ALL, until, *map(str, sessions)], cwd=ROOT,
                       capture_output=True, text=True, env={**os.environ, "PYTHONPATH": str(ROOT)})
    if r.returncode != 0:
        raise RuntimeError(f"pipeline runs of {[s.name for s in sessions]} failed ({r.returncode}): "
                           f"{r.stderr[-2000:]}")


def prepare(series: tuple[SeriesSession, ...] = TEST_SERIES, size: int | None = None) -> list[Path]:
    """Render (cached) and run (engine-cached) every session of a series, at ``size``² when
    given (bench_small's 1024² otherwise); their folders, in order."""
    root = RUNS if size is None else RUNS / f"{size}px"
    out = [working_copy(render(s, size), root) for s in series]
    run_pipelines(out)
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--names", nargs="*", default=None, help="sessions of the test series (default: all)")
    ap.add_argument("--size", type=int, default=None,
                    help=f"image size in px (default bench_small's 1024; the test series: {TEST_SIZE})")
    args = ap.parse_args(argv)
    series = tuple(s for s in TEST_SERIES if args.names is None or s.name in args.names)
    for p in prepare(series, args.size):
        print(p)
    return 0


if __name__ == "__main__":
    sys.exit(main())
