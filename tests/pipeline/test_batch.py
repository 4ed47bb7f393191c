"""Batch runs on Dask: per-session isolation and the summary."""

from __future__ import annotations

import shutil
from pathlib import Path

from pipeline.batch import find_sessions
from tests.conftest import run_cli


def test_batch_isolates_a_broken_session(sample_run: Path, tmp_path: Path):
    """Two good sessions succeed, the broken one is reported with its one-line error, exit 2."""
    src = sample_run.parent
    good1, good2, bad = tmp_path / "s1", tmp_path / "s2", tmp_path / "s3"
    for d in (good1, good2, bad):
        shutil.copytree(src, d, symlinks=True)
    # a real change in s2: drop one target pick, so its downstream stages rerun
    picks = (good2 / "survey" / "picks.csv").read_text().splitlines()
    keep = [picks[0]] + [ln for ln in picks[1:] if ",target," not in ln] + \
        [ln for ln in picks[1:] if ",target," in ln][1:]
    (good2 / "survey" / "picks.csv").write_text("\n".join(keep) + "\n")
    (bad / "survey" / "right.png").write_bytes(b"not a png")
    r = run_cli("batch", str(tmp_path), "--workers", "2", "--html", str(tmp_path / "summary.html"))
    assert r.returncode == 2, r.stdout + r.stderr
    lines = r.stdout.splitlines()
    row = {ln.split()[0]: ln for ln in lines if ln.startswith(str(tmp_path))}
    assert " ok " in row[str(good1)] and " ok " in row[str(good2)]
    assert "invalid" in row[str(bad)]
    assert row[str(bad)].rstrip().endswith("error: survey/right.png: truncated or corrupt PNG")
    assert "2 passed, 1 failed" in r.stdout
    assert (tmp_path / "summary.html").exists()


def test_find_sessions_nested(minimal_session: Path):
    """Sessions are found in given folders and one or two levels below."""
    assert find_sessions([minimal_session.parent]) == [minimal_session]
    assert find_sessions([minimal_session]) == [minimal_session]
