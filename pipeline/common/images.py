"""Reading session images (8/16-bit grayscale or RGB PNG/TIFF) and checking their quality."""

from __future__ import annotations

import zlib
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


def decode_image(path: Path, rel: str | None = None) -> np.ndarray:
    """Decode an image file into a 2-D array of its native dtype (RGB converted to gray).

    Raises
    ------
    InputFileError
        Missing, truncated or corrupt file, or an unsupported layout.
    """
    rel = rel or str(path)
    if not path.is_file():
        raise InputFileError(rel, "image is missing")
    try:
        data = path.read_bytes()
    except OSError as exc:
        raise InputFileError(rel, f"cannot read ({exc.__class__.__name__})") from None
    suffix = path.suffix.lower()
    if suffix == ".png" and not _png_is_complete(data):
        raise InputFileError(rel, "truncated or corrupt PNG")
    if suffix in (".tif", ".tiff"):
        import tifffile
        try:
            img = tifffile.imread(path)
        except Exception as exc:  # tifffile raises many types on corrupt input
            raise InputFileError(rel, f"truncated or corrupt TIFF ({exc.__class__.__name__})") from None
    else:
        img = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_UNCHANGED)
        if img is None:
            raise InputFileError(rel, "cannot decode image (corrupt or unsupported format)")
    if img.ndim == 3:
        if img.shape[2] == 4:
            img = img[:, :, :3]
        if suffix in (".tif", ".tiff"):
            img = img[:, :, ::-1]   # tifffile gives RGB; cv2 wants BGR
        img = cv2.cvtColor(np.ascontiguousarray(img), cv2.COLOR_BGR2GRAY)
    if img.ndim != 2 or img.dtype not in (np.uint8, np.uint16, np.float32):
        raise InputFileError(rel, f"unsupported image layout {img.shape} {img.dtype}")
    return img


def full_scale(img: np.ndarray) -> float:
    return 255.0 if img.dtype == np.uint8 else (65535.0 if img.dtype == np.uint16 else 1.0)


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
    """Saturated, blank or blurred image findings (not refusals), one line each with the figure."""
    fs = full_scale(img)
    g = img.astype(np.float32) / np.float32(fs)
    out = []
    sat = float(np.mean(img >= fs)) if img.dtype != np.float32 else float(np.mean(g >= 1.0))
    if sat > SATURATED_FRACTION:
        out.append(f"{rel}: saturated: {100 * sat:.1f} % of pixels at full scale")
    std = float(g.std())
    if std < BLANK_STD:
        out.append(f"{rel}: blank: intensity std {std:.4f} of full scale")
    else:
        small = cv2.resize(g, (max(64, g.shape[1] // 2), max(64, g.shape[0] // 2)), interpolation=cv2.INTER_AREA)
        lap = float(cv2.Laplacian(small, cv2.CV_32F).var())
        if lap < BLUR_LAPLACIAN:
            out.append(f"{rel}: blurred: variance of Laplacian {lap:.2e} (< {BLUR_LAPLACIAN:.0e})")
    return out


def check_image(root: Path, rel: str, size: tuple[int, int]) -> list[str]:
    """Check one session image: decodes whole, has the manifest's (width, height); return warnings."""
    img = decode_image(root / rel, rel)
    h, w = img.shape
    if (w, h) != tuple(size):
        raise InputFileError(rel, f"image is {w}x{h}, the manifest's cameras say {size[0]}x{size[1]}")
    return quality_warnings(img, rel)
