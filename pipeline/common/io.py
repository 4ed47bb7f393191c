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
import sys
from collections.abc import Iterable, Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import TYPE_CHECKING, Any

from pipeline import FORMAT
from pipeline.common.errors import InputFileError, OutputError

if TYPE_CHECKING:
    import numpy as np

# (numpy is imported by the functions that use it: the engine imports this module before it
# starts the fork server, which imports numpy beside it; issue 22, start-up)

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
    np = sys.modules.get("numpy")       # (not imported: no numpy object can be here)
    if np is None:
        return None if isinstance(obj, float) and not math.isfinite(obj) else obj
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
    import numpy as np
    ok, buf = cv2.imencode(".png", np.ascontiguousarray(img))
    if not ok:
        raise OutputError(str(path), f"OpenCV cannot encode a PNG of a {img.dtype} array of shape {img.shape}")
    atomic_write_bytes(Path(path), buf.tobytes())


def ply_bytes(vertices: np.ndarray, triangles: np.ndarray, normals: np.ndarray | None = None,
              colors: np.ndarray | None = None) -> bytes:
    """A triangle mesh as binary little-endian PLY (the layout open3d writes: double x y z, nx ny nz,
    uchar red green blue; faces as a uchar-counted list of int indices).

    Parameters
    ----------
    vertices : (N, 3) float
    triangles : (M, 3) int
        Vertex indices, counter-clockwise.
    normals : (N, 3) float or None
    colors : (N, 3) float in [0, 1] or None
    """
    import numpy as np

    V = np.asarray(vertices, np.float64).reshape(-1, 3)
    fields = [("x", "<f8"), ("y", "<f8"), ("z", "<f8")]
    nrm = None if normals is None or len(normals) != len(V) else np.asarray(normals, np.float64)
    col = None if colors is None or len(colors) != len(V) else np.asarray(colors, np.float64)
    if nrm is not None:
        fields += [("nx", "<f8"), ("ny", "<f8"), ("nz", "<f8")]
    if col is not None:
        fields += [("red", "u1"), ("green", "u1"), ("blue", "u1")]
    vert = np.empty(len(V), np.dtype(fields))
    for i, a in enumerate("xyz"):
        vert[a] = V[:, i]
    if nrm is not None:
        for i, a in enumerate(("nx", "ny", "nz")):
            vert[a] = nrm[:, i]
    if col is not None:
        c = np.clip(np.rint(col * 255.0), 0, 255).astype(np.uint8)
        for i, a in enumerate(("red", "green", "blue")):
            vert[a] = c[:, i]
    T = np.asarray(triangles, np.int32).reshape(-1, 3)
    face = np.empty(len(T), np.dtype([("n", "u1"), ("v", "<i4", (3,))]))
    face["n"], face["v"] = 3, T
    props = {"<f8": "double", "u1": "uchar"}
    header = ["ply", "format binary_little_endian 1.0", f"element vertex {len(V)}"]
    header += [f"property {props[t]} {name}" for name, t in fields]
    header += [f"element face {len(T)}", "property list uchar int vertex_indices", "end_header"]
    return ("\n".join(header) + "\n").encode("ascii") + vert.tobytes() + face.tobytes()


def write_mesh_ply(path: Path, mesh: Any) -> None:
    """A triangle mesh as binary PLY (:func:`ply_bytes`), written checked. ``mesh`` has
    ``vertices`` and ``triangles`` and optionally ``vertex_normals`` and ``vertex_colors`` (arrays, or
    an open3d TriangleMesh's vectors).

    Raises
    ------
    OutputError
        The write failed (the OS's words).
    """
    import numpy as np

    def arr(name: str) -> np.ndarray | None:
        a = getattr(mesh, name, None)
        return None if a is None else np.asarray(a)

    data = ply_bytes(np.asarray(mesh.vertices), np.asarray(mesh.triangles), arr("vertex_normals"),
                     arr("vertex_colors"))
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
    """float32 (rows, cols) TIFF (NaN where unknown), stored as given, no georeferencing; encoded in memory
    and written checked."""
    import numpy as np
    import tifffile
    buf = io.BytesIO()
    tifffile.imwrite(buf, np.asarray(arr, dtype=np.float32))
    atomic_write_bytes(Path(path), buf.getvalue())


def read_float_tif(path: Path) -> np.ndarray:
    """A single-band TIFF (plain or GeoTIFF) as float32 (rows, cols), in the file's row order.

    For a raster on a DEM grid use :func:`read_grid_tif` (or
    :func:`pipeline.artifacts.dem.read_dem_raster`), which knows the row order."""
    import numpy as np
    import tifffile
    return tifffile.imread(path).astype(np.float32)


# --------------------------------------------------------------------------- rasters on a DEM grid
#
# In memory every raster on a DEM grid has row 0 at the smallest OSKM Y (rows along +Y, the
# order the pipeline's algorithms index), and its grid origin is the centre of that cell. In
# files (SESSION_FORMAT.md, dem/dem.tif) they are north-up: row 0 at the largest Y, a negative
# y pixel size, and dem.json's origin_mm is the centre of the file's first row and column, with
# row_axis "-y". Files of version 1 (no row_axis, or "+y") have rows along +Y. The functions
# below are the only place that turns one order into the other.

ROW_AXIS_NORTH_UP = "-y"
"""``dem.json``'s ``row_axis`` of a north-up file (row 0 the largest Y): what the pipeline writes."""
ROW_AXIS_SOUTH_UP = "+y"
"""``row_axis`` of version-1 files (row 0 the smallest Y); a ``dem.json`` without it means this."""
ROW_AXES = (ROW_AXIS_NORTH_UP, ROW_AXIS_SOUTH_UP)


def row_axis_of(meta: Any) -> str:
    """The row order (``"-y"`` or ``"+y"``) a ``dem.json``-like grid (mapping or record) gives.

    Raises
    ------
    ValueError
        For a ``row_axis`` that is neither.
    """
    ax = meta.get("row_axis") if isinstance(meta, dict) else getattr(meta, "row_axis", None)
    ax = ROW_AXIS_SOUTH_UP if ax is None else str(ax)
    if ax not in ROW_AXES:
        raise ValueError(f"row_axis is {ax!r}, expected '-y' (north-up) or '+y' (version 1)")
    return ax


def file_rows(arr: np.ndarray, row_axis: str) -> np.ndarray:
    """A grid raster's rows between memory order (row 0 the smallest Y) and a file's order.

    The same flip in both directions: memory → file before writing, file → memory after
    reading. ``row_axis`` is the file's (``"-y"``: north-up, rows reversed; ``"+y"``: as is).
    """
    if row_axis not in ROW_AXES:
        raise ValueError(f"row_axis is {row_axis!r}, expected '-y' or '+y'")
    return arr[::-1] if row_axis == ROW_AXIS_NORTH_UP else arr


def file_origin(origin_mm: tuple[float, float], cell_mm: float, rows: int,
                row_axis: str = ROW_AXIS_NORTH_UP) -> tuple[float, float]:
    """The centre of a file's first cell from the memory origin (centre of the smallest-Y cell)."""
    if row_axis == ROW_AXIS_NORTH_UP:
        return (float(origin_mm[0]), float(origin_mm[1]) + (rows - 1) * float(cell_mm))
    return (float(origin_mm[0]), float(origin_mm[1]))


def memory_origin(origin_mm: tuple[float, float], cell_mm: float, rows: int,
                  row_axis: str) -> tuple[float, float]:
    """The centre of the smallest-Y cell from a file's ``origin_mm`` (its first cell's centre)."""
    if row_axis == ROW_AXIS_NORTH_UP:
        return (float(origin_mm[0]), float(origin_mm[1]) - (rows - 1) * float(cell_mm))
    return (float(origin_mm[0]), float(origin_mm[1]))


def _geotiff_row_axis(path: Path) -> str | None:
    """The row order a TIFF's own georeferencing says (sign of its y pixel size), None without one."""
    import tifffile
    with tifffile.TiffFile(path) as tf:
        tags = tf.pages.first.tags
        scale, matrix = tags.get("ModelPixelScaleTag"), tags.get("ModelTransformationTag")
        if matrix is not None:
            e = float(matrix.value[5])
        elif scale is not None and tags.get("ModelTiepointTag") is not None:
            e = -float(scale.value[1])      # GeoTIFF: the y pixel size is minus ScaleY
        else:
            return None
    if e == 0.0:
        return None
    return ROW_AXIS_NORTH_UP if e < 0 else ROW_AXIS_SOUTH_UP


def read_grid_tif(path: Path, row_axis: str, rel: str | None = None, keep_dtype: bool = False) -> np.ndarray:
    """A one-band TIFF on a DEM grid, rows in memory order (row 0 the smallest OSKM Y).

    Parameters
    ----------
    path : Path
        The raster (GeoTIFF, or a plain TIFF such as the simulator's truth).
    row_axis : str
        The row order ``dem.json`` (or the truth's ``dem_truth.json``) gives for its files
        (:func:`row_axis_of`): ``"-y"`` north-up, ``"+y"`` version 1.
    rel : str, optional
        The file's name in error messages.
    keep_dtype : bool
        Keep the stored dtype (uint8 flag codes); otherwise float32.

    Returns
    -------
    ndarray (rows, cols)

    Raises
    ------
    InputFileError
        When the GeoTIFF's own georeferencing (the sign of its y pixel size) contradicts
        ``row_axis``: the raster and its ``dem.json`` are of different writers.
    """
    import numpy as np
    import tifffile
    name = rel or Path(path).name
    try:
        own = _geotiff_row_axis(path)
        a = tifffile.imread(path)
    except (OSError, ValueError, KeyError, IndexError) as exc:
        raise InputFileError(name, f"cannot read TIFF ({exc.__class__.__name__}: {exc})") from None
    if own is not None and own != row_axis:
        raise InputFileError(name, f"its georeferencing has rows along {own[0]}Y (y pixel size "
                                   f"{'negative' if own == ROW_AXIS_NORTH_UP else 'positive'}) but the grid's "
                                   f"row_axis says {row_axis!r}: the raster and dem.json do not belong together")
    if a.ndim != 2:
        raise InputFileError(name, f"expected one band (rows, cols), got shape {list(a.shape)}")
    a = file_rows(a, row_axis)
    return np.ascontiguousarray(a if keep_dtype else a.astype(np.float32))


OSKM_NAME = "OSKM (Luna-Glob sampling-arm fixed manipulator frame, local engineering frame)"
"""Name of the local engineering CRS of the DEM rasters."""
OSKM_WKT = (f'LOCAL_CS["{OSKM_NAME}",LOCAL_DATUM["OSKM",32767],'
            'UNIT["millimetre",0.001,AUTHORITY["EPSG","1025"]],AXIS["X",EAST],AXIS["Y",NORTH]]')
"""WKT1 of that CRS: a Cartesian X/Y frame in millimetres, no geodetic datum."""


def grid_transform(origin_mm: tuple[float, float], cell_mm: float, rows: int) -> Any:
    """The affine pixel → OSKM transform of a north-up file of a DEM grid.

    Parameters
    ----------
    origin_mm : (float, float)
        OSKM X, Y of the centre of the smallest-Y cell (memory order), mm.
    cell_mm : float
        Cell size, mm.
    rows : int
        Number of rows.

    Returns
    -------
    affine.Affine
        Maps (col, row) of a file cell's *corner* to OSKM (X, Y), mm: columns along +X, rows
        along −Y (row 0 has the largest Y), so the y pixel size is negative (north-up).
    """
    from rasterio.transform import Affine
    h = cell_mm / 2
    x0, ytop = file_origin(origin_mm, cell_mm, rows)
    return Affine(cell_mm, 0.0, x0 - h, 0.0, -cell_mm, ytop + h)


def write_geotiff(path: Path, arr: np.ndarray, origin_mm: tuple[float, float], cell_mm: float,
                  nodata: float | int | None = float("nan"), description: str = "",
                  units: str = "mm") -> None:
    """One-band north-up GeoTIFF on a DEM grid, in the OSKM frame (mm), with rasterio.

    Parameters
    ----------
    path : Path
        The file to write (its folder is created).
    arr : ndarray (rows, cols)
        float32 values (NaN where unknown) or uint8 codes, in memory order (row 0 the
        smallest OSKM Y).
    origin_mm : (float, float)
        OSKM X, Y of the centre of cell [0, 0] of ``arr`` (the smallest-Y cell), mm.
    cell_mm : float
        Cell size, mm.
    nodata : float or int or None
        The band's nodata value (NaN for heights; None for none).
    description : str
        The band's description (what the values are).
    units : str
        The band's unit (``mm``; ``""`` for codes).

    The file is north-up (SESSION_FORMAT.md): its row 0 is the largest Y, the y pixel size
    negative (:func:`grid_transform`); :func:`read_grid_tif` with ``row_axis="-y"`` gives
    ``arr`` back. The CRS is :data:`OSKM_WKT`, written as an ESRI PE string beside the
    standard GeoKeys so that GDAL names its unit (millimetre); the tags are ``FRAME=oskm``,
    ``CELL_CENTER_00_MM`` (the centre of the file's first cell) and ``ROWS``.
    """
    import numpy as np
    import rasterio
    from rasterio.crs import CRS
    from rasterio.io import MemoryFile
    a = np.asarray(arr)
    if a.ndim != 2:
        raise ValueError(f"write_geotiff needs a 2-D array, got shape {a.shape}")
    if a.dtype != np.uint8:
        a = a.astype(np.float32)
    x0, ytop = file_origin(origin_mm, cell_mm, a.shape[0])
    profile = {"driver": "GTiff", "width": a.shape[1], "height": a.shape[0], "count": 1, "dtype": a.dtype.name,
               "crs": CRS.from_wkt(OSKM_WKT), "transform": grid_transform(origin_mm, cell_mm, a.shape[0]),
               "nodata": nodata, "compress": "deflate", "GEOTIFF_KEYS_FLAVOR": "ESRI_PE"}
    # GDAL writes into memory (/vsimem: a full disk cannot half-write it, and GDAL's errors
    # there are rasterio exceptions), then the bytes are written checked
    with rasterio.Env(GDAL_PAM_ENABLED="NO"):      # everything inside the TIFF, no .aux.xml beside it
        with MemoryFile(ext=".tif") as mem:
            with mem.open(**profile) as dst:
                dst.write(np.ascontiguousarray(file_rows(a, ROW_AXIS_NORTH_UP)), 1)
                dst.update_tags(FRAME="oskm", UNITS="mm", CELL_CENTER_00_MM=f"{x0!r} {ytop!r}",
                                ROWS="north-up: row 0 = largest OSKM Y, columns along +X")
                if description:
                    dst.set_band_description(1, description)
                if units:
                    dst.set_band_unit(1, units)
            data = mem.read()
    atomic_write_bytes(Path(path), data)


def write_grid_png(path: Path, img: np.ndarray) -> None:
    """An 8-bit image on a DEM grid (memory order, row 0 the smallest Y) as a north-up PNG, written
    checked (:func:`write_png`). Its world file is :func:`write_world_file`."""
    import numpy as np

    write_png(path, np.ascontiguousarray(file_rows(np.asarray(img), ROW_AXIS_NORTH_UP)))


def write_world_file(path: Path, origin_mm: tuple[float, float], cell_mm: float, rows: int) -> None:
    """An ESRI world file (``.pgw`` beside a ``.png``) for a north-up image on a DEM grid.

    Parameters
    ----------
    path : Path
        The world file (``dem/ortho.pgw`` for ``dem/ortho.png``).
    origin_mm : (float, float)
        OSKM X, Y of the centre of the smallest-Y cell (memory order), mm.
    cell_mm : float
        Pixel size, mm.
    rows : int
        Number of rows: the image is north-up (:func:`write_grid_png`), so the first pixel is
        the largest-Y cell and the y pixel size is negative.

    The six lines are the x pixel size, two rotation terms (0), the y pixel size and the
    X, Y of the centre of the first pixel. A world file holds no CRS: the frame is OSKM, mm.
    """
    x0, ytop = file_origin(origin_mm, cell_mm, rows)
    lines = [cell_mm, 0.0, 0.0, -cell_mm, x0, ytop]
    atomic_write_text(path, "".join(f"{float(v)!r}\n" for v in lines))
