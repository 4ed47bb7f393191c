"""One board: the homography from its markers, seeds snapped to the dark blobs, the grid grown
outwards dot by dot and polished.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import cv2
import numpy as np

from pipeline.photogrammetry.geometry import Camera

from .aruco import MarkerHit
from .dots import _fit_from_edges, _symmetric, edge_points, local_homographies, measure_dots, ray_count, sample_rays
from .homography import apply_h, apply_h_batch, fit_homography, h_jacobian, h_jacobian_batch
from .models import BoardDetection, BoardModel, DetectorParams, DotSet, ImageDetection, extended_ring

# --------------------------------------------------------------------------- one board


@dataclass
class _Grow:
    """State of the region growing over one board's dots."""

    xy: dict[int, np.ndarray] = field(default_factory=dict)       # dot index → px
    sigma: dict[int, float] = field(default_factory=dict)
    edges: dict[int, np.ndarray] = field(default_factory=dict)
    ratio: dict[int, np.ndarray] = field(default_factory=dict)
    n: dict[int, int] = field(default_factory=dict)
    contrast: dict[int, float] = field(default_factory=dict)
    tried: set[int] = field(default_factory=set)
    reasons: dict[int, str] = field(default_factory=dict)

    def keep(self, ds: DotSet, idx: np.ndarray, ok: np.ndarray, reasons: list[str]) -> list[int]:
        new = []
        for n, k in enumerate(idx):
            k = int(k)
            if ok[n]:
                self.xy[k] = ds.xy[n]
                self.sigma[k] = float(ds.sigma[n])
                self.edges[k] = ds.edges[n]
                self.ratio[k] = ds.radius_ratio[n]
                self.n[k] = int(ds.n_rays[n])
                self.contrast[k] = float(ds.contrast[n])
                self.reasons.pop(k, None)
                new.append(k)
            else:
                self.reasons[k] = reasons[n]
                for d in (self.xy, self.sigma, self.edges, self.ratio, self.n, self.contrast):
                    d.pop(k, None)
        return new


def board_homography_from_markers(model: BoardModel, hits: list[MarkerHit], cam: Camera, p: DetectorParams
                                  ) -> tuple[np.ndarray | None, list[MarkerHit], list[tuple[MarkerHit, str]]]:
    """Homography board mm → normalized from the markers' corners; markers that disagree
    with one homography are dropped (worst first) with the reason.

    Returns (H or None, kept hits, [(rejected hit, reason)]).
    """
    kept = list(hits)
    rejected: list[tuple[MarkerHit, str]] = []
    while kept:
        src = np.concatenate([model.marker_corners[h.id] for h in kept])
        dst = cam.undistort_normalized(np.concatenate([h.corners for h in kept]))
        H = fit_homography(src, dst)
        if H is None:
            return None, [], rejected + [(h, "degenerate marker corners") for h in kept]
        if len(kept) == 1:
            return H, kept, rejected
        errs = []
        for h in kept:
            pred = cam.normalized_to_pixels(apply_h(H, model.marker_corners[h.id]))
            side_px = np.mean(np.linalg.norm(np.roll(h.corners, -1, 0) - h.corners, axis=1))
            errs.append(np.max(np.linalg.norm(pred - h.corners, axis=1)) / max(side_px, 1e-9))
        worst = int(np.argmax(errs))
        if errs[worst] <= p.marker_tol * max(2.0, np.sqrt(len(kept))):
            return H, kept, rejected
        h = kept.pop(worst)
        rejected.append((h, f"marker {h.id} disagrees with board {model.name}'s other markers "
                            f"(corner error {errs[worst]:.2f} of its side)"))
    return None, [], rejected


def dark_blob_centres(img: np.ndarray, centers_px: np.ndarray, window_px: np.ndarray, radius_px: float,
                      min_contrast: float = 0.25) -> np.ndarray:
    """Coarse centres of the dark dots near predicted positions (a locator, ~0.1 px; not the measurement).

    Around each prediction the smoothed image's darkest point within ``window_px`` is taken,
    and the centroid of the darkness below half-way between it and the local white inside
    a disk of 1.5 dot radii around it is returned.

    Parameters
    ----------
    img : (H, W) float image in [0, 1]
    centers_px : (N, 2) predicted dot centres, px
    window_px : (N,) search half-width around each prediction, px
    radius_px : expected dot radius, px
    min_contrast : a blob counts when white − dark exceeds this fraction of the white

    Returns
    -------
    (N, 2) centres, px; NaN where no dark blob stands out (or the window leaves the image).
    """
    h, w = img.shape
    out = np.full((len(centers_px), 2), np.nan)
    sig = max(0.8, 0.5 * radius_px)
    grids: dict[tuple[int, int], tuple[np.ndarray, np.ndarray]] = {}
    for n, ((x, y), win) in enumerate(zip(np.asarray(centers_px, float), np.asarray(window_px, float))):
        inner = int(np.ceil(win))
        half = inner + int(np.ceil(2 * radius_px)) + 1
        cx, cy = int(round(x)), int(round(y))
        x0, y0 = cx - half, cy - half
        if x0 < 0 or y0 < 0 or cx + half + 1 > w or cy + half + 1 > h:
            continue
        patch = np.ascontiguousarray(img[y0:cy + half + 1, x0:cx + half + 1], np.float32)
        sm = cv2.GaussianBlur(patch, (0, 0), sig)
        sub = sm[half - inner:half + inner + 1, half - inner:half + inner + 1]
        iy, ix = np.unravel_index(int(np.argmin(sub)), sub.shape)
        iy, ix = iy + half - inner, ix + half - inner
        dark, white = float(sm[iy, ix]), _percentile90(patch)
        if white - dark < min_contrast * white:
            continue
        if patch.shape not in grids:
            gy, gx = np.mgrid[0:patch.shape[0], 0:patch.shape[1]]
            grids[patch.shape] = (gy, gx)
        yy, xx = grids[patch.shape]
        disk = (xx - ix) ** 2 + (yy - iy) ** 2 <= (1.5 * radius_px + 1.5) ** 2
        wgt = np.where(disk, np.clip(0.5 * (dark + white) - patch, 0, None), 0.0)
        tot = float(wgt.sum())
        if tot > 0:
            out[n] = [x0 + float((wgt * xx).sum()) / tot, y0 + float((wgt * yy).sum()) / tot]
    return out


def _percentile90(a: np.ndarray) -> float:
    """``np.percentile(a, 90)`` (numpy's linear method, its interpolation formula) from one
    partial sort."""
    flat = a.ravel()
    n = flat.size
    virtual = (n - 1) * 0.9
    i0 = int(np.floor(virtual))
    i1 = min(i0 + 1, n - 1)
    part = np.partition(flat, [i0, i1])
    lo, hi = part[i0], part[i1]
    g = virtual - i0
    return float(hi - (hi - lo) * (1 - g)) if g >= 0.5 else float(lo + (hi - lo) * g)


def snap_homography(img: np.ndarray, cam: Camera, model: BoardModel, H: np.ndarray, idx: np.ndarray,
                    radius_px: float, window_pitch: float = 0.45, tol_pitch: float = 0.08) -> np.ndarray:
    """The marker homography refit to the dots found near its predictions (the seeds).

    A homography from one small marker (blurred, or a few px a cell) can predict the dots
    around it many px off, too far for the edge-based measurement. The dark blobs within
    ``window_pitch`` of the predictions, fitted by RANSAC (a blob can be a neighbouring dot),
    then searched again from the refit within a quarter of that, pin it down to ~0.1 px.
    Falls back to ``H`` unless at least 6 seeds agree with one homography to ``tol_pitch``.

    Parameters
    ----------
    img : (H, W) float image in [0, 1]
    cam : the camera (pixels ↔ normalized coordinates)
    model : the board
    H : (3, 3) board (u, v mm) → normalized image homography from the markers
    idx : (N,) indices of the seed dots
    radius_px : expected dot radius, px

    Returns
    -------
    (3, 3) homography, board mm → normalized image coordinates.
    """
    idx = np.asarray(idx, int)
    if len(idx) < 6:
        return H
    pitch = _pitch_px(np.repeat(H[None], len(idx), axis=0), model, idx, cam)
    tol_n = tol_pitch * float(np.median(pitch)) / cam.fx
    Hn = H
    for window in (window_pitch, 0.25 * window_pitch):
        xy = dark_blob_centres(img, cam.normalized_to_pixels(apply_h(Hn, model.uv[idx])), window * pitch, radius_px)
        ok = np.isfinite(xy[:, 0])
        if ok.sum() < 6:
            return H
        src, dst = model.uv[idx[ok]], cam.undistort_normalized(xy[ok])
        Hr, inl = cv2.findHomography(src, dst, cv2.RANSAC, tol_n, maxIters=500, confidence=0.999)
        if Hr is None or inl is None or int(inl.sum()) < 6 or not np.all(np.isfinite(Hr)):
            return H
        Hl = fit_homography(src[inl.ravel() > 0], dst[inl.ravel() > 0])
        if Hl is None:
            return H
        Hn = Hl
    return Hn


def detect_board(img: np.ndarray, cam: Camera, model: BoardModel, hits: list[MarkerHit], p: DetectorParams,
                 image: str, det: ImageDetection, quick: bool = False,
                 start: BoardDetection | None = None) -> BoardDetection:
    """Find and refine every dot of one board, starting from its markers (region growing).

    ``quick`` skips the re-sampling passes and the beyond-the-grid identity check (for a
    first pass whose dots only serve to refit the camera). ``start``, the same board
    accepted in an earlier pass of this image (another camera model), starts from its dots
    instead (see :func:`grow_board`)."""
    H, kept, rej = board_homography_from_markers(model, hits, cam, p)
    for h, why in rej:
        det.reject("marker", why, id=h.id, board=model.name)
    bd = BoardDetection(model.name, [h.id for h in kept], {h.id: h.corners for h in kept}, H, None, False)
    if H is None:
        bd.reason = "no consistent marker"
        return bd
    mk_uv = np.array([model.marker_corners[h.id].mean(0) for h in kept])
    # seeds: the dots around each marker (within 1.6 pitch of a marker centre)
    dist_mk = np.min(np.linalg.norm(model.uv[:, None, :] - mk_uv[None], axis=-1), axis=1)
    frontier = [int(k) for k in np.flatnonzero(dist_mk <= 1.6 * model.pitch_mm)]
    return grow_board(img, cam, model, H, kept, mk_uv, frontier, p, det, bd, quick, start)


def _started(model: BoardModel, start: BoardDetection | None) -> bool:
    return (start is not None and start.accepted and start.dots is not None and len(start.dots.ij) >= 4
            and start.median_contrast is not None)


def _start_state(model: BoardModel, start: BoardDetection) -> tuple[_Grow, list[int]]:
    """The growing's state from an earlier pass's dots (``start``): those dots accepted (they
    are measured again by the polish), and the frontier their grid neighbours it did not
    accept (measured again here, and grown from when accepted)."""
    assert start.dots is not None
    index = {(int(i), int(j)): k for k, (i, j) in enumerate(model.ij)}
    ds = start.dots
    g = _Grow()
    ks = np.array([index[(int(i), int(j))] for i, j in ds.ij], int)
    g.keep(ds, ks, np.ones(len(ks), bool), [""] * len(ks))
    g.tried |= set(ks.tolist())
    near = _grid_neighbours(model, ks)
    near[ks] = False
    return g, [int(q) for q in np.flatnonzero(near)]


def _grid_neighbours(model: BoardModel, ks: np.ndarray | list[int]) -> np.ndarray:
    """(N,) bool: the dots one grid step (Chebyshev) from any of the dots ``ks``, all at once."""
    ks = np.asarray(ks, int)
    if len(ks) == 0:
        return np.zeros(len(model.ij), bool)
    d = np.max(np.abs(model.ij[None, :, :] - model.ij[ks][:, None, :]), axis=2)      # (len(ks), N)
    return np.any(d == 1, axis=0)


def grow_board(img: np.ndarray, cam: Camera, model: BoardModel, H: np.ndarray, kept: list[MarkerHit],
               at_uv: np.ndarray, frontier: list[int], p: DetectorParams, det: ImageDetection,
               bd: BoardDetection, quick: bool = False, start: BoardDetection | None = None) -> BoardDetection:
    """Measure a board's dots by region growing from seed dots predicted by ``H``, and check them.

    With ``start`` (this board accepted by an earlier pass of the same image, with another
    camera model), the growing starts from its dots (:func:`_start_state`): they are
    re-measured by the polish with this camera, the dots next to them it did not accept are
    tried again, and the seeds are not snapped to the image again. Every check below runs as
    without it.

    Parameters
    ----------
    img, cam, model, p, det, quick : as :func:`detect_board`
    H : (3, 3) board mm → normalized image homography predicting the seeds
    kept : the board's markers behind ``H`` (empty when ``H`` comes through the test object);
        each must agree with the dots found
    at_uv : (n, 2) board points (mm) where the dot size in px is taken (markers or seeds)
    frontier : indices of the seed dots
    bd : the board's detection record, filled in and returned
    """
    # predicted dot radius in px there gives the ray count for this board
    Jm = h_jacobian(H, at_uv) * np.array([cam.fx, cam.fy])[None, :, None]
    r_px0 = model.radius_mm * float(np.sqrt(np.abs(np.linalg.det(Jm))).mean())
    if r_px0 < p.min_radius_px:
        bd.reason = f"dots too small in the image ({r_px0:.1f} px radius)"
        return bd
    K = ray_count(r_px0, p)
    med_contrast: float | None = None
    started = start is not None and _started(model, start)
    if start is not None and started:
        g, around = _start_state(model, start)
        frontier = sorted((set(frontier) | set(around)) - g.tried)
        med_contrast = start.median_contrast
        f_idx = np.array(sorted(g.xy), int)
        Hs0 = fit_homography(model.uv[f_idx], cam.undistort_normalized(np.array([g.xy[k] for k in f_idx])))
        H = Hs0 if Hs0 is not None else H
    else:
        g = _Grow()
        H = snap_homography(img, cam, model, H, np.array(frontier, int), r_px0)
    pred_all = cam.normalized_to_pixels(apply_h(H, model.uv))
    bd.median_contrast = med_contrast
    Hg = H
    while frontier:
        idx = np.array(sorted(set(frontier) - g.tried), int)
        if len(idx) == 0:
            break
        g.tried |= set(idx.tolist())
        if g.xy:
            f_idx = np.array(sorted(g.xy), int)
            f_xn = cam.undistort_normalized(np.array([g.xy[k] for k in f_idx]))
            if len(f_idx) >= 4:
                Hf = fit_homography(model.uv[f_idx], f_xn)
                Hg = Hf if Hf is not None else Hg
            Hs = local_homographies(model, idx, model.ij[f_idx], model.uv[f_idx], f_xn, Hg)
        else:
            Hs = np.repeat(H[None], len(idx), axis=0)
        pred_px = cam.normalized_to_pixels(apply_h_batch(Hs, model.uv[idx][:, None, :])[:, 0])
        ds, ok, reasons = measure_dots(img, cam, model, idx, Hs, model.uv[idx], K, p, med_contrast)
        shift = np.linalg.norm(ds.xy - pred_px, axis=1)
        pitch_px = _pitch_px(Hs, model, idx, cam)
        for n in range(len(idx)):
            if ok[n] and not shift[n] <= p.max_shift_pitch * pitch_px[n]:
                ok[n] = False
                reasons[n] = (f"refined centre {shift[n]:.2f} px from its prediction "
                              f"(> {p.max_shift_pitch:g} pitch = {p.max_shift_pitch * pitch_px[n]:.1f} px)")
        new = g.keep(ds, idx, ok, reasons)
        if med_contrast is None and new:
            med_contrast = float(np.median([g.contrast[k] for k in new]))
            bd.median_contrast = med_contrast
        # next ring: grid neighbours of the newly accepted dots
        frontier = [int(q) for q in np.flatnonzero(_grid_neighbours(model, new)) if int(q) not in g.tried]
    # visible-but-untried dots (not reached by the growing) count as not found
    h_img, w_img = int(img.shape[0]), int(img.shape[1])
    inside = ((pred_all[:, 0] >= 0) & (pred_all[:, 0] < w_img) & (pred_all[:, 1] >= 0) & (pred_all[:, 1] < h_img))
    for q in np.flatnonzero(inside):
        if int(q) not in g.tried:
            g.reasons[int(q)] = "not reached from the board's markers (its neighbours were not found)"
    # re-sampling passes: two from scratch; one from an earlier pass's dots; none in a quick
    # first look (its dots only refit the camera: unpolished they move the prefit camera by
    # 0.02 px and the final dots by 0.0016 px RMS on bench_small, for a third of its CPU)
    if len(g.xy) >= 4:
        _polish(img, cam, model, g, K, p, med_contrast, passes=0 if quick else 1 if started else 2)
    n_ok = len(g.xy)
    n_pred = max(int(inside.sum()), 1)
    for k, why in sorted(g.reasons.items()):
        if why:
            det.reject("dot", why, board=model.name, i=int(model.ij[k, 0]), j=int(model.ij[k, 1]))
    bd.dots = _dotset(model, g)
    phantom = _dots_beyond_grid(img, cam, model, g, K, p, med_contrast) if n_ok >= 6 and not quick else []
    if len(phantom) >= 3:
        bd.reason = (f"dots found where board {model.name} has none (e.g. at i={phantom[0][0]}, j={phantom[0][1]} "
                     f"beyond its {model.count[0]}x{model.count[1]} grid): the identity is shifted "
                     f"(wrong test object or manifest)")
        return bd
    if n_ok < p.min_dots or n_ok < p.min_found_fraction * n_pred:
        via = f"markers {', '.join(str(h.id) for h in kept)}" if kept else "predicted through the test object"
        bd.reason = f"only {n_ok} of {n_pred} predicted dots agree with the board model ({via})"
        return bd
    # the markers must agree with the board homography the dots define
    f_idx = np.array(sorted(g.xy), int)
    Hd = fit_homography(model.uv[f_idx], cam.undistort_normalized(np.array([g.xy[k] for k in f_idx])))
    bd.H = Hd if Hd is not None else H
    for h in kept:
        near = int(np.argmin(np.linalg.norm(model.uv - model.marker_corners[h.id].mean(0), axis=1)))
        Hl = local_homographies(model, np.array([near]),
                                model.ij[f_idx], model.uv[f_idx],
                                cam.undistort_normalized(np.array([g.xy[k] for k in f_idx])),
                                bd.H, reach=2)[0]
        pred = cam.normalized_to_pixels(apply_h(Hl, model.marker_corners[h.id]))
        side_px = np.mean(np.linalg.norm(np.roll(h.corners, -1, 0) - h.corners, axis=1))
        err = float(np.max(np.linalg.norm(pred - h.corners, axis=1)))
        if err > p.marker_tol * side_px:
            bd.reason = (f"marker {h.id} disagrees with the dots of board {model.name} by {err:.1f} px "
                         f"(wrong identity or wrong test object)")
            return bd
    bd.accepted = True
    return bd


def _dots_beyond_grid(img: np.ndarray, cam: Camera, model: BoardModel, g: _Grow, K: int, p: DetectorParams,
                      med_contrast: float | None) -> list[tuple[int, int]]:
    """Lattice positions just outside the board's grid where a dot of the board's size is
    nevertheless found (a sign that the markers' identity or the manifest is off by a pitch)."""
    ext, ring = extended_ring(model)
    f_idx = np.array(sorted(g.xy), int)
    f_xn = cam.undistort_normalized(np.array([g.xy[k] for k in f_idx]))
    Hg = fit_homography(model.uv[f_idx], f_xn)
    if Hg is None:
        return []
    Hs = local_homographies(ext, ring, model.ij[f_idx], model.uv[f_idx], f_xn, Hg)
    pred = cam.normalized_to_pixels(apply_h_batch(Hs, ext.uv[ring][:, None, :])[:, 0])
    h, w = img.shape
    inside = (pred[:, 0] > 0) & (pred[:, 0] < w - 1) & (pred[:, 1] > 0) & (pred[:, 1] < h - 1)
    ring, Hs, pred = ring[inside], Hs[inside], pred[inside]
    if len(ring) == 0:
        return []
    ds, ok, _ = measure_dots(img, cam, ext, ring, Hs, ext.uv[ring], K, p, med_contrast)
    shift = np.linalg.norm(ds.xy - pred, axis=1)
    ok &= shift <= p.max_shift_pitch * _pitch_px(Hs, ext, ring, cam)
    return [(int(ext.ij[k, 0]), int(ext.ij[k, 1])) for k in ring[ok]]


def _pitch_px(Hs: np.ndarray, model: BoardModel, idx: np.ndarray, cam: Camera) -> np.ndarray:
    J = h_jacobian_batch(Hs, model.uv[np.asarray(idx, int)]) if len(idx) else np.zeros((0, 2, 2))
    J = J * np.array([cam.fx, cam.fy])[None, :, None]
    return model.pitch_mm * np.sqrt(np.abs(np.linalg.det(J)))


def _dotset(model: BoardModel, g: _Grow) -> DotSet:
    ks = sorted(g.xy)
    if not ks:
        return DotSet(np.zeros((0, 2), int), np.zeros((0, 2)), np.zeros(0), np.zeros((0, 0, 2)), np.zeros((0, 2)),
                      np.zeros(0, int), np.zeros(0))
    K = next(iter(g.edges.values())).shape[0]
    return DotSet(model.ij[ks].reshape(-1, 2), np.array([g.xy[k] for k in ks]).reshape(-1, 2),
                  np.array([g.sigma[k] for k in ks]), np.array([g.edges[k] for k in ks]).reshape(-1, K, 2),
                  np.array([g.ratio[k] for k in ks]).reshape(-1, 2), np.array([g.n[k] for k in ks], int),
                  np.array([g.contrast[k] for k in ks]))


def _polish(img: np.ndarray, cam: Camera, model: BoardModel, g: _Grow, K: int, p: DetectorParams,
            med_contrast: float | None, passes: int = 2) -> None:
    """Re-sample every accepted dot around its refined centre with homographies fitted to
    all refined neighbours, then drop dots that disagree with their neighbours
    (leave-one-out prediction)."""
    for _ in range(passes):
        idx = np.array(sorted(g.xy), int)
        xn = cam.undistort_normalized(np.array([g.xy[k] for k in idx]))
        Hg = fit_homography(model.uv[idx], xn)
        if Hg is None:
            return
        Hs = local_homographies(model, idx, model.ij[idx], model.uv[idx], xn, Hg)
        # start the rays at the current centre (board plane, through the local homography)
        c_uv = apply_h_batch(np.linalg.inv(Hs), xn[:, None, :])[:, 0]
        ds, ok, reasons = _measure_at(img, cam, model, idx, Hs, c_uv, K, p, med_contrast)
        g.keep(ds, idx, ok, reasons)
        if len(g.xy) < 4:
            return
    idx = np.array(sorted(g.xy), int)
    xy = np.array([g.xy[k] for k in idx])
    xn = cam.undistort_normalized(xy)
    Hg = fit_homography(model.uv[idx], xn)
    if Hg is None:
        return
    Hl = local_homographies(model, idx, model.ij[idx], model.uv[idx], xn, Hg, exclude_self=True)
    pred = cam.normalized_to_pixels(apply_h_batch(Hl, model.uv[idx][:, None, :])[:, 0])
    err = np.linalg.norm(pred - xy, axis=1)
    tol = p.loo_tol_pitch * _pitch_px(Hl, model, idx, cam)
    for n, k in enumerate(idx):
        if err[n] > tol[n]:
            g.keep(_dotset_one(g, int(k)), np.array([k]), np.array([False]),
                   [f"{err[n]:.2f} px off the position its neighbours predict "
                    f"(> {p.loo_tol_pitch:g} pitch = {tol[n]:.2f} px): wrong dot or a blob"])


def _dotset_one(g: _Grow, k: int) -> DotSet:
    return DotSet(np.zeros((1, 2), int), g.xy[k][None], np.array([g.sigma[k]]), g.edges[k][None],
                  g.ratio[k][None], np.array([g.n[k]]), np.array([g.contrast[k]]))


def _measure_at(img: np.ndarray, cam: Camera, model: BoardModel, idx: np.ndarray, Hs: np.ndarray,
                c_uv: np.ndarray, K: int, p: DetectorParams, med_contrast: float | None
                ) -> tuple[DotSet, np.ndarray, list[str]]:
    """Like :func:`measure_dots` with rays from ``c_uv``; the conic is centred on the design dot."""
    rs = sample_rays(img, cam, model, c_uv, Hs, K, p)
    xy_e, _, contrast, asym = edge_points(rs, level_tol=p.level_tol)
    med = np.nanmedian(contrast) if med_contrast is None else med_contrast
    good = np.isfinite(contrast) & (contrast >= p.ray_contrast_min * med) & _symmetric(asym, p)
    xy_e = np.where(good[..., None], xy_e, np.nan)
    return _fit_from_edges(cam, model, idx, Hs, xy_e, p, np.where(good, contrast, np.nan), rs.valid)


