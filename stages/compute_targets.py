"""Stage ``compute_targets``: sampling targets in BSK, OSK and OSKM with their covariance,
the arm command for each and whether the arm reaches it.

Targets come from the operator's ``target`` picks (pixel pairs in ``survey/picks.csv``) and
from ``survey/dem_picks.csv`` (OSKM x, y; the height from the DEM). A pick pair whose right
point is off the left point's epipolar line is flagged (not triangulated). Each pair is
refined to sub-pixel by matching along the epipolar line (the left pick kept); the raw
result is kept under ``raw``. The command compensates the registration's estimated radial
kinematic error, so that the arm realizes the target point.

Writes ``targets.json`` (SESSION_FORMAT.md); verdict ``target``: pass when every reachable
target's predicted 3σ placement radius is within ``requirements.target_error_mm``.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np
from pydantic import ValidationError

from pipeline.artifacts import (
    Targets,
    as_grid,
    overall_verdict,
    pick_sigma_floor_mm,
    read_dem_raster,
    target_verdict,
    write_artifact,
)
from pipeline.common.errors import InputFileError
from pipeline.common.images import read_gray
from pipeline.common.io import read_json
from pipeline.common.seeding import seed_opencv
from pipeline.engine.stage import StageContext, StageParams, StageResult
from pipeline.photogrammetry.geometry import triangulate_pixels
from pipeline.photogrammetry.propagation import chain_covariance, chain_state, radius_sigma
from pipeline.photogrammetry.rig import Registration, Rig, load_registration, load_rig
from pipeline.photogrammetry.targets import (
    DemGridInfo,
    command_for_point,
    dem_height,
    dem_picks_chain,
    dem_slope,
    epipolar_residual_px,
    frames_of,
    nearest_cell_centre,
    placement_grid,
    placement_point,
    reachability,
    refine_right_pick,
    refined_pick_covariance,
    triangulate_osk,
)


class Params(StageParams):
    """Parameters of ``compute_targets``."""

    pick_sigma_px: float = 0.3
    """σ of an operator's click, px, each coordinate."""
    max_epipolar_px: float = 2.0
    """A pick pair whose right point is farther from the epipolar line (px) is flagged."""
    refine: bool = True
    """Refine the right pick by matching along the epipolar line."""
    patch_radius_px: float = 7.0
    """Half size of the matching patch, px at an image width of 1024 px (scaled with the width)."""
    search_px: float = 5.0
    """Search range along the epipolar line around the raw right pick, px."""
    min_ncc: float = 0.6
    """Smallest correlation accepted for a refined pick."""
    refine_sigma_floor_px: float = 0.03
    """Floor added (in quadrature) to the matching σ for model errors, px."""
    refine_second_order: bool = True
    """Match with a second-order warp along the epipolar line (quadratic in the patch
    offsets) instead of an affine one: where the terrain is curved an affine patch is biased
    by up to 0.3 px at 2048² (1.4 mm in depth), 5–10× its residual σ (bench/target_sigma.py);
    see :func:`pipeline.photogrammetry.targets.refine_right_pick`."""
    grid_nodes: int = 24
    """Nodes along the DEM's longer side of the placement grid written for the report's target
    explorer (``targets.json: placement_grid``; 0 writes none)."""


def _solve_many(rig: Rig, reg: Registration, picks: list[tuple[np.ndarray, dict[str, np.ndarray]]], state, limits,
                s0: float, dr0: float) -> list[dict[str, Any]]:
    """Point, covariance (split by source), command and placement of each pick pair.

    ``picks`` holds per pair its measurements ``[xl, yl, xr, yr]`` px and a map from each
    measurement source (``picks``, ``matching``) to its (4, 4) covariance. The pairs are
    propagated together: one chain Jacobian over the stacked outputs (each pair's outputs
    depend on its own pixels only, so each pair's block is its own propagation), so the rig
    and registration are perturbed once for all pairs, not once per pair."""
    if not picks:
        return []
    n = len(picks)
    meas = np.concatenate([m for m, _ in picks])
    meas_cov = np.zeros((4 * n, 4 * n))
    for i, (_, parts) in enumerate(picks):
        meas_cov[4 * i:4 * i + 4, 4 * i:4 * i + 4] = np.sum(np.stack(list(parts.values())), axis=0)

    def f(r: Rig, g: Registration, m: np.ndarray) -> np.ndarray:
        q = m.reshape(n, 4)
        X, _ = triangulate_pixels(q[:, :2], q[:, 2:], r.left, r.right, r.osk_to_left, r.osk_to_right)
        x = g.osk_to_oskm.apply(X)
        return np.hstack([x, np.stack([placement_point(xi, g, s0, dr0) for xi in x])]).ravel()

    _, cov = chain_covariance(f, rig, reg, meas, meas_cov, state, meas_steps=np.full(4 * n, 0.3))
    assert cov.reg_fixed is not None     # chain_covariance always splits the fixed radial terms off
    c = cov.total
    out = []
    for i, (m, parts) in enumerate(picks):
        a, p = slice(6 * i, 6 * i + 3), slice(6 * i + 3, 6 * i + 6)
        X_osk, gap = triangulate_osk(m[:2], m[2:], rig)
        fr = frames_of(X_osk, rig, reg)
        cmd = command_for_point(fr["xyz_oskm"], reg)
        ok, why = reachability(cmd, limits)
        Ja = cov.meas_jacobian[a, 4 * i:4 * i + 4]
        fixed = cov.reg_fixed[a, a]
        cov_parts = {"rig": cov.rig[a, a], "registration": cov.reg[a, a] - fixed, "fixed_radial_terms": fixed,
                     **{k: Ja @ v @ Ja.T for k, v in parts.items()}}
        e = {**fr, "cov_oskm": c[a, a], "sigma_mm": radius_sigma(c[a, a]),
             "cov_parts_oskm": cov_parts, "command": cmd.to_json(), "reachable": ok,
             "placement_cov_oskm": c[p, p], "placement_sigma_mm": radius_sigma(c[p, p]),
             "placement_radius_3sigma_mm": 3.0 * radius_sigma(c[p, p]),
             "ray_gap_mm": gap, "pick_left": m[:2], "pick_right": m[2:]}
        if why:
            e["reason"] = why
        out.append(e)
    return out


def _picks_targets(ctx: StageContext, rig: Rig, reg: Registration, state, params: Params,
                   s0: float, dr0: float, warnings: list[str]) -> dict[str, dict[str, Any]]:
    m = ctx.session.manifest
    picks = [p for p in ctx.session.picks() if p.kind == "target"]
    out: dict[str, dict[str, Any]] = {}
    if not picks:
        return out
    imgs = None
    if params.refine:
        rels = ctx.session.survey_images()
        imgs = {s: read_gray(ctx.session.path(rels[s]), rels[s]) for s in ("left", "right")}
    s2 = params.pick_sigma_px ** 2
    radius = max(3, int(round(params.patch_radius_px * rig.left.width / 1024)))
    up_osk = reg.osk_to_oskm.R.T @ np.array([0.0, 0.0, 1.0])   # the working area is roughly level
    raw_in: list[tuple[np.ndarray, dict[str, np.ndarray]]] = []
    refined_in: list[tuple[np.ndarray, dict[str, np.ndarray]]] = []
    todo: list[tuple[str, dict[str, Any], bool]] = []       # (id, entry, refined) of the solved pairs
    for pk in ctx.progress(picks, "targets"):
        uvl, uvr = np.asarray(pk.left, float), np.asarray(pk.right, float)
        epi = epipolar_residual_px(uvl, uvr, rig)
        if abs(epi) > params.max_epipolar_px:
            why = (f"picks do not correspond: the right point is {abs(epi):.1f} px off the left point's "
                   f"epipolar line (> {params.max_epipolar_px:g} px); not triangulated")
            warnings.append(f"target {pk.id}: {why}")
            out[pk.id] = {"source": "picks", "xyz_bsk": None, "xyz_osk": None, "xyz_oskm": None,
                          "cov_oskm": None, "command": None, "reachable": False, "reason": why,
                          "flagged": "epipolar", "epipolar_residual_px": epi,
                          "pick_left": uvl, "pick_right": uvr}
            continue
        raw_in.append((np.concatenate([uvl, uvr]), {"picks": s2 * np.eye(4)}))
        entry: dict[str, Any] = {"source": "picks", "epipolar_residual_px": epi}
        refined = False
        if imgs is not None:
            rf = refine_right_pick(imgs["left"], imgs["right"], uvl, uvr, rig, radius, params.search_px,
                                   params.min_ncc, params.refine_sigma_floor_px, up_osk,
                                   second_order=params.refine_second_order)
            entry["refinement"] = {"ok": rf.ok, "reason": rf.reason, "shift_px": rf.shift_px,
                                   "sigma_px": rf.sigma_px, "ncc": rf.ncc}
            if rf.ok:
                click, matching = refined_pick_covariance(params.pick_sigma_px, rf)
                refined_in.append((np.concatenate([uvl, rf.uv_right]), {"picks": click, "matching": matching}))
                refined = True
            elif rf.mismatch:
                entry["flagged"] = "correlation"
                warnings.append(f"target {pk.id}: the picks may not correspond ({rf.reason}); the raw pick "
                                "is used, check it")
            else:
                warnings.append(f"target {pk.id}: refinement failed ({rf.reason}); the raw pick is used")
        out[pk.id] = entry
        todo.append((pk.id, entry, refined))
    limits = m.manipulator.limits
    # the raw and the refined pairs in one propagation (each pair's block is its own: the rig and
    # the registration perturbed once for both, issue 22)
    solved = _solve_many(rig, reg, raw_in + refined_in, state, limits, s0, dr0)
    raws, finals = iter(solved[:len(raw_in)]), iter(solved[len(raw_in):])
    for _, entry, refined in todo:
        raw = next(raws)
        entry["refined"] = refined
        entry.update(next(finals) if refined else raw)
        entry["raw"] = raw
    return out


DemInput = tuple[np.ndarray, DemGridInfo, "np.ndarray | None", float]
"""The DEM (mm), its grid, its σ raster or None, the least height σ of a pick on it (mm)."""


def _read_dem(ctx: StageContext) -> DemInput:
    """The DEM, its grid, its σ raster (None without ``dem_sigma``), in memory order (row 0 the
    smallest Y) whatever the files' order (``dem.json`` ``row_axis``), and the least height σ of a
    pick on it (``dem.json``'s ``pick_sigma_floor_mm``, mm)."""
    meta = read_json(ctx.inputs["dem_meta"], "dem/dem.json")
    try:
        g = as_grid(meta).memory()
        info = DemGridInfo((g.origin_mm[0], g.origin_mm[1]), g.cell_mm, (g.shape[0], g.shape[1]))
    except (KeyError, TypeError, ValueError, IndexError, ValidationError) as exc:
        raise InputFileError("dem/dem.json", f"malformed DEM grid ({exc})") from None
    dem = read_dem_raster(ctx.inputs["dem"], meta, "dem/dem.tif")
    sig = read_dem_raster(ctx.inputs["dem_sigma"], meta, "dem/dem_sigma.tif") if "dem_sigma" in ctx.inputs else None
    return dem, info, sig, pick_sigma_floor_mm(meta)


def _dem_targets(ctx: StageContext, rig: Rig, reg: Registration, state, dem_in: DemInput | None,
                 s0: float, dr0: float, warnings: list[str]) -> dict[str, dict[str, Any]]:
    m = ctx.session.manifest
    dpicks = ctx.session.dem_picks()
    out: dict[str, dict[str, Any]] = {}
    if not dpicks:
        return out
    dem, info, sig_img, floor = dem_in if dem_in is not None else (None, None, None, 0.0)
    inv = reg.osk_to_oskm.inverse()
    solved: list[tuple[dict[str, Any], np.ndarray, np.ndarray, np.ndarray, float]] = []
    for dp in dpicks:
        base = {"source": "dem", "x_oskm_picked": dp.x_oskm, "y_oskm_picked": dp.y_oskm}
        if dem is None:
            no_dem = "no DEM: build_dem did not run, so the height of a DEM pick is unknown"
            out[dp.id] = {**base, "xyz_bsk": None, "xyz_osk": None, "xyz_oskm": None, "cov_oskm": None,
                          "command": None, "reachable": False, "reason": no_dem}
            warnings.append(f"target {dp.id}: {no_dem}")
            continue
        assert info is not None     # read with the DEM
        hz = dem_height(dem, info, dp.x_oskm, dp.y_oskm)
        if isinstance(hz, str):
            out[dp.id] = {**base, "xyz_bsk": None, "xyz_osk": None, "xyz_oskm": None, "cov_oskm": None,
                          "command": None, "reachable": False, "reason": hz}
            warnings.append(f"target {dp.id}: {hz}")
            continue
        z, spread = hz
        xc, yc = nearest_cell_centre(info, dp.x_oskm, dp.y_oskm)   # σ and slope: the pick's cell's
        sz = max(floor, spread)
        if sig_img is not None:
            sv = dem_height(sig_img, info, xc, yc)
            if not isinstance(sv, str) and math.isfinite(sv[0]):
                sz = max(sz, sv[0])
        x = np.array([dp.x_oskm, dp.y_oskm, z])
        X_osk = inv.apply(x)
        fr = frames_of(X_osk, rig, reg)
        cmd = command_for_point(x, reg)
        ok, why = reachability(cmd, m.manipulator.limits)
        entry = {**base, **fr, "cov_oskm": np.diag(np.array([0.0, 0.0, sz ** 2])), "sigma_mm": sz, "dem_sigma_mm": sz,
                 "command": cmd.to_json(), "reachable": ok, "placement_cov_oskm": None, "placement_sigma_mm": None,
                 "placement_radius_3sigma_mm": None}
        if why:
            entry["reason"] = why
        out[dp.id] = entry
        solved.append((entry, x, X_osk, dem_slope(dem, info, xc, yc), sz))
    if not solved:
        return out
    # the picks propagated together (dem_picks_chain): each pick's block is its own propagation
    f = dem_picks_chain(np.array([q[1] for q in solved]), np.array([q[2] for q in solved]), rig, reg,
                        np.array([q[3] for q in solved]), s0, dr0)
    szs = np.array([q[4] for q in solved])
    _, pc = chain_covariance(f, rig, reg, np.zeros(len(solved)), np.diag(szs ** 2), state)
    assert pc.reg_fixed is not None     # chain_covariance always splits the fixed radial terms off
    for i, (entry, *_rest) in enumerate(solved):
        a, zi = slice(4 * i + 1, 4 * i + 4), 4 * i
        cz = float(pc.total[zi, zi])
        entry.update(cov_oskm=np.diag(np.array([0.0, 0.0, cz])), sigma_mm=math.sqrt(cz),
                     cov_parts_oskm={k: np.diag(np.array([0.0, 0.0, float(v[zi, zi])])) for k, v in
                                     (("rig", pc.rig), ("registration", pc.reg - pc.reg_fixed),
                                      ("fixed_radial_terms", pc.reg_fixed), ("dem", pc.meas))},
                     placement_cov_oskm=pc.total[a, a], placement_sigma_mm=radius_sigma(pc.total[a, a]),
                     placement_radius_3sigma_mm=3.0 * radius_sigma(pc.total[a, a]))
        entry["raw"] = {k: entry[k] for k in ("xyz_bsk", "xyz_osk", "xyz_oskm", "cov_oskm", "command")}
    return out


def _placement_grid(dem_in: DemInput | None, rig: Rig, reg: Registration, state, params: Params, s0: float,
                    dr0: float):
    """The predicted placement of a DEM pick on a coarse grid over the DEM (for the report's
    target explorer), or None without a DEM."""
    if dem_in is None:
        return None
    from pipeline.artifacts import to_plain
    from pipeline.artifacts.targets import PlacementGrid

    dem, info, sig, floor = dem_in
    g = placement_grid(dem, info, sig, rig, reg, state, s0, dr0, floor, params.grid_nodes)
    return PlacementGrid.model_validate(to_plain({
        "origin_mm": g.origin_mm, "step_mm": g.step_mm, "shape": list(g.radius_3sigma_mm.shape),
        "radius_3sigma_mm": np.round(g.radius_3sigma_mm, 4), "sigma_z_mm": np.round(g.sigma_z_mm, 4),
        "chain_var_z_mm2": np.round(g.chain_var_z_mm2, 6), "chain_trace_mm2": np.round(g.chain_trace_mm2, 6),
        "sigma_floor_mm": floor}))


def run(ctx: StageContext) -> StageResult:
    """Compute every target's position, covariance, command and reachability."""
    seed_opencv(ctx.seed)
    params: Params = ctx.params
    rig = load_rig(ctx.inputs["orientation"])
    reg = load_registration(ctx.inputs["registration"])
    state = chain_state(rig, reg)
    warnings: list[str] = []
    if state.rig_cov is None:
        warnings.append("orientation.json has no rig_covariance: target covariances omit the orientation's")
    if state.reg_cov is None:
        warnings.append("registration.json has no state_covariance: target covariances omit the registration's")
    s0, dr0 = reg.r_scale, reg.dr_mm
    targets = _picks_targets(ctx, rig, reg, state, ctx.params, s0, dr0, warnings)
    dem_in = _read_dem(ctx) if "dem" in ctx.inputs and "dem_meta" in ctx.inputs else None
    for tid, e in _dem_targets(ctx, rig, reg, state, dem_in, s0, dr0, warnings).items():
        if tid in targets:
            raise InputFileError("survey/dem_picks.csv", f"id {tid!r} is also a target in survey/picks.csv")
        targets[tid] = e
    req = ctx.session.manifest.requirements.target_error_mm
    doc = Targets.build({"targets": targets, "pick_sigma_px": params.pick_sigma_px,
                         "kinematic_compensation": {"r_scale": s0, "dr_mm": dr0}, "requirement_mm": req,
                         "dem_sigma_floor_mm": None if dem_in is None else dem_in[3]},
                        ctx.session.id)
    for t in doc.targets.values():
        t.verdict = target_verdict(t, req)
    grid = _placement_grid(dem_in, rig, reg, state, params, s0, dr0) if params.grid_nodes > 0 else None
    if grid is not None:
        doc.placement_grid = grid
    write_artifact(ctx.outputs["targets"], doc)

    reach = [e for e in targets.values() if e.get("reachable")]
    solved = [e for e in targets.values() if e.get("xyz_oskm") is not None]
    radii = [e["placement_radius_3sigma_mm"] for e in reach if e.get("placement_radius_3sigma_mm") is not None]
    verdict = overall_verdict(doc.targets, req)
    metrics: dict[str, float] = {
        "n_targets": float(len(targets)), "n_solved": float(len(solved)), "n_reachable": float(len(reach)),
        "n_flagged": float(sum(1 for e in targets.values() if e.get("flagged"))),
        "n_refined": float(sum(1 for e in targets.values() if e.get("refined"))),
    }
    if radii:
        metrics["max_placement_radius_3sigma_mm"] = float(max(radii))
    sigmas = [e["sigma_mm"] for e in solved if e.get("sigma_mm") is not None]
    if sigmas:
        metrics["max_sigma_mm"] = float(max(sigmas))
        metrics["rms_sigma_mm"] = float(np.sqrt(np.mean(np.square(sigmas))))
    if solved:
        eps = [abs(e["epipolar_residual_px"]) for e in solved if "epipolar_residual_px" in e]
        if eps:
            metrics["max_epipolar_residual_px"] = float(max(eps))
    details = {"targets": {k: {"reachable": e.get("reachable"), "reason": e.get("reason"),
                               "sigma_mm": e.get("sigma_mm"),
                               "placement_radius_3sigma_mm": e.get("placement_radius_3sigma_mm")}
                           for k, e in targets.items()},
               "requirement_mm": req}
    if not reach:
        warnings.append("no reachable target: verdict fail")
    return StageResult(metrics=metrics, details=details, warnings=warnings, verdicts={"target": verdict})


if __name__ == "__main__":
    from pipeline.cli import stage_main

    stage_main("compute_targets")
