"""Cached renders: ``ensure_session(name, seed)`` renders once per scene/code version."""
from __future__ import annotations

import hashlib
import logging
import os
import shutil
import tempfile
import time
from pathlib import Path

from .config import scene_path

__all__ = ["ensure_session", "cache_root", "source_hash"]

log = logging.getLogger("simulator")
_PKG = Path(__file__).resolve().parent
_DEFAULT_ROOT = _PKG.parent / ".cache" / "sessions"


def cache_root() -> Path:
    """The cache folder: ``$STEREO_CACHE`` if set, else ``<repo>/.cache/sessions``."""
    env = os.environ.get("STEREO_CACHE")
    return Path(env) if env else _DEFAULT_ROOT


def source_hash() -> str:
    """SHA-256 over the simulator's source files (names and contents)."""
    h = hashlib.sha256()
    for p in sorted(_PKG.rglob("*.py")):
        h.update(p.relative_to(_PKG).as_posix().encode())
        h.update(b"\0")
        h.update(p.read_bytes())
    return h.hexdigest()


def session_key(name: str, seed: int | None) -> str:
    """Hash of the scene file content, the seed and the simulator's sources (16 hex)."""
    h = hashlib.sha256()
    h.update(scene_path(name).read_bytes())
    h.update(f"\0seed={seed}\0".encode())
    h.update(source_hash().encode())
    return h.hexdigest()[:16]


def _remove_stale(root: Path, label: str, max_age_s: float = 6 * 3600) -> None:
    """Delete temporary render folders of ``label`` left by killed renders (older than ``max_age_s``)."""
    now = time.time()
    for p in root.glob(f".{label}-*"):
        try:
            if p.is_dir() and now - p.stat().st_mtime > max_age_s:
                shutil.rmtree(p, ignore_errors=True)
        except OSError:
            pass


def ensure_session(name: str, seed: int | None = None) -> Path:
    """Return a rendered session for a scene, rendering it only if not cached.

    The folder is ``<cache>/<name>[-s<seed>]-<hash>/``; the hash covers the
    scene.yaml content, the seed and the simulator's sources. The render goes
    to a temporary sibling folder that is renamed into place; if another
    process won the race, its folder is used and ours is discarded.

    Parameters
    ----------
    name : scene name (``sample_sessions/<name>/scene.yaml``) or path to a scene.yaml
    seed : optional seed override (the scene's own seed is no override: ``bench`` and
        ``bench`` at seed 1 are one render when the scene's seed is 1)
    """
    from .config import load_scene
    from .session import render_session

    p = scene_path(name)
    if seed is not None and int(seed) == load_scene(p).seed:
        seed = None
    stem = p.parent.name if p.stem == "scene" else p.stem
    label = stem + (f"-s{seed}" if seed is not None else "")
    final = cache_root() / f"{label}-{session_key(name, seed)}"
    if (final / "session.yaml").is_file() and (final / "truth" / "truth.json").is_file():
        return final
    final.parent.mkdir(parents=True, exist_ok=True)
    _remove_stale(final.parent, label)
    tmp = Path(tempfile.mkdtemp(prefix=f".{final.name}.", dir=final.parent))
    try:
        render_session(name, tmp, seed=seed)
        try:
            os.rename(tmp, final)
        except OSError:
            if not (final / "session.yaml").is_file():
                raise
            log.info("another process rendered %s first; using it", final)
    finally:
        if tmp.exists():
            shutil.rmtree(tmp, ignore_errors=True)
    return final
