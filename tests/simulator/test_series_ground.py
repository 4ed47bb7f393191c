"""The sessions of a series (``history`` scenes) rendered in turn in one process share the terrain
and the ground renders of the previous session when their true terrain and camera are the same
(simulator/session.py ``_SERIES_GROUND``), and every file written is the same, byte for byte, as
that session rendered alone; and ``calibration_images`` / ``registration_images`` false write the
truth without the images."""
from __future__ import annotations

from pathlib import Path

import pytest
import yaml

import simulator.session as sess

HERE = Path(__file__).resolve().parent
CHANGES = {"a": {}, "b": {}, "c": {"right_rot_deg": [0.1, 0.0, 0.0]}}
"""b: no change (both grounds from a); c: the right camera tilted (its left ground from a)."""


def _scene(tmp: Path, name: str, seed: int, **extra) -> Path:
    data = yaml.safe_load((HERE / "tiny_scene.yaml").read_text())
    data.update(id=f"tiny_{name}", seed=seed, **extra)
    data["history"] = {"truth_seed": 1, "taken_at": f"2026-03-0{seed}T08:00:00Z", "change": CHANGES[name]}
    p = tmp / f"tiny_{name}.yaml"
    p.write_text(yaml.safe_dump(data, sort_keys=False))
    return p


def _files(root: Path) -> dict[str, bytes]:
    return {p.relative_to(root).as_posix(): p.read_bytes() for p in sorted(root.rglob("*")) if p.is_file()}


@pytest.fixture
def ground_calls(monkeypatch):
    """The cameras whose ground :func:`simulator.session.render_ground` renders (a spy on the
    simulator's own function; it still renders)."""
    calls: list[tuple[float, float]] = []
    real = sess.render_ground

    def spy(world, light, cam, c2w, *a, **k):
        calls.append((cam.fx, float(c2w.R[0, 1])))
        return real(world, light, cam, c2w, *a, **k)

    monkeypatch.setattr(sess, "render_ground", spy)
    sess._SERIES_GROUND.clear()
    yield calls
    sess._SERIES_GROUND.clear()


def test_series_sessions_share_the_ground_and_write_the_same_files(tmp_path: Path, ground_calls):
    """a, b, c in turn: 2 + 0 + 1 ground renders; c (its left ground from a, its right its own)
    is the same, file for file, as c rendered alone; c without its calibration and registration
    images is the same less those images (their truth kept); a lone session keeps no ground."""
    scenes = {n: _scene(tmp_path, n, k + 1) for k, n in enumerate(CHANGES)}
    for n, p in scenes.items():
        sess.render_session(p, tmp_path / "series" / n)
    assert len(ground_calls) == 2 + 0 + 1, ground_calls
    sess._SERIES_GROUND.clear()
    sess.render_session(scenes["c"], tmp_path / "alone")
    series, alone = _files(tmp_path / "series" / "c"), _files(tmp_path / "alone")
    assert sorted(series) == sorted(alone) and len(series) > 10
    assert [f for f in series if series[f] != alone[f]] == []
    # the sessions' images differ (other noise and test-object placement): not one render
    a, b = _files(tmp_path / "series" / "a"), _files(tmp_path / "series" / "b")
    assert a["calibration/to_center/left.png"] != b["calibration/to_center/left.png"]
    assert a["survey/left.png"] != b["survey/left.png"]

    sess._SERIES_GROUND.clear()
    part = _files(sess.render_session(_scene(tmp_path, "c", 3, calibration_images=False, registration_images=False),
                                      tmp_path / "part"))
    images = {k for k in alone if k.startswith(("calibration/", "registration/"))}
    assert images and all(k.endswith(".png") for k in images)
    assert set(part) == set(alone) - images
    assert [k for k in part if part[k] != alone[k]] == []

    lone = tmp_path / "tiny.yaml"
    lone.write_text((HERE / "tiny_scene.yaml").read_text())
    sess.render_session(lone, tmp_path / "lone")
    assert sess._SERIES_GROUND == {}
