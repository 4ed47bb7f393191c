"""NaN-ignoring median and percentile along the last axis of a 2-D array, in one sort.

``np.nanmedian`` / ``np.nanpercentile`` along an axis go through masked arrays or one Python
call per row; the detector takes them over (dots × rays) arrays hundreds of times per image.
These give the same values (numpy's ``linear`` method, its interpolation formula) in a few
vectorized calls.
"""

from __future__ import annotations

import numpy as np


def _sorted_counts(a: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    a = np.asarray(a, float)
    return np.sort(a, axis=-1), np.sum(~np.isnan(a), axis=-1)   # NaN sort last


def nanmedian_rows(a: np.ndarray, keepdims: bool = False) -> np.ndarray:
    """Median of each row's non-NaN values, as ``np.nanmedian(a, axis=-1)``.

    Parameters
    ----------
    a : (D, K) array
    keepdims : keep the reduced axis (shape (D, 1))

    Returns
    -------
    (D,) or (D, 1) array; NaN for a row with no finite value.
    """
    s, n = _sorted_counts(a)
    h = n // 2
    lo = np.where(n % 2 == 1, h, h - 1)
    idx = np.clip(np.stack([lo, h], -1), 0, max(s.shape[-1] - 1, 0))
    if s.shape[-1] == 0:
        out = np.full(s.shape[:-1], np.nan)
    else:
        pair = np.take_along_axis(s, idx, axis=-1)
        out = (pair[..., 0] + pair[..., 1]) / 2.0
        out = np.where(n > 0, out, np.nan)
    return out[..., None] if keepdims else out


def nanpercentile_rows(a: np.ndarray, q: float, keepdims: bool = False) -> np.ndarray:
    """Percentile ``q`` (0–100) of each row's non-NaN values, as
    ``np.nanpercentile(a, q, axis=-1)`` (linear interpolation between order statistics).

    Parameters
    ----------
    a : (D, K) array
    q : float, percent
    keepdims : keep the reduced axis (shape (D, 1))

    Returns
    -------
    (D,) or (D, 1) array; NaN for a row with no finite value.
    """
    s, n = _sorted_counts(a)
    if s.shape[-1] == 0:
        out = np.full(s.shape[:-1], np.nan)
        return out[..., None] if keepdims else out
    qf = np.float64(q) / 100.0
    virtual = (n - 1) * qf                                           # numpy's 'linear' virtual index
    prev = np.floor(virtual)
    nxt = prev + 1
    last = np.maximum(n - 1, 0)
    gamma = virtual - prev
    i0 = np.clip(prev, 0, last).astype(int)
    i1 = np.clip(nxt, 0, last).astype(int)
    a0 = np.take_along_axis(s, i0[..., None], axis=-1)[..., 0]
    a1 = np.take_along_axis(s, i1[..., None], axis=-1)[..., 0]
    diff = a1 - a0
    out = np.where(gamma >= 0.5, a1 - diff * (1 - gamma), a0 + diff * gamma)   # numpy's _lerp
    out = np.where(n > 0, out, np.nan)
    return out[..., None] if keepdims else out
