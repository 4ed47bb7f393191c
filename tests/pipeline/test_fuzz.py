"""Property-based fuzzing (hypothesis) of everything a session feeds the validator: the
manifest's fields, types and ranges, ``picks.csv`` / ``dem_picks.csv``, and image bytes.

Property: ``python -m pipeline validate`` either accepts the session or exits 2 with one
line ``error: <file or field>: <what>`` naming the file or field; never another exception
(a traceback, exit 1). Deterministic: derandomized, bounded examples, no deadline."""

from __future__ import annotations

import contextlib
import copy
import io
import re
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import yaml
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from pipeline.cli import main
from tests.conftest import minimal_manifest, write_minimal_session

FUZZ = settings(max_examples=100, deadline=None, derandomize=True, database=None,
                suppress_health_check=[HealthCheck.too_slow, HealthCheck.function_scoped_fixture])

BASE = minimal_manifest()
PICKS = "id,kind,x_left,y_left,x_right,y_right\nT1,target,30.5,31.0,20.25,31.0\nM1,manual,10,12,5,12\n"
FILES = ("session.yaml", "survey/picks.csv", "survey/dem_picks.csv", "calibration/", "registration/",
         "survey/", "lazma/")


def _paths(obj: Any, prefix: tuple = ()) -> list[tuple]:
    """Every key/index path of the manifest (inner nodes and leaves)."""
    out = [prefix] if prefix else []
    if isinstance(obj, dict):
        for k, v in obj.items():
            out += _paths(v, prefix + (k,))
    elif isinstance(obj, list):
        for i, v in enumerate(obj):
            out += _paths(v, prefix + (i,))
    return out




def _get(m: Any, path: tuple) -> Any:
    for k in path:
        m = m[k]
    return m


SCALARS = st.one_of(
    st.none(), st.booleans(),
    st.integers(min_value=-2 ** 70, max_value=2 ** 70),
    st.sampled_from([0, -1, 1, 2 ** 31, 2 ** 63, -2 ** 63, 10 ** 30]),
    st.floats(allow_nan=True, allow_infinity=True),
    st.sampled_from([0.0, -0.0, 1e-300, -1e-300, 1e300, -1e300, 5e-324]),
    st.text(max_size=12), st.sampled_from(["", " ", "1450", "nan", "DICT_4X4_50", "../x", "/etc/passwd",
                                          "2026-12-17T09:30:00Z", "x" * 300, "é\u202e\x00"]),
)
VALUES = st.one_of(SCALARS, st.lists(SCALARS, max_size=6), st.dictionaries(st.text(max_size=6), SCALARS, max_size=3),
                   st.lists(st.lists(st.floats(allow_nan=False, width=32), max_size=4), max_size=4))


@st.composite
def mutated_manifests(draw) -> dict:
    """The minimal manifest with 1–3 mutations: a value replaced (any type, or a numeric
    value scaled/shifted across its range), a key deleted, an unknown key added."""
    m = copy.deepcopy(BASE)
    for _ in range(draw(st.integers(1, 3))):
        paths = _paths(m)
        if not paths:
            break
        path = draw(st.sampled_from(paths))
        try:
            parent = _get(m, path[:-1])
            old = parent[path[-1]]
        except (KeyError, IndexError, TypeError):
            continue
        op = draw(st.sampled_from(["replace", "scale", "delete", "add"]))
        if op == "scale" and isinstance(old, (int, float)) and not isinstance(old, bool):
            f = draw(st.sampled_from([-1.0, 0.0, 1e-9, 0.5, 2.0, 10.0, 1e9]))
            new = old * f + draw(st.sampled_from([0.0, 0.0, -1.0, 1.0, 1000.0, -1000.0]))
            parent[path[-1]] = int(new) if isinstance(old, int) and abs(new) < 2 ** 62 else new
        elif op == "delete":
            if isinstance(parent, dict):
                del parent[path[-1]]
            elif isinstance(parent, list) and parent:
                parent.pop(path[-1])
        elif op == "add" and isinstance(old, dict):
            old[draw(st.sampled_from(["x_note", "extra", "fx", "name", 7, None]))] = draw(SCALARS)
        else:
            parent[path[-1]] = draw(VALUES)
    return m


def _validate(root: Path) -> tuple[int, str]:
    err, out = io.StringIO(), io.StringIO()
    with contextlib.redirect_stderr(err), contextlib.redirect_stdout(out):
        code = main(["validate", str(root)])       # anything but SessionError propagates: a bug
    return code, err.getvalue()


OUTCOMES: list[str] = []      # every example's outcome ("ok" or the error's field), for the catalogue


def _assert_outcome(code: int, stderr: str) -> None:
    assert code in (0, 2), (code, stderr)
    lines = [ln for ln in stderr.splitlines() if ln.strip()]
    parts = lines[-1][len("error: "):].split(": ") if code == 2 and lines else ["ok"]
    OUTCOMES.append(re.sub(r"\d+", "N", ": ".join(parts[:3 if parts[0] == "session.yaml" else 2])))
    if code == 2:
        assert lines and lines[-1].startswith("error: "), stderr
        assert all(ln.startswith(("error: ", "warning: ")) for ln in lines), stderr
        where = lines[-1][len("error: "):]
        assert where.startswith(FILES) or where.startswith(tuple(f"{f}" for f in FILES)), where
        assert "Traceback" not in stderr


@given(m=mutated_manifests())
@FUZZ
def test_fuzz_manifest(fuzz_root: Path, m: dict):
    try:
        text = yaml.safe_dump(m, sort_keys=False, allow_unicode=True)
    except yaml.YAMLError:
        return
    (fuzz_root / "session.yaml").write_text(text, encoding="utf-8")
    _assert_outcome(*_validate(fuzz_root))


NUMERIC_PATHS = [p for p in _paths(BASE)
                 if isinstance(_get(BASE, p), (int, float)) and not isinstance(_get(BASE, p), bool)]
NUMBERS = st.one_of(st.floats(allow_nan=True, allow_infinity=True), st.integers(-10 ** 12, 10 ** 12),
                    st.floats(-2000, 2000), st.integers(-200, 2000),
                    st.sampled_from([0, -1, 1, 0.0, -0.0, 1e-12, 360, -360, 1e6, 2 ** 31, 2 ** 64]))


@st.composite
def numeric_manifests(draw) -> dict:
    """The minimal manifest with 1–4 of its numbers replaced by others of any magnitude
    (the ranges: limits, commands, camera, boards, marks, requirements)."""
    m = copy.deepcopy(BASE)
    for path in draw(st.lists(st.sampled_from(NUMERIC_PATHS), min_size=1, max_size=4, unique=True)):
        _get(m, path[:-1])[path[-1]] = draw(NUMBERS)
    return m


@given(m=numeric_manifests())
@FUZZ
def test_fuzz_manifest_numbers(fuzz_root: Path, m: dict):
    """Numbers across their ranges. When the validator accepts, what the stages derive from
    them first is finite: cameras, board geometry, commands inside the limits."""
    (fuzz_root / "session.yaml").write_text(yaml.safe_dump(m, sort_keys=False), encoding="utf-8")
    (fuzz_root / "survey/picks.csv").write_text(PICKS)
    code, err = _validate(fuzz_root)
    _assert_outcome(code, err)
    if code == 0:
        from pipeline.session.manifest import load_session
        s = load_session(fuzz_root, check_images=False)
        for side in ("left", "right"):
            assert np.isfinite(s.camera(side).K).all()
        for b in s.manifest.test_object.boards:
            assert np.isfinite(b.board_to_object(b.dot_grid_mm().reshape(-1, 2))).all()
        lim = s.manifest.manipulator.limits
        for c in [*s.manifest.registration.poses, s.manifest.lazma.control_command]:
            assert lim.az_deg[0] <= c.az_deg <= lim.az_deg[1] and lim.r_mm[0] <= c.r_mm <= lim.r_mm[1]
            assert lim.h_mm[0] <= c.h_mm <= lim.h_mm[1]


CELLS = st.one_of(st.floats(allow_nan=True, allow_infinity=True).map(repr),
                  st.integers(-10 ** 6, 10 ** 6).map(str),
                  st.sampled_from(["", " ", "nan", "inf", "-inf", "1e400", "0x10", "1_0", "T1", "target", "manual",
                                   "3,4", '"', "é", "\x00", "32.5 ", " 10"]),
                  st.text(max_size=8))
HEADERS = st.one_of(st.just("id,kind,x_left,y_left,x_right,y_right"),
                    st.just("id,kind,x_left,y_left,x_right,y_right,x_note"),
                    st.just("\ufeffid,kind,x_left,y_left,x_right,y_right"),
                    st.just("kind,id,x_left,y_left,x_right,y_right"), st.just(""), st.text(max_size=30))


@st.composite
def picks_files(draw) -> bytes:
    header = draw(HEADERS)
    rows = draw(st.lists(st.lists(CELLS, min_size=0, max_size=8), max_size=6))
    body = "\n".join([header] + [",".join(r) for r in rows]) + draw(st.sampled_from(["", "\n", "\r\n"]))
    data = body.encode("utf-8", "surrogatepass")
    if draw(st.booleans()) and data:
        cut = draw(st.integers(0, len(data)))
        data = data[:cut] + draw(st.binary(max_size=8)) + data[cut:]
    return data


@given(data=picks_files())
@FUZZ
def test_fuzz_picks(fuzz_root: Path, data: bytes):
    (fuzz_root / "session.yaml").write_text(yaml.safe_dump(BASE, sort_keys=False))
    (fuzz_root / "survey/picks.csv").write_bytes(data)
    _assert_outcome(*_validate(fuzz_root))


@given(rows=st.lists(st.tuples(st.sampled_from(["D1", "D2", "bad id", ""]), st.sampled_from(["target", "manual", "x"]),
                               CELLS, CELLS), max_size=5),
       header=st.sampled_from(["id,kind,x_oskm,y_oskm", "id,kind,x,y", "id,kind,x_oskm,y_oskm,x_z"]))
@FUZZ
def test_fuzz_dem_picks(fuzz_root: Path, rows, header):
    (fuzz_root / "session.yaml").write_text(yaml.safe_dump(BASE, sort_keys=False))
    extra = ",0" if header.endswith("x_z") else ""
    (fuzz_root / "survey/dem_picks.csv").write_text("\n".join([header] + [",".join(r) + extra for r in rows]) + "\n",
                                                    encoding="utf-8", errors="surrogatepass")
    try:
        _assert_outcome(*_validate(fuzz_root))
    finally:
        (fuzz_root / "survey/dem_picks.csv").unlink()


@given(op=st.sampled_from(["truncate", "flip", "splice", "header"]), pos=st.floats(0, 1), val=st.integers(0, 255),
       n=st.integers(1, 16))
@FUZZ
def test_fuzz_image_bytes(fuzz_root: Path, op: str, pos: float, val: int, n: int):
    """A valid PNG truncated, with bytes changed, with random bytes spliced in, or with its
    IHDR width/height/depth/colour bytes changed (CRC kept right)."""
    from tests.pipeline.test_hardening import make_png
    rel = "lazma/reference_left.png"
    good = (fuzz_root / "survey/left.png").read_bytes()
    k = int(pos * (len(good) - 1))
    if op == "truncate":
        data = good[:k]
    elif op == "flip":
        data = good[:k] + bytes([val]) * n + good[k + n:]
    elif op == "splice":
        data = good[:k] + bytes([val]) * n + good[k:]
    else:
        w = [64, 0, 1, 63, 65, 2 ** 31 - 1, 2 ** 16, val][n % 8]
        h = [64, 64, 0, 64, 2 ** 20, 64, 2 ** 16, val][(n + val) % 8]
        data = make_png(w, h, [8, 16, 1, 2, 4, 7, 8, 32][val % 8], [0, 2, 3, 4, 6, 1, 5, 0][n % 8])
    (fuzz_root / "session.yaml").write_text(yaml.safe_dump(BASE, sort_keys=False))
    (fuzz_root / rel).write_bytes(data)
    try:
        code, err = _validate(fuzz_root)
        _assert_outcome(code, err)
        if code == 2:
            assert err.splitlines()[-1].startswith(f"error: {rel}: "), err
    finally:
        (fuzz_root / rel).write_bytes(good)


def test_fuzz_catalogue_is_not_vacuous(fuzz_root: Path):
    """After the fuzzers above (same module): they reached both acceptance and refusals of many
    different files and fields, i.e. the strategies exercise the validator."""
    if not OUTCOMES:
        pytest.skip("run with the fuzz tests above")
    from collections import Counter
    c = Counter(OUTCOMES)
    print("fuzz outcomes:", dict(c.most_common()))
    assert c["ok"] >= 10 and sum(v for k, v in c.items() if k != "ok") >= 100
    assert len(c) >= 15, c

@pytest.fixture(scope="module")
def fuzz_root(tmp_path_factory) -> Path:
    """One minimal session reused by every example (each test rewrites what it fuzzes)."""
    return write_minimal_session(tmp_path_factory.mktemp("fuzz") / "s")
