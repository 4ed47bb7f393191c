"""Reading session images (8/16-bit grayscale or RGB PNG/TIFF) and checking their quality."""

from __future__ import annotations

import hashlib
import threading
import zlib
from collections.abc import Callable
from dataclasses import dataclass
from functools import lru_cache
from pathlib import Path

import cv2
import numpy as np

from pipeline.common.errors import InputFileError

SATURATED_FRACTION = 0.02     # warn when more than 2 % of pixels are at full scale
BLANK_STD = 0.01              # warn when the image's std is below 1 % of full scale
BLUR_LAPLACIAN = 2e-5         # warn when the variance of the Laplacian (of [0,1] image) is below this


def _png_is_complete(data: bytes) -> bool:
    """True when the PNG byte stream has every chunk whole and ends with IEND (CRCs checked)."""
    if not data.startswith(b"\x89PNG\r\n\x1a\n"):
        return False
    pos = 8
    while pos + 12 <= len(data):
        length = int.from_bytes(data[pos:pos + 4], "big")
        ctype = data[pos + 4:pos + 8]
        end = pos + 12 + length
        if end > len(data):
            return False
        if zlib.crc32(data[pos + 4:pos + 8 + length]) != int.from_bytes(data[pos + 8 + length:end], "big"):
            return False
        if ctype == b"IEND":
            return True
        pos = end
    return False


MAX_PIXELS = 8192 * 8192       # refuse (before decoding) images whose header declares more pixels
MAX_SIDE = 65535               # and sides longer than this

_SIGNATURES = ((b"\x89PNG\r\n\x1a\n", "PNG"), (b"II*\x00", "TIFF"), (b"MM\x00*", "TIFF"),
               (b"II+\x00", "BigTIFF"), (b"MM\x00+", "BigTIFF"), (b"\xff\xd8\xff", "JPEG"),
               (b"GIF87a", "GIF"), (b"GIF89a", "GIF"), (b"BM", "BMP"), (b"RIFF", "RIFF/WebP"),
               (b"\x00\x00\x00\x0cjP  ", "JPEG 2000"), (b"%PDF", "PDF"), (b"PK\x03\x04", "ZIP"))
_PNG_COLOURS = {0: ("gray", 1), 2: ("RGB", 3), 3: ("palette", 1), 4: ("gray+alpha", 2), 6: ("RGBA", 4)}


@dataclass(frozen=True)
class ImageHeader:
    """What an image file's header declares (read without decoding the pixels)."""

    format: str          # "PNG" | "TIFF"
    width: int
    height: int
    bit_depth: int       # bits per sample
    channels: int


def sniff_format(data: bytes) -> str | None:
    """The file format its first bytes announce (None: unknown)."""
    for magic, name in _SIGNATURES:
        if data.startswith(magic):
            return name
    return None


def _png_header(data: bytes, rel: str) -> ImageHeader:
    if len(data) < 33 or data[12:16] != b"IHDR" or int.from_bytes(data[8:12], "big") != 13:
        raise InputFileError(rel, "truncated or corrupt PNG (no IHDR header)")
    w, h = int.from_bytes(data[16:20], "big"), int.from_bytes(data[20:24], "big")
    depth, colour = data[24], data[25]
    if colour not in _PNG_COLOURS:
        raise InputFileError(rel, f"corrupt PNG header (colour type {colour})")
    name, channels = _PNG_COLOURS[colour]
    if depth not in (8, 16) or (colour == 3 and depth != 8):
        raise InputFileError(rel, f"unsupported PNG bit depth {depth} ({name}): 8- or 16-bit images are read")
    return ImageHeader("PNG", w, h, depth, channels)


def _tiff_header(path: Path, rel: str) -> ImageHeader:
    import tifffile
    try:
        with tifffile.TiffFile(path) as tf:
            page = tf.pages.first
            shape, dtype = tuple(page.shape), page.dtype
            spp = int(page.samplesperpixel)
    except Exception as exc:  # tifffile raises many types on corrupt input
        raise InputFileError(rel, f"truncated or corrupt TIFF ({exc.__class__.__name__})") from None
    if dtype is None or np.dtype(dtype) not in (np.uint8, np.uint16, np.float32):
        raise InputFileError(rel, f"unsupported TIFF sample type {dtype}: 8- or 16-bit images are read")
    if spp == 1 and len(shape) == 2:
        h, w = shape
    elif len(shape) == 3 and spp in (3, 4) and shape[2] == spp:
        h, w = shape[:2]
    else:
        raise InputFileError(rel, f"unsupported TIFF layout {list(shape)} ({spp} samples per pixel)")
    return ImageHeader("TIFF", int(w), int(h), np.dtype(dtype).itemsize * 8, spp)


def read_header(path: Path, data: bytes, rel: str) -> ImageHeader:
    """The header of a session image, checked: its format matches its name, its size is
    within :data:`MAX_PIXELS` and not zero, its sample depth is one the pipeline reads.

    Parameters
    ----------
    path : Path
        The file (TIFFs are parsed from it).
    data : bytes
        The file's content.
    rel : str
        The name used in errors.

    Raises
    ------
    InputFileError
        Empty file, another format under this name, a corrupt header, zero or too many
        pixels, an unsupported depth or layout.
    """
    if not data:
        raise InputFileError(rel, "empty file (0 bytes)")
    suffix = path.suffix.lower()
    want = "TIFF" if suffix in (".tif", ".tiff") else "PNG" if suffix == ".png" else None
    if want is None:
        raise InputFileError(rel, f"unsupported image file type {suffix!r} (PNG or TIFF)")
    got = sniff_format(data)
    if got != want:
        what = f"{got} data" if got else "not an image format the pipeline knows"
        raise InputFileError(rel, f"not a {want} file ({what} under a {suffix} name)")
    hdr = _png_header(data, rel) if want == "PNG" else _tiff_header(path, rel)
    if hdr.width == 0 or hdr.height == 0:
        raise InputFileError(rel, f"image header declares zero size ({hdr.width}x{hdr.height})")
    if hdr.width > MAX_SIDE or hdr.height > MAX_SIDE or hdr.width * hdr.height > MAX_PIXELS:
        raise InputFileError(rel, f"image header declares {hdr.width}x{hdr.height} pixels, more than the "
                                  f"limit of {MAX_PIXELS} ({int(MAX_PIXELS ** 0.5)}²): not decoded")
    return hdr


_KEPT: dict[tuple[str, int, int], np.ndarray] = {}
_KEPT_LOCK = threading.Lock()


def _kept_key(path: Path) -> tuple[str, int, int] | None:
    try:
        st = path.stat()
    except OSError:
        return None
    return str(path.resolve()), st.st_mtime_ns, st.st_size


def keep_decoded(path: Path, img: np.ndarray) -> None:
    """Keep the pixels :func:`decode_image` made of ``path`` (this file version: resolved path,
    mtime, size), so that a later :func:`decode_image` of it in this process copies them rather
    than decoding again. The engine keeps the images it checks before a run (each is then
    decoded once: at 2048² a PNG decodes in about 54 ms of CPU, a copy takes about 1 ms) and
    :func:`forget_decoded` drops them when the run ends."""
    key = _kept_key(path)
    if key is not None:
        with _KEPT_LOCK:
            _KEPT[key] = img


def kept_decoded(path: Path) -> np.ndarray | None:
    """A copy of the pixels kept for this version of ``path`` (:func:`keep_decoded`), or None."""
    key = _kept_key(path)
    with _KEPT_LOCK:
        img = _KEPT.get(key) if key is not None else None
    return None if img is None else img.copy()


def forget_decoded(still_needed: Callable[[Path], bool] | None = None) -> None:
    """Drop the kept images (:func:`keep_decoded`): every one, or those whose (resolved) path
    ``still_needed`` does not keep."""
    with _KEPT_LOCK:
        for key in [k for k in _KEPT if still_needed is None or not still_needed(Path(k[0]))]:
            del _KEPT[key]


def _check_size(rel: str, width: int, height: int, size: tuple[int, int] | None) -> None:
    """Refuse an image whose (width, height) is not the manifest's ``size`` (when given)."""
    if size is not None and (width, height) != tuple(size):
        raise InputFileError(rel, f"image is {width}x{height}, the manifest's cameras say {size[0]}x{size[1]}")


def decode_image(path: Path, rel: str | None = None, size: tuple[int, int] | None = None) -> np.ndarray:
    """Decode an image file into a 2-D array of its native dtype (RGB converted to gray).

    A version of the file this process decoded and kept (:func:`keep_decoded`) is copied, not
    decoded again.

    Raises
    ------
    InputFileError
        Missing, truncated or corrupt file, or an unsupported layout.
    """
    rel = rel or str(path)
    if not path.is_file():
        raise InputFileError(rel, "a folder, not an image file" if path.is_dir() else "image is missing")
    hit = kept_decoded(path)
    if hit is not None:
        _check_size(rel, hit.shape[1], hit.shape[0], size)
        return hit
    try:
        data = path.read_bytes()
    except OSError as exc:
        raise InputFileError(rel, f"cannot read ({exc.__class__.__name__})") from None
    suffix = path.suffix.lower()
    hdr = read_header(path, data, rel)          # before any decoding: format, size, depth
    _check_size(rel, hdr.width, hdr.height, size)
    if suffix == ".png" and not _png_is_complete(data):
        raise InputFileError(rel, "truncated or corrupt PNG")
    if suffix in (".tif", ".tiff"):
        import tifffile
        try:
            img = tifffile.imread(path, key=0)
        except Exception as exc:  # tifffile raises many types on corrupt input
            raise InputFileError(rel, f"truncated or corrupt TIFF ({exc.__class__.__name__})") from None
    else:
        decoded = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_UNCHANGED)
        if decoded is None:
            raise InputFileError(rel, "cannot decode image (corrupt PNG data)")
        img = decoded
    if img.ndim == 3 and img.shape[2] in (3, 4):
        img = img[:, :, :3]
        if suffix in (".tif", ".tiff"):
            img = img[:, :, ::-1]   # tifffile gives RGB; cv2 wants BGR
        img = cv2.cvtColor(np.ascontiguousarray(img), cv2.COLOR_BGR2GRAY)
    elif img.ndim == 3 and img.shape[2] in (1, 2):
        img = np.ascontiguousarray(img[:, :, 0])        # gray (+ alpha)
    if img.ndim != 2 or img.dtype not in (np.uint8, np.uint16, np.float32):
        raise InputFileError(rel, f"unsupported image layout {img.shape} {img.dtype}")
    if img.shape != (hdr.height, hdr.width):
        raise InputFileError(rel, f"decoded {img.shape[1]}x{img.shape[0]} pixels, the header says "
                                  f"{hdr.width}x{hdr.height}")
    if img.dtype == np.float32 and not np.isfinite(img).all():
        raise InputFileError(rel, "float image with NaN or infinite pixels")
    return img


WHITE_LEVELS_16 = (1023.0, 4095.0, 16383.0, 65535.0)
"""The white levels a 16-bit file may hold: 10, 12, 14 or 16 significant bits (a 12-bit camera
writes 0 … 4095 into its 16-bit PNGs)."""


def full_scale(img: np.ndarray) -> float:
    """The value of white in ``img``: 255 for 8 bits, 1 for float; for 16 bits the smallest of
    :data:`WHITE_LEVELS_16` that holds the image's largest value (12 bits of data in a 16-bit
    file read as 1/16 of full scale: blank to the checks, no marker found; measured on bench_small
    so written: no usable registration pose). A 16-bit image darker than 1/4 of its range reads
    brighter by that factor, which nothing downstream depends on: every comparison of two images
    takes out their gain (the survey pair's tone curve, ZNCC, the LAZMA checks' gain fit)."""
    if img.dtype == np.uint8:
        return 255.0
    if img.dtype == np.uint16:
        top = float(img.max()) if img.size else 0.0
        return next(w for w in WHITE_LEVELS_16 if top <= w)
    return 1.0


@lru_cache(maxsize=8)
def _read_gray_cached(path: str, mtime_ns: int, size: int) -> np.ndarray:
    img = decode_image(Path(path))
    out = img.astype(np.float32) / np.float32(full_scale(img))
    out.setflags(write=False)
    return out


def read_gray(path: Path, rel: str | None = None) -> np.ndarray:
    """Image as float32 (H, W) in [0, 1] (read-only; small LRU cache)."""
    try:
        st = path.stat()
    except OSError:
        decode_image(path, rel)  # raises the proper error
        raise
    try:
        return _read_gray_cached(str(path), st.st_mtime_ns, st.st_size)
    except InputFileError as exc:
        raise InputFileError(rel or str(path), exc.what) from None


def to_uint8(img: np.ndarray) -> np.ndarray:
    """[0, 1] float image → uint8."""
    return np.clip(np.asarray(img) * 255.0 + 0.5, 0, 255).astype(np.uint8)


def quality_warnings(img: np.ndarray, rel: str) -> list[str]:
    """Saturated, blank or blurred image findings (not refusals), one line each with the figure.

    In OpenCV's calls on the native pixels (a 2048² image: 7.5–8.5 ms of CPU, was 21 ms through
    numpy temporaries: the mean of 30 calls, twice; the same findings on 1,440 images)."""
    fs = full_scale(img)
    out = []
    sat = cv2.countNonZero(cv2.compare(img, float(fs), cv2.CMP_GE)) / max(img.size, 1)
    if sat > SATURATED_FRACTION:
        out.append(f"{rel}: saturated: {100 * sat:.1f} % of pixels at full scale")
    std = float(cv2.meanStdDev(img)[1][0, 0]) / fs
    if std < BLANK_STD:
        out.append(f"{rel}: blank: intensity std {std:.4f} of full scale")
    else:
        g = img.astype(np.float32)
        small = cv2.resize(g, (max(64, g.shape[1] // 2), max(64, g.shape[0] // 2)), interpolation=cv2.INTER_AREA)
        small *= np.float32(1.0 / fs)
        lap = float(cv2.Laplacian(small, cv2.CV_32F).var())
        if lap < BLUR_LAPLACIAN:
            out.append(f"{rel}: blurred: variance of Laplacian {lap:.2e} (< {BLUR_LAPLACIAN:.0e})")
    return out


def check_image(root: Path, rel: str, size: tuple[int, int], keep: bool = False) -> list[str]:
    """Check one session image: decodes whole, has the manifest's (width, height); return warnings.
    ``keep``: keep its pixels for this process's later reads (:func:`keep_decoded`)."""
    img = decode_image(root / rel, rel, size)     # the header's size is checked before decoding
    if keep:
        keep_decoded(root / rel, img)
    return quality_warnings(img, rel)


def pixel_digest(img: np.ndarray) -> str:
    """sha256 of an image's decoded pixels (shape and dtype included): the same picture saved
    twice, or re-encoded losslessly, gives the same digest (the slot check
    :func:`pipeline.photogrammetry.slot_checks.distinct_images` compares them)."""
    a = np.ascontiguousarray(img)
    h = hashlib.sha256(f"{a.shape}{a.dtype.str}".encode())
    h.update(a.data)      # the buffer itself (tobytes() copied it first)
    return h.hexdigest()
