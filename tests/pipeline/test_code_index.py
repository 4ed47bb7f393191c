"""The engine's index of each source file's imports, kept between runs (a rerun's time): an
edited file is parsed again, a broken index is ignored, and the stage code hash is the same
with the index as without it."""

from __future__ import annotations

import os
from pathlib import Path

import pytest

from pipeline.engine import hashing


@pytest.fixture
def fresh_index(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> Path:
    idx = tmp_path / "code_index.json"
    monkeypatch.setattr(hashing, "CODE_INDEX", idx)
    monkeypatch.setattr(hashing, "_index", None)
    monkeypatch.setattr(hashing, "_index_dirty", False)
    hashing.code_files.cache_clear()        # an earlier test in this process may have asked already
    return idx


def _key(p: Path) -> tuple[str, int, int]:
    st = p.stat()
    return str(p), st.st_mtime_ns, st.st_size


def test_an_edited_file_is_read_again(fresh_index: Path, tmp_path: Path):
    src = tmp_path / "mod.py"
    src.write_text("import pipeline.common.io\n")
    assert hashing._indexed(*_key(src))[0] == {"pipeline.common.io"}
    hashing._save_index()
    assert fresh_index.is_file()
    src.write_text("import pipeline.common.errors\nCODE_DATA = ['reports']\n")
    os.utime(src, ns=(1, 2))
    hashing._index = None                       # as a new process: read from the file
    imports, data = hashing._indexed(*_key(src))
    assert imports == {"pipeline.common.errors"} and data == ("reports",)


def test_a_broken_index_is_ignored(fresh_index: Path):
    fresh_index.write_text("{not json")
    files = hashing.code_files("stages.render_report")
    assert any(f.name == "plots.py" for f in files)     # found by parsing


def test_code_hash_is_the_same_from_the_index(fresh_index: Path):
    parsed = hashing.code_version("stages.detect_marks")
    hashing._index = None                       # next process: everything from the saved index
    hashing._imports_of.cache_clear()
    assert fresh_index.is_file()
    assert hashing.code_version("stages.detect_marks") == parsed
    assert hashing._imports_of.cache_info().misses == 0     # nothing was parsed
