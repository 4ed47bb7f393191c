"""Paired read/write functions for the pipeline's files (JSON, marks CSV, PNG, float TIFF,
GeoTIFF, PLY).

Every writer is checked (issue 20, "faults while writing, never silent"): the bytes are made in
memory (OpenCV's encoder, rasterio's MemoryFile, tifffile into a buffer), then written by
:func:`atomic_write_bytes` into a temporary file beside the target and renamed over it. A
failed write (a full disk, a read-only file system, a file-size limit) removes the temporary
file and raises :class:`~pipeline.common.errors.OutputError` naming the path with the OS's own
words (``No space left on device``), so the CLI prints ``error: <path>: <words>`` and exits 2,
and no partial file is ever left under the target's name.
"""

from __future__ import annotations

import csv
import errno
import fcntl
import io
import json
import math
import os
import tempfile
from collections.abc import Iterable, Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import numpy as np

from pipeline import FORMAT
from pipeline.common.errors import InputFileError, OutputError

WRITE_ERRNOS = frozenset({errno.ENOSPC, errno.EDQUOT, errno.EROFS, errno.EFBIG, errno.EIO, errno.EACCES,
                          errno.EPERM})
"""The errors of a write that are the output folder's fault, not the pipeline's (full disk,
quota, read-only, file-size limit, I/O error, permissions)."""


def os_words(exc: OSError) -> str:
    """The OS's own words for an OSError (``No space left on device``)."""
    if exc.strerror:
        return exc.strerror
    if exc.errno:
        return os.strerror(exc.errno)
    return str(exc) or exc.__class__.__name__


def output_error(path: Path | str, exc: OSError) -> OutputError:
    """The :class:`OutputError` of a failed write of ``path``."""
    return OutputError(str(path), os_words(exc))


def make_dirs(path: Path) -> None:
    """``mkdir -p``, an OSError as :class:`OutputError` naming the folder."""
    try:
        Path(path).mkdir(parents=True, exist_ok=True)
    except FileExistsError:
        raise OutputError(str(path), "exists and is not a folder") from None
    except OSError as exc:
        raise output_error(path, exc) from None


def atomic_write_bytes(path: Path, data: bytes) -> None:
    """Write ``data`` to ``path`` whole or not at all (temporary file beside it, then rename).

    Raises
    ------
    OutputError
        The write failed (``error: <path>: No space left on device``); the temporary file is
        removed and ``path`` is as it was.
    """
    path = Path(path)
    make_dirs(path.parent)
    tmp = path.with_name(f".{path.name}.tmp{os.getpid()}")
    try:
        with open(tmp, "wb") as fh:
            fh.write(data)
            fh.flush()
        os.replace(tmp, path)
    except OSError as exc:
        try:
            tmp.unlink(missing_ok=True)
        except OSError:
            pass
        raise output_error(path, exc) from None


def _clean(obj: Any) -> Any:
    """JSON-safe copy: numpy → Python, NaN/inf → None."""
    if isinstance(obj, dict):
        return {str(k): _clean(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_clean(v) for v in obj]
    if isinstance(obj, np.ndarray):
        return _clean(obj.tolist())
    if isinstance(obj, (np.floating, float)):
        v = float(obj)
        return v if math.isfinite(v) else None
    if isinstance(obj, (np.integer,)):
        return int(obj)
    if isinstance(obj, np.bool_):
        return bool(obj)
    return obj


def write_json(path: Path, data: dict[str, Any], session_id: str | None = None) -> None:
    """Write an output JSON (with ``format`` and ``session_id`` first), via a temp file + rename."""
    body: dict[str, Any] = {"format": FORMAT}
    if session_id is not None:
        body["session_id"] = session_id
    body.update(data)
    atomic_write_text(path, json.dumps(_clean(body), indent=1, allow_nan=False) + "\n")


def atomic_write_text(path: Path, text: str) -> None:
    """UTF-8 text, whole or not at all (:func:`atomic_write_bytes`)."""
    atomic_write_bytes(Path(path), text.encode("utf-8"))


def write_png(path: Path, img: np.ndarray) -> None:
    """A PNG (8- or 16-bit, gray or BGR), encoded in memory by OpenCV and written checked.

    Raises
    ------
    OutputError
        OpenCV cannot encode the array, or the write failed (the OS's words).
    """
    import cv2
    ok, buf = cv2.imencode(".png", np.ascontiguousarray(img))
    if not ok:
        raise OutputError(str(path), f"OpenCV cannot encode a PNG of a {img.dtype} array of shape {img.shape}")
    atomic_write_bytes(Path(path), buf.tobytes())


def write_mesh_ply(path: Path, mesh: Any) -> None:
    """An open3d triangle mesh as binary PLY: open3d writes into a private temporary folder
    (it gives no reason when it fails), then the bytes are written checked to ``path``.

    Raises
    ------
    OutputError
        open3d could not write the mesh, or the write failed (the OS's words).
    """
    import open3d as o3d
    try:
        with tempfile.TemporaryDirectory(prefix="mesh-") as d:
            tmp = Path(d) / "mesh.ply"
            if not o3d.io.write_triangle_mesh(tmp, mesh, write_ascii=False) or not tmp.is_file():
                raise OutputError(str(path), "open3d could not write the mesh (temporary folder "
                                             f"{tempfile.gettempdir()} full?)")
            data = tmp.read_bytes()
    except OSError as exc:
        raise output_error(path, exc) from None
    atomic_write_bytes(Path(path), data)


@contextmanager
def file_lock(path: Path) -> Iterator[None]:
    """Hold an exclusive ``flock`` on ``path`` (created if missing) for the ``with`` block:
    processes that share a folder (two runs of one session, parallel test workers) take turns.
    The lock ends with the process, so a killed holder never leaves it taken."""
    path.parent.mkdir(parents=True, exist_ok=True)
    with open(path, "w") as fh:
        fcntl.flock(fh, fcntl.LOCK_EX)
        try:
            yield
        finally:
            fcntl.flock(fh, fcntl.LOCK_UN)


def read_json(path: Path, rel: str | None = None) -> dict[str, Any]:
    try:
        return json.loads(Path(path).read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise InputFileError(rel or str(path), "file is missing") from None
    except (OSError, ValueError) as exc:
        raise InputFileError(rel or str(path), f"cannot read JSON ({exc.__class__.__name__})") from None


DOT_COLUMNS = ["board", "i", "j", "x", "y", "sigma_px"]
MARK_COLUMNS = ["mark", "x", "y", "sigma_px"]


def write_dots_csv(path: Path, rows: Iterable[tuple[str, int, int, float, float, float]]) -> None:
    """``board,i,j,x,y,sigma_px`` (pixels, OpenCV convention), written checked."""
    fh = io.StringIO(newline="")
    w = csv.writer(fh)
    w.writerow(DOT_COLUMNS)
    for b, i, j, x, y, s in rows:
        w.writerow([b, int(i), int(j), f"{x:.4f}", f"{y:.4f}", f"{s:.4f}"])
    atomic_write_text(path, fh.getvalue())


def write_marks_csv(path: Path, rows: Iterable[tuple[str, float, float, float]]) -> None:
    """``mark,x,y,sigma_px``, written checked."""
    fh = io.StringIO(newline="")
    w = csv.writer(fh)
    w.writerow(MARK_COLUMNS)
    for m, x, y, s in rows:
        w.writerow([m, f"{x:.4f}", f"{y:.4f}", f"{s:.4f}"])
    atomic_write_text(path, fh.getvalue())


def read_table_csv(path: Path) -> list[dict[str, str]]:
    """Rows of a CSV with a header (dots and arm marks)."""
    with open(path, newline="") as fh:
        return list(csv.DictReader(fh))


def write_float_tif(path: Path, arr: np.ndarray) -> None:
    """float32 (rows, cols) TIFF (NaN where unknown), encoded in memory and written checked."""
    import tifffile
    buf = io.BytesIO()
    tifffile.imwrite(buf, np.asarray(arr, dtype=np.float32))
    atomic_write_bytes(Path(path), buf.getvalue())


def read_float_tif(path: Path) -> np.ndarray:
    """A single-band TIFF (plain or GeoTIFF) as float32 (rows, cols), as stored."""
    import tifffile
    return tifffile.imread(path).astype(np.float32)


OSKM_NAME = "OSKM (Luna-Glob sampling-arm fixed manipulator frame, local engineering frame)"
"""Name of the local engineering CRS of the DEM rasters."""
OSKM_WKT = (f'LOCAL_CS["{OSKM_NAME}",LOCAL_DATUM["OSKM",32767],'
            'UNIT["millimetre",0.001,AUTHORITY["EPSG","1025"]],AXIS["X",EAST],AXIS["Y",NORTH]]')
"""WKT1 of that CRS: a Cartesian X/Y frame in millimetres, no geodetic datum."""


def grid_transform(origin_mm: tuple[float, float], cell_mm: float) -> Any:
    """The affine pixel → OSKM transform of a DEM grid.

    Parameters
    ----------
    origin_mm : (float, float)
        OSKM X, Y of the centre of cell [0, 0], mm.
    cell_mm : float
        Cell size, mm.

    Returns
    -------
    affine.Affine
        Maps (col, row) of a cell's *corner* to OSKM (X, Y), mm: columns along +X, rows
        along +Y (row 0 has the smallest Y, as ``dem.json`` says), so the y pixel size is
        positive ("south-up" to a GIS; GDAL, rasterio and QGIS place it correctly).
    """
    from rasterio.transform import Affine
    h = cell_mm / 2
    return Affine(cell_mm, 0.0, origin_mm[0] - h, 0.0, cell_mm, origin_mm[1] - h)


def write_geotiff(path: Path, arr: np.ndarray, origin_mm: tuple[float, float], cell_mm: float,
                  nodata: float | int | None = float("nan"), description: str = "",
                  units: str = "mm") -> None:
    """One-band GeoTIFF on a DEM grid, in the OSKM frame (mm), with rasterio.

    Parameters
    ----------
    path : Path
        The file to write (its folder is created).
    arr : ndarray (rows, cols)
        float32 values (NaN where unknown) or uint8 codes; row 0 is the smallest OSKM Y.
    origin_mm : (float, float)
        OSKM X, Y of the centre of cell [0, 0], mm (``dem.json``'s ``origin_mm``).
    cell_mm : float
        Cell size, mm.
    nodata : float or int or None
        The band's nodata value (NaN for heights; None for none).
    description : str
        The band's description (what the values are).
    units : str
        The band's unit (``mm``; ``""`` for codes).

    The array is stored as given (``read_float_tif`` and any TIFF reader get the same
    array as before); the georeferencing is the transform of :func:`grid_transform`, the
    CRS :data:`OSKM_WKT`, and the tags ``FRAME=oskm`` and ``CELL_CENTER_00_MM``.
    """
    import rasterio
    from rasterio.crs import CRS
    from rasterio.io import MemoryFile
    a = np.asarray(arr)
    if a.ndim != 2:
        raise ValueError(f"write_geotiff needs a 2-D array, got shape {a.shape}")
    if a.dtype != np.uint8:
        a = a.astype(np.float32)
    profile = {"driver": "GTiff", "width": a.shape[1], "height": a.shape[0], "count": 1, "dtype": a.dtype.name,
               "crs": CRS.from_wkt(OSKM_WKT), "transform": grid_transform(origin_mm, cell_mm),
               "nodata": nodata, "compress": "deflate"}
    # GDAL writes into memory (/vsimem: a full disk cannot half-write it, and GDAL's errors
    # there are rasterio exceptions), then the bytes are written checked
    with rasterio.Env(GDAL_PAM_ENABLED="NO"):      # everything inside the TIFF, no .aux.xml beside it
        with MemoryFile(ext=".tif") as mem:
            with mem.open(**profile) as dst:
                dst.write(a, 1)
                dst.update_tags(FRAME="oskm", UNITS="mm", CELL_CENTER_00_MM=f"{origin_mm[0]!r} {origin_mm[1]!r}",
                                ROWS="row 0 = smallest OSKM Y")
                if description:
                    dst.set_band_description(1, description)
                if units:
                    dst.set_band_unit(1, units)
            data = mem.read()
    atomic_write_bytes(Path(path), data)


def write_world_file(path: Path, origin_mm: tuple[float, float], cell_mm: float) -> None:
    """An ESRI world file (``.pgw`` beside a ``.png``) for an image on a DEM grid.

    Parameters
    ----------
    path : Path
        The world file (``dem/ortho.pgw`` for ``dem/ortho.png``).
    origin_mm : (float, float)
        OSKM X, Y of the centre of pixel [0, 0] (the DEM's cell [0, 0]), mm.
    cell_mm : float
        Pixel size, mm; row 0 is the smallest Y, so the y size is positive.

    The six lines are the x pixel size, two rotation terms (0), the y pixel size and the
    X, Y of the centre of the first pixel. A world file holds no CRS: the frame is OSKM, mm.
    """
    lines = [cell_mm, 0.0, 0.0, cell_mm, origin_mm[0], origin_mm[1]]
    atomic_write_text(path, "".join(f"{float(v)!r}\n" for v in lines))
