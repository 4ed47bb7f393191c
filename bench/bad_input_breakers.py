"""The breakers of the adversarial sweep (``bench/bad_inputs.py``): a :class:`Case` and the
functions that break a copy of a session in place (manifest fields, text and raw bytes,
images, swaps and copies, folders and ``out/``)."""
from __future__ import annotations

import json
import os
import shutil
import struct
import zlib
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import yaml


@dataclass
class Case:
    """One broken copy.

    Attributes
    ----------
    name : str
        Short description, unique.
    group : str
        manifest, image, picks, folder or stage.
    breaker : callable
        ``breaker(session_folder)`` breaks the copy in place.
    expect : str
        ``ok``, ``refuse`` (exit 2) or ``either``.
    where : str
        For refusals: the start of the ``<file or field>`` part the error line must have.
    upfront : bool
        ``validate`` must already refuse it (checks up front); False for what only a stage can tell.
    args : tuple of str
        Extra arguments of ``run``.
    out : str
        The output folder to check, relative to the session (``--out`` cases).
    warns : str
        For an input a stage may set aside (``either``): on exit 0 a warning must name this.
    """

    name: str
    group: str
    breaker: Callable[[Path], None]
    expect: str
    where: str = ""
    upfront: bool = True
    args: tuple[str, ...] = ()
    out: str = "out"
    warns: str = ""


# --------------------------------------------------------------------------- helpers


def _yaml(root: Path) -> dict:
    return yaml.safe_load((root / "session.yaml").read_text())


def _write_yaml(root: Path, m: Any) -> None:
    (root / "session.yaml").write_text(yaml.safe_dump(m, sort_keys=False, allow_unicode=True))


def _get(m: Any, path: str) -> Any:
    for k in path.split("."):
        m = m[int(k)] if isinstance(m, list) else m[k]
    return m


def man(path: str, value: Any) -> Callable[[Path], None]:
    """Set one manifest field (dotted path, list indices as numbers)."""
    def f(root: Path) -> None:
        m = _yaml(root)
        parent, last = (path.rsplit(".", 1) + [""])[:2] if "." in path else ("", path)
        d = _get(m, parent) if parent else m
        if isinstance(d, list):
            d[int(last)] = value
        else:
            d[last] = value
        _write_yaml(root, m)
    return f


def man_del(path: str) -> Callable[[Path], None]:
    def f(root: Path) -> None:
        m = _yaml(root)
        parent, last = path.rsplit(".", 1) if "." in path else ("", path)
        d = _get(m, parent) if parent else m
        del d[int(last) if isinstance(d, list) else last]
        _write_yaml(root, m)
    return f


def man_fn(fn: Callable[[dict], None]) -> Callable[[Path], None]:
    def f(root: Path) -> None:
        m = _yaml(root)
        fn(m)
        _write_yaml(root, m)
    return f


def text(rel: str, fn: Callable[[str], str]) -> Callable[[Path], None]:
    """Rewrite a text file (new inode: the copy never shares a file with the render cache)."""
    def f(root: Path) -> None:
        p = root / rel
        t = fn(p.read_text())
        p.unlink()
        p.write_text(t)
    return f


def raw(rel: str, data: bytes | Callable[[bytes], bytes]) -> Callable[[Path], None]:
    def f(root: Path) -> None:
        p = root / rel
        old = p.read_bytes() if p.is_file() else b""
        new = data(old) if callable(data) else data
        if p.is_file() or p.is_symlink():
            p.unlink()
        p.parent.mkdir(parents=True, exist_ok=True)
        p.write_bytes(new)
    return f


def img(rel: str, fn: Callable[[np.ndarray], np.ndarray]) -> Callable[[Path], None]:
    """Replace an image by ``fn(image)`` (read unchanged, written as PNG)."""
    def f(root: Path) -> None:
        p = root / rel
        a = cv2.imread(str(p), cv2.IMREAD_UNCHANGED)
        p.unlink()
        assert cv2.imwrite(str(p), fn(a)), rel
    return f


def each_image(root: Path, fn: Callable[[np.ndarray], np.ndarray], top: str = "") -> None:
    for p in sorted(root.rglob("*.png")):
        rel = p.relative_to(root).as_posix()
        if rel.startswith(("out/", "truth/")) or not rel.startswith(top):
            continue
        img(rel, fn)(root)


def all_images(fn: Callable[[np.ndarray], np.ndarray], top: str = "") -> Callable[[Path], None]:
    return lambda root: each_image(root, fn, top)


def swap(a: str, b: str) -> Callable[[Path], None]:
    def f(root: Path) -> None:
        tmp = root / (a + ".swap")
        os.replace(root / a, tmp)
        os.replace(root / b, root / a)
        os.replace(tmp, root / b)
    return f


def copy_over(src: str, dst: str) -> Callable[[Path], None]:
    def f(root: Path) -> None:
        (root / dst).unlink()
        shutil.copyfile(root / src, root / dst)
    return f


def both(*fs: Callable[[Path], None]) -> Callable[[Path], None]:
    def f(root: Path) -> None:
        for g in fs:
            g(root)
    return f


def rm(rel: str) -> Callable[[Path], None]:
    def f(root: Path) -> None:
        p = root / rel
        if p.is_dir() and not p.is_symlink():
            shutil.rmtree(p)
        else:
            p.unlink()
    return f


def symlink(rel: str, target: Callable[[Path], str | Path]) -> Callable[[Path], None]:
    def f(root: Path) -> None:
        p = root / rel
        t = target(root)
        if p.is_dir() and not p.is_symlink():
            shutil.rmtree(p)
        elif p.exists() or p.is_symlink():
            p.unlink()
        os.symlink(t, p)
    return f


def black(a: np.ndarray) -> np.ndarray:
    return np.zeros_like(a)


def white(a: np.ndarray) -> np.ndarray:
    return np.full_like(a, np.iinfo(a.dtype).max)


def noise(a: np.ndarray) -> np.ndarray:
    return np.random.default_rng(7).integers(0, np.iinfo(a.dtype).max, a.shape, endpoint=True).astype(a.dtype)


def to16(a: np.ndarray) -> np.ndarray:
    return a.astype(np.uint16) * 257 if a.dtype == np.uint8 else a


def rgb(a: np.ndarray) -> np.ndarray:
    return cv2.cvtColor(a, cv2.COLOR_GRAY2BGR)


def rgba(a: np.ndarray) -> np.ndarray:
    return cv2.cvtColor(a, cv2.COLOR_GRAY2BGRA)


def resize(w: int, h: int) -> Callable[[np.ndarray], np.ndarray]:
    return lambda a: cv2.resize(a, (w, h), interpolation=cv2.INTER_AREA)


def _chunk(kind: bytes, body: bytes) -> bytes:
    return struct.pack(">I", len(body)) + kind + body + struct.pack(">I", zlib.crc32(kind + body))


def palette_png(rel: str) -> Callable[[Path], None]:
    """The image as an 8-bit palette PNG with a gray palette (written by hand: cv2 writes none)."""
    def f(root: Path) -> None:
        a = cv2.imread(str(root / rel), cv2.IMREAD_GRAYSCALE)
        h, w = a.shape
        ihdr = struct.pack(">IIBBBBB", w, h, 8, 3, 0, 0, 0)
        rows = b"".join(b"\0" + a[y].tobytes() for y in range(h))
        data = (b"\x89PNG\r\n\x1a\n" + _chunk(b"IHDR", ihdr) + _chunk(b"PLTE", bytes(v for i in range(256)
                                                                                    for v in (i, i, i)))
                + _chunk(b"IDAT", zlib.compress(rows)) + _chunk(b"IEND", b""))
        raw(rel, data)(root)
    return f


def encoded(ext: str, rel: str) -> Callable[[Path], None]:
    """The image's pixels in another format (JPEG, TIFF, BMP) under its .png name."""
    def f(root: Path) -> None:
        a = cv2.imread(str(root / rel), cv2.IMREAD_UNCHANGED)
        ok, buf = cv2.imencode(ext, a)
        assert ok
        raw(rel, buf.tobytes())(root)
    return f


def session_is_file(root: Path) -> None:
    shutil.rmtree(root)
    root.write_text("not a folder\n")


def poses_fn(fn: Callable[[list], None]) -> Callable[[Path], None]:
    return man_fn(lambda m: fn(m["registration"]["poses"]))


def _dup_pose(poses: list) -> None:
    poses[1] = dict(poses[0])


def _same_commands(poses: list) -> None:
    for p in poses[1:]:
        p.update({k: poses[0][k] for k in ("az_deg", "r_mm", "h_mm")})


def _rename_pose_folder(root: Path) -> None:
    os.replace(root / "registration/pose_03", root / "registration/pose_3")


def _out_is_file(root: Path) -> None:
    shutil.rmtree(root / "out")
    (root / "out").write_text("a file where out/ should be\n")


def _lock_is_dir(root: Path) -> None:
    (root / "out/.lock").unlink(missing_ok=True)
    (root / "out/.lock").mkdir()


def _staging_leftover(root: Path) -> None:
    """A killed earlier run: a half-written staging folder and a temporary file."""
    (root / "out/.staging/orient").mkdir(parents=True, exist_ok=True)
    (root / "out/.staging/orient/orientation.json").write_text('{"format": "stereo-se')
    (root / "out/.orientation.json.tmp999").write_text('{"form')


def _journal_leftover(root: Path) -> None:
    """A commit interrupted after its journal was written: a staged lazma.json waits to move."""
    staged = root / "out/.staging/align_lazma/lazma.json"
    staged.parent.mkdir(parents=True, exist_ok=True)
    shutil.copyfile(root / "out/lazma.json", staged)
    (root / "out/.journal.json").write_text(json.dumps({"moves": [[".staging/align_lazma/lazma.json", "lazma.json"]]}))


def _junk_files(root: Path) -> None:
    for rel in ("calibration/.DS_Store", "calibration/Thumbs.db", "registration/pose_01/notes.txt",
                "calibration/to_top/left.png", "survey/picks.csv.bak", "README.txt"):
        (root / rel).parent.mkdir(parents=True, exist_ok=True)
        (root / rel).write_bytes(b"junk")


def _symlink_inside(root: Path) -> None:
    """An image that is a symlink to a file inside the session (allowed)."""
    (root / "x_store").mkdir()
    os.replace(root / "survey/left.png", root / "x_store/survey_left.png")
    os.symlink("../x_store/survey_left.png", root / "survey/left.png")


def _base(root: Path) -> Path:
    return Path(os.environ["BAD_INPUTS_BASE"])


PICKS = "survey/picks.csv"
DEM_PICKS = "survey/dem_picks.csv"
HEADER = "id,kind,x_left,y_left,x_right,y_right"
CAL = "calibration/to_center/left.png"


def _picks_rows(t: str) -> list[str]:
    return t.strip().splitlines()[1:]

