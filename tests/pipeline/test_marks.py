"""The dot and mark detector on small renders of its own (independent of the simulator):
sub-pixel accuracy, removal of the perspective bias, identities, building blocks."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from pipeline.photogrammetry.geometry import Camera
from pipeline.photogrammetry.marks import (
    DetectorParams,
    board_model,
    detect_image,
    diagonal_center,
    fit_conics,
    marker_corners_uv,
)
from pipeline.session.manifest import Board

TILT_DEG = 45.0


def _board_spec(markers=None, diameter=16.0):
    return Board.model_validate({
        "name": "tilted", "origin_mm": [0, 0, 0], "u_axis": [1, 0, 0], "v_axis": [0, 1, 0], "size_mm": [200, 200],
        "dots": {"pitch_mm": 50, "first_mm": [25, 25], "count": [4, 4], "diameter_mm": diameter},
        "aruco": {"dictionary": "DICT_4X4_50", "markers": markers or MARKERS}}, strict=False)


MARKERS = [{"id": 7, "center_mm": [100, 100], "size_mm": 30, "rotation_deg": 90},
           {"id": 8, "center_mm": [150, 50], "size_mm": 30, "rotation_deg": 0},
           {"id": 9, "center_mm": [50, 150], "size_mm": 30, "rotation_deg": 180}]


def _with(**change):
    """MARKERS with one marker's fields changed: _with(id9={"rotation_deg": 90})."""
    out = []
    for m in MARKERS:
        m = dict(m)
        m.update(change.get(f"id{m['id']}", {}))
        out.append(m)
    return out


def _albedo(u, v, spec, white=0.85, black=0.04):
    val = np.full(u.shape, white)
    fu, fv = spec.dots.first_mm
    p = spec.dots.pitch_mm
    i = np.clip(np.rint((u - fu) / p), 0, spec.dots.count[0] - 1)
    j = np.clip(np.rint((v - fv) / p), 0, spec.dots.count[1] - 1)
    val[(u - fu - i * p) ** 2 + (v - fv - j * p) ** 2 <= (spec.dots.diameter_mm / 2) ** 2] = black
    d = cv2.aruco.getPredefinedDictionary(cv2.aruco.DICT_4X4_50)
    for m in spec.aruco.markers:
        bits = cv2.aruco.generateImageMarker(d, m.id, d.markerSize + 2, borderBits=1) > 127
        a = np.radians(m.rotation_deg)
        du, dv = u - m.center_mm[0], v - m.center_mm[1]
        xm, ym = np.cos(a) * du + np.sin(a) * dv, -np.sin(a) * du + np.cos(a) * dv
        n = bits.shape[0]
        col = np.floor((xm / m.size_mm + 0.5) * n).astype(int)
        row = np.floor((0.5 - ym / m.size_mm) * n).astype(int)
        ins = (col >= 0) & (col < n) & (row >= 0) & (row < n)
        val[ins] = np.where(bits[row[ins], col[ins]], white, black)
    out = (u >= 0) & (u <= 200) & (v >= 0) & (v <= 200)
    return np.where(out, val, 0.3)


def render(cam: Camera, spec, depth_mm: float, ss: int = 3, psf: float = 0.6, seed: int = 0):
    """The board tilted by TILT_DEG about the camera x axis, its centre on the optical axis.

    Returns the image (float32 [0, 1]) and the true projections of the dot centres (M, 2)."""
    a = np.radians(TILT_DEG)
    U = np.array([1.0, 0, 0])
    V = np.array([0.0, -np.cos(a), np.sin(a)])
    O = np.array([0, 0, depth_mm]) - 100 * U - 100 * V
    N = np.cross(U, V)
    offs = (np.arange(ss) + 0.5) / ss - 0.5
    ys, xs = np.mgrid[0:cam.height, 0:cam.width].astype(float)
    acc = np.zeros(xs.shape)
    for oy in offs:
        for ox in offs:
            xn = cam.undistort_normalized(np.stack([xs + ox, ys + oy], -1))
            d = np.concatenate([xn, np.ones(xn.shape[:-1] + (1,))], -1)
            lam = (O @ N) / (d @ N)
            P = d * lam[..., None] - O
            acc += _albedo(P @ U, P @ V, spec)
    img = cv2.GaussianBlur(acc / ss ** 2, (0, 0), psf)
    rng = np.random.default_rng(seed)
    img = rng.poisson(img * 12000) / 12000
    img = np.round(np.clip(img, 0, 1) * 255) / 255
    uv = board_model(spec).uv
    X = O + uv[:, :1] * U + uv[:, 1:] * V
    return img.astype(np.float32), cam.project_cam(X)


@pytest.fixture(scope="module")
def tilted():
    """A 600² render: 16 mm dots ≈ 30 px across at 45° tilt, no lens distortion."""
    cam = Camera(600, 600, 1450.0, 1450.0, 299.5, 299.5)
    spec = _board_spec()
    img, truth = render(cam, spec, depth_mm=1450 * 16 / 30)
    det = detect_image(img, "tilted.png", cam, [board_model(spec)], [], DetectorParams())
    return cam, spec, img, truth, det


def test_dots_subpixel_and_bias_free(tilted):
    """All 16 dots found; the centres are the projected circle centres to ≲ 0.02 px, while the
    centre of an ellipse fitted to the same edge points carries the perspective bias."""
    cam, spec, img, truth, det = tilted
    bd = det.boards["tilted"]
    assert bd.accepted and len(bd.dots.ij) == 16
    model = board_model(spec)
    idx = [int(np.flatnonzero((model.ij == ij).all(1))[0]) for ij in bd.dots.ij]
    err = np.linalg.norm(bd.dots.xy - truth[idx], axis=1)
    assert np.median(err) < 0.02 and err.max() < 0.05, err
    naive = []
    for e, t in zip(bd.dots.edges, truth[idx]):
        pts = e[np.all(np.isfinite(e), 1)].astype(np.float32)
        (cx, cy), _, _ = cv2.fitEllipse(pts)
        naive.append(np.hypot(cx - t[0], cy - t[1]))
    assert np.median(naive) > 0.03                      # the bias the correction removes
    assert np.median(err) < 0.5 * np.median(naive)


def test_sigma_has_the_right_size(tilted):
    """The per-dot σ is of the order of the actual error (within a factor 3)."""
    cam, spec, img, truth, det = tilted
    bd = det.boards["tilted"]
    model = board_model(spec)
    idx = [int(np.flatnonzero((model.ij == ij).all(1))[0]) for ij in bd.dots.ij]
    rms = np.sqrt(np.mean(np.sum((bd.dots.xy - truth[idx]) ** 2, 1)) / 2)
    s = float(np.median(bd.dots.sigma))
    assert rms / 3 < s < rms * 3


def test_distortion_through_the_camera_model():
    """With a strongly distorting lens the detector, given the camera, stays sub-pixel exact."""
    cam = Camera(600, 600, 1450.0, 1450.0, 305.0, 295.0, np.array([-0.5, 0.3, 0.002, -0.001, 0.0]))
    spec = _board_spec()
    img, truth = render(cam, spec, depth_mm=600.0, ss=3, seed=1)
    det = detect_image(img, "dist.png", cam, [board_model(spec)], [], DetectorParams())
    bd = det.boards["tilted"]
    assert bd.accepted and len(bd.dots.ij) == 16
    model = board_model(spec)
    idx = [int(np.flatnonzero((model.ij == ij).all(1))[0]) for ij in bd.dots.ij]
    assert np.median(np.linalg.norm(bd.dots.xy - truth[idx], axis=1)) < 0.03


def test_wrong_marker_layout_is_rejected_with_reason(tilted):
    """If the manifest puts the marker elsewhere (another test object), the board is rejected
    and the reason names the disagreement; no dot passes silently."""
    cam, _, img, _, _ = tilted
    shifted = [dict(m, center_mm=[m["center_mm"][0] - 50, m["center_mm"][1]]) for m in MARKERS]
    wrong = _board_spec(markers=shifted)
    det = detect_image(img, "tilted.png", cam, [board_model(wrong)], [], DetectorParams())
    bd = det.boards["tilted"]
    assert not bd.accepted
    assert any(r["kind"] == "board" and r["reason"] for r in det.rejected)


def test_wrong_marker_rotation_is_rejected(tilted):
    """A marker whose rotation disagrees with the manifest is rejected (it disagrees with the
    board's other markers); the board is still measured from the others."""
    cam, spec, img, truth, _ = tilted
    wrong = _board_spec(markers=_with(id9={"rotation_deg": 90}))
    det = detect_image(img, "tilted.png", cam, [board_model(wrong)], [], DetectorParams())
    bd = det.boards["tilted"]
    assert any(r["kind"] == "marker" and r["id"] == 9 and "disagrees" in r["reason"] for r in det.rejected)
    assert bd.accepted and 9 not in bd.marker_ids
    model = board_model(spec)
    idx = [int(np.flatnonzero((model.ij == ij).all(1))[0]) for ij in bd.dots.ij]
    assert np.linalg.norm(bd.dots.xy - truth[idx], axis=1).max() < 0.05


def test_wrong_dot_size_is_rejected(tilted):
    """Dots of another diameter than the manifest's disagree with the board model."""
    cam, _, img, _, _ = tilted
    det = detect_image(img, "tilted.png", cam, [board_model(_board_spec(diameter=11.0))], [], DetectorParams())
    assert not det.boards["tilted"].accepted
    dots = [r for r in det.rejected if r["kind"] == "dot"]
    assert len(dots) >= 12 and all(r["reason"] for r in dots)


def test_unknown_marker_id_is_reported(tilted):
    """A marker of an id the manifest does not know is rejected with a reason."""
    cam, _, img, _, _ = tilted
    other = _board_spec(markers=[dict(m, id=m["id"] + 20) for m in MARKERS])
    det = detect_image(img, "tilted.png", cam, [board_model(other)], [], DetectorParams())
    assert "tilted" not in det.boards
    assert any(r["kind"] == "marker" and "not in the manifest" in r["reason"] for r in det.rejected)


def test_marker_corner_order():
    """marker_corners_uv follows ArUco's TL, TR, BR, BL with v up and the rotation from +u to +v."""
    c = marker_corners_uv([0, 0], 2.0, 0.0)
    assert np.allclose(c, [[-1, 1], [1, 1], [1, -1], [-1, -1]])
    c90 = marker_corners_uv([0, 0], 2.0, 90.0)
    assert np.allclose(c90[0], [-1, -1])


def test_normalized_round_trip():
    """Camera.undistort_normalized inverts normalized_to_pixels to 1e-9 px with strong distortion."""
    cam = Camera(1000, 1000, 800.0, 790.0, 500.0, 490.0, np.array([-0.3, 0.1, 0.001, -0.002, 0.01]))
    xy = np.random.default_rng(0).uniform(0, 1000, (500, 2))
    assert np.abs(cam.normalized_to_pixels(cam.undistort_normalized(xy)) - xy).max() < 1e-9


def test_conic_fit_exact_circle():
    """A conic through exact circle points has that circle's centre and radius."""
    t = np.linspace(0, 2 * np.pi, 40, endpoint=False)
    uv = np.stack([3.0 + 8 * np.cos(t), -2.0 + 8 * np.sin(t)], -1)[None]
    fit = fit_conics(uv, np.ones((1, 40), bool), np.array([[2.5, -1.5]]), 8.0)
    assert np.allclose(fit.center_uv[0], [3.0, -2.0], atol=1e-9)
    assert np.allclose(fit.axes[0], 8.0, atol=1e-9)


def test_diagonal_center_is_projective_centre():
    """The diagonals of a projected square meet at the projection of its centre."""
    H = np.array([[1.1, 0.2, 3.0], [-0.1, 0.9, 1.0], [0.01, 0.02, 1.0]])
    sq = np.array([[0, 0], [1, 0], [1, 1], [0, 1]], float)
    p = np.c_[sq, np.ones(4)] @ H.T
    q = np.array([0.5, 0.5, 1.0]) @ H.T
    assert np.allclose(diagonal_center(p[:, :2] / p[:, 2:]), q[:2] / q[2])


def test_deterministic(tilted):
    """The same image gives the same centres, bit for bit."""
    cam, spec, img, _, det = tilted
    again = detect_image(img, "tilted.png", cam, [board_model(spec)], [], DetectorParams())
    assert np.array_equal(again.boards["tilted"].dots.xy, det.boards["tilted"].dots.xy)


# --------------------------------------------------------------------------- arm marks: one ArUco corner pulled off


def _turned_arm_mark(cell_px: float = 4.4, turn_deg: float = 45.0, size: int = 160, seed: int = 3):
    """An ArUco arm mark (DICT_4X4_50 id 41, one white cell of margin on a mid-grey ground)
    turned by ``turn_deg`` with cells of ``cell_px``, drawn by OpenCV at 8× and area-averaged,
    blurred (σ 0.7 px) with noise: (image in [0, 1], true centre px, camera)."""
    k = 8
    d = cv2.aruco.getPredefinedDictionary(cv2.aruco.DICT_4X4_50)
    marker = cv2.aruco.generateImageMarker(d, 41, 6 * 40)
    plate = np.pad(marker, 40, constant_values=255)          # one cell of white margin
    big = np.full((size * k, size * k), 110, np.uint8)
    centre = np.array([size / 2 + 0.3, size / 2 - 0.2])
    s = cell_px * k / 40
    A = cv2.getRotationMatrix2D((plate.shape[1] / 2, plate.shape[0] / 2), turn_deg, s)
    A[:, 2] += centre * k - (plate.shape[1] / 2, plate.shape[0] / 2)
    cv2.warpAffine(plate, A, big.shape[::-1], dst=big, flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_TRANSPARENT)
    img = cv2.resize(big.astype(np.float32) / 255.0, (size, size), interpolation=cv2.INTER_AREA)
    img = cv2.GaussianBlur(img, (0, 0), 0.7) + np.random.default_rng(seed).normal(0, 0.01, img.shape)
    cam = Camera(size, size, 700.0, 700.0, (size - 1) / 2, (size - 1) / 2, np.zeros(5))
    # pixel centres at integers: the plate's centre ((W − 1)/2 in its pixels) lands at A·it in the 8× image,
    # whose pixels k i … k i + k − 1 average into pixel i, centred at k i + (k − 1)/2
    w = plate.shape[1]
    true_big = A @ np.array([(w - 1) / 2, (w - 1) / 2, 1.0])
    return np.clip(img, 0, 1).astype(np.float32), (true_big - (k - 1) / 2) / k, cam


def _aruco_hit(img):
    from pipeline.photogrammetry.marks.aruco import detect_aruco
    hits = [h for h in detect_aruco(np.clip(img * 255 + 0.5, 0, 255).astype(np.uint8), ["DICT_4X4_50"]) if h.id == 41]
    assert len(hits) == 1
    return hits[0]


@pytest.mark.parametrize("pull_cells", [0.62, 0.9])
def test_arm_mark_survives_one_pulled_aruco_corner(pull_cells):
    """One of ArUco's corners pulled along a side by more than 0.6 cell (as ArUco's sub-pixel
    corner at a turned small marker's pointed corner, hist_e/pose_04 left M2: 2.7 px at 4.4 px
    cells): the border lines are still accepted and the centre stays within 0.05 px of the truth
    (the ArUco corners alone miss it by a quarter pixel or more)."""
    from pipeline.photogrammetry.marks.arm import detect_arm_mark
    from pipeline.photogrammetry.marks.aruco import MarkerHit
    from pipeline.photogrammetry.marks.models import ArmMarkModel
    img, centre, cam = _turned_arm_mark()
    hit = _aruco_hit(img)
    c = hit.corners.copy()
    cell = float(np.mean(np.linalg.norm(np.roll(c, -1, 0) - c, axis=1))) / 6
    along = (c[0] - c[1]) / np.linalg.norm(c[0] - c[1])
    c[1] += pull_cells * cell * along
    pulled = MarkerHit(hit.dictionary, hit.id, c)
    mark = ArmMarkModel("M2", 41, "DICT_4X4_50", 30.0)
    good = detect_arm_mark(img, cam, mark, hit, DetectorParams())
    det = detect_arm_mark(img, cam, mark, pulled, DetectorParams())
    assert good.method == det.method == "border lines"
    assert np.linalg.norm(good.xy - centre) < 0.05
    assert np.linalg.norm(det.xy - centre) < 0.05
    assert np.linalg.norm(diagonal_center(c) - centre) > 0.25


@pytest.mark.parametrize("turn_deg", [0.0, 30.0, 45.0])
def test_arm_mark_fallback_sigma_is_honest(turn_deg):
    """When the border lines are not accepted (here: a corner pulled along a side by 1.3 cells,
    so the middle of the next side is off by more than 0.6 cell), the centre comes from
    ArUco's corners with σ 0.15 cell; that σ covers the miss of the centre of ArUco's own
    corners (within 3σ), which the fixed 0.1 px claimed before did not always."""
    from pipeline.photogrammetry.marks.arm import aruco_center_sigma_px, detect_arm_mark
    from pipeline.photogrammetry.marks.aruco import MarkerHit
    from pipeline.photogrammetry.marks.models import ArmMarkModel
    img, centre, cam = _turned_arm_mark(turn_deg=turn_deg)
    hit = _aruco_hit(img)
    p = DetectorParams()
    c = hit.corners.copy()
    cell = float(np.mean(np.linalg.norm(np.roll(c, -1, 0) - c, axis=1))) / 6
    assert np.linalg.norm(diagonal_center(c) - centre) < 3 * np.sqrt(2) * aruco_center_sigma_px(cell, p)
    c[1] += 1.3 * cell * (c[0] - c[1]) / np.linalg.norm(c[0] - c[1])
    det = detect_arm_mark(img, cam, ArmMarkModel("M2", 41, "DICT_4X4_50", 30.0), MarkerHit(hit.dictionary, 41, c), p)
    assert det.method == "aruco"
    cell_seen = float(np.mean(np.linalg.norm(np.roll(c, -1, 0) - c, axis=1))) / 6   # from the corners it got
    assert det.sigma == pytest.approx(0.15 * cell_seen)


def test_edge_points_gather_as_take_along_axis():
    """edge_points' edge positions and asymmetry gather their samples by flat indices: the
    values take_along_axis gives, for random profiles (NaN rays included) and ray layouts."""
    from pipeline.photogrammetry.marks.dots import RaySamples, _asymmetry, edge_points

    rng = np.random.default_rng(3)
    for D, K, M in ((1, 8, 9), (7, 24, 17), (30, 40, 21)):
        t = np.linspace(-1, 1, M)
        edge = rng.uniform(-0.4, 0.4, (D, K, 1))
        vals = 0.2 + 0.6 / (1 + np.exp(-(t - edge) / 0.15)) + rng.normal(0, 0.02, (D, K, M))
        vals[rng.random((D, K)) < 0.1] = np.nan
        rho = np.broadcast_to(5.0 + 2.0 * t, (D, K, M)).copy()
        px = rng.uniform(10, 500, (D, K, M, 2))
        rs = RaySamples(px, vals, rho, rng.random((D, K)) > 0.05)
        xy, _, _, asym = edge_points(rs, smooth=False)
        # the reference: edge_points' own expressions with take_along_axis
        n_end = max(2, M // 8)
        I_in, I_out = vals[..., :n_end].mean(-1), vals[..., -n_end:].mean(-1)
        c = I_out - I_in
        q = (I_out[..., None] - vals) / np.where(np.abs(c) > 1e-9, c, np.nan)[..., None]
        area = np.sum(0.5 * (q[..., 1:] + q[..., :-1]) * np.diff(rho, axis=-1), axis=-1)
        m = (rho[..., 0] + area - rho[..., 0]) / (rho[..., -1] - rho[..., 0]) * (M - 1)
        ok = rs.valid & np.isfinite(m) & (m >= n_end) & (m <= M - 1 - n_end)
        m = np.clip(np.nan_to_num(m, nan=0.0), 0, M - 1.000001)
        m0 = np.floor(m).astype(int)
        f = (m - m0)[..., None]
        take = lambda a, i: np.take_along_axis(a, i[..., None, None].repeat(2, -1), axis=2)[:, :, 0]  # noqa: E731
        ref = take(px, m0) * (1 - f) + take(px, m0 + 1) * f
        assert ok.sum() > 0.5 * D * K
        assert np.array_equal(xy[ok], ref[ok]) and np.all(np.isnan(xy[~ok]))
        J = np.arange(1, M // 2)
        qq = np.nan_to_num(q)

        def interp(idx, qq=qq, M=M):
            i = np.clip(idx, 0, M - 1.000001)
            i0 = np.floor(i).astype(int)
            g = i - i0
            return (np.take_along_axis(qq, i0, -1) * (1 - g)
                    + np.take_along_axis(qq, np.minimum(i0 + 1, M - 1), -1) * g)
        up, dn = m[..., None] + J, m[..., None] - J
        use = (up <= M - 1) & (dn >= 0)
        d = np.where(use, interp(up) + interp(dn) - 1.0, 0.0)
        ref_asym = np.sqrt(np.sum(d * d, -1) / np.maximum(use.sum(-1), 1))
        assert np.array_equal(_asymmetry(qq, m, M), ref_asym)
        assert np.array_equal(asym[ok], ref_asym[ok])


def test_grid_neighbours_as_per_dot():
    """The growing's next ring, all dots at once: the union of each dot's grid neighbours."""
    from pipeline.photogrammetry.marks.boards import _grid_neighbours

    model = board_model(_board_spec())
    rng = np.random.default_rng(5)
    for n in (0, 1, 3, len(model.ij)):
        ks = rng.choice(len(model.ij), n, replace=False)
        ref = np.zeros(len(model.ij), bool)
        for k in ks:
            ref |= np.max(np.abs(model.ij - model.ij[k]), axis=1) == 1
        assert np.array_equal(_grid_neighbours(model, ks), ref)
    assert _grid_neighbours(model, [0]).sum() == 3          # a corner dot of the 4 × 4 grid
