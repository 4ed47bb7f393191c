"""The runner's files under ``out/``: the commit journal (atomic moves of a stage's outputs into
place, rolled forward after a kill), the orphaned temporaries of killed writers, and the earlier
run's state (``run.json``) as far as the runner can trust it (:mod:`pipeline.engine.runner`)."""

from __future__ import annotations

import json
import os
import re
import shutil
import uuid
from pathlib import Path
from typing import Any

from pipeline.common.errors import SessionError
from pipeline.common.io import atomic_write_text, read_json

# --------------------------------------------------------------------------- atomic moves


def apply_journal(out: Path) -> bool:
    """Roll forward an interrupted commit; True when there was one."""
    jpath = out / ".journal.json"
    if not jpath.exists():
        return False
    try:
        moves = json.loads(jpath.read_text())["moves"]
    except (OSError, ValueError, KeyError):
        moves = []   # a journal is written atomically; unreadable means never complete
    trash = out / ".trash"
    for src, dst in moves:
        s, d = out / src, out / dst
        if not s.exists() and not s.is_symlink():
            continue          # already moved
        d.parent.mkdir(parents=True, exist_ok=True)
        if d.exists():
            trash.mkdir(exist_ok=True)
            os.replace(d, trash / uuid.uuid4().hex)
        os.replace(s, d)
    jpath.unlink(missing_ok=True)
    shutil.rmtree(trash, ignore_errors=True)
    return True


_TEMPORARY = re.compile(r"^\..+\.tmp(\d+)$")
"""The name :func:`pipeline.common.io.atomic_write_text` writes first: ``.<name>.tmp<pid>``."""


def remove_orphan_temporaries(out: Path) -> None:
    """Delete the temporary files of writers that died before their rename (a killed run);
    a live process's file is left alone (``evaluate`` may be writing beside a run)."""
    for p in out.rglob(".*.tmp*"):
        m = _TEMPORARY.match(p.name)
        if m and p.is_file() and not Path(f"/proc/{m.group(1)}").exists():
            p.unlink(missing_ok=True)


def commit(out: Path, moves: list[tuple[Path, Path]]) -> None:
    """Move staged outputs into place together (journal, then renames)."""
    rel = [[str(s.relative_to(out)), str(d.relative_to(out))] for s, d in moves]
    atomic_write_text(out / ".journal.json", json.dumps({"moves": rel}))
    apply_journal(out)


# --------------------------------------------------------------------------- the earlier run's state


_RECORD_TYPES: dict[str, type | tuple[type, ...]] = {
    "status": str, "reason": str, "cache_key": str, "declared_params": str, "finished": str, "stale": bool,
    "seconds": (int, float), "peak_rss_mb_so_far": (int, float), "key_parts": dict, "params": dict,
    "inputs": dict, "outputs": dict}
"""The types of the fields of a stage's record in ``run.json`` that the runner reads."""


def json_object(path: Path) -> dict[str, Any] | None:
    """The JSON object in a file; None when the file is absent, unreadable or holds something else."""
    try:
        data = read_json(path) if path.is_file() else None
    except SessionError:
        return None
    return data if isinstance(data, dict) else None


def _hash_entry(v: Any) -> bool:
    return (isinstance(v, list) and len(v) == 3 and isinstance(v[0], int) and isinstance(v[1], int)
            and isinstance(v[2], str))


def _image_entry(v: Any) -> bool:
    return (isinstance(v, dict) and isinstance(v.get("sha256"), str) and isinstance(v.get("warnings"), list)
            and all(isinstance(w, str) for w in v["warnings"]))


def earlier_state(path: Path) -> dict[str, Any]:
    """``run.json`` of the earlier run, as far as the runner can trust it.

    An absent or unreadable file, or one that is not a JSON object, counts as no earlier run
    (every stage runs); a stage record whose fields have the wrong types is dropped (that
    stage runs); hash-table and image entries of the wrong shape are dropped (those files are
    hashed or checked again). A hand-edited or foreign ``run.json`` therefore costs reruns,
    never a crash or a wrongly skipped stage.
    """
    try:
        prev = read_json(path) if path.is_file() else {}
    except SessionError:
        return {}
    if not isinstance(prev, dict):
        return {}
    stages = prev.get("stages")
    prev["stages"] = {n: r for n, r in stages.items() if isinstance(r, dict) and all(
        isinstance(r[k], t) for k, t in _RECORD_TYPES.items() if r.get(k) is not None)} \
        if isinstance(stages, dict) else {}
    table = prev.get("hash_cache")
    prev["hash_cache"] = {k: v for k, v in table.items() if _hash_entry(v)} if isinstance(table, dict) else {}
    checked = prev.get("images_checked")
    prev["images_checked"] = {k: v for k, v in checked.items() if _image_entry(v)} \
        if isinstance(checked, dict) else {}
    return prev
