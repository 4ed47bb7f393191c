"""Section of ``orient``: the residual vector field and the normalized residuals against
N(0, 1), the parameters with σ, the correlations of the estimated parameters, the stereo
check."""

from __future__ import annotations

import csv
from pathlib import Path

import numpy as np

from pipeline.qa.report import plots as rp
from pipeline.qa.report.blocks import Section, details, figure, fmt, heatmap, no_figure, raw_json, row, table
from pipeline.qa.report.inputs import Ctx


def read_residuals(path: Path) -> dict[str, dict[str, np.ndarray]]:
    """``orientation_residuals.csv`` inliers by camera: xy (N, 2), dxy (N, 2), sigma (N,) px."""
    groups: dict[str, list[list[float]]] = {}
    with open(path, newline="") as fh:
        for r in csv.DictReader(fh):
            if r.get("status", "inlier") != "inlier":
                continue
            side = "right" if Path(r["image"]).stem.lower().startswith("right") else "left"
            groups.setdefault(side, []).append([float(r["x"]), float(r["y"]), float(r["dx"]), float(r["dy"]),
                                                float(r["sigma_px"])])
    out = {}
    for side, v in sorted(groups.items()):
        a = np.asarray(v, float)
        out[side] = {"xy": a[:, :2], "dxy": a[:, 2:4], "sigma": a[:, 4]}
    return out


def section_orientation(ctx: Ctx) -> Section:
    arts = ["orientation", "orient_residuals"]
    sec = Section("orientation", "Orientation (interior, relative, exterior)",
                  sorted({ctx.producer(a) or "" for a in arts}))
    ctx.missing(sec, arts)
    o = ctx.src.artifact("orientation")
    m = ctx.manifest
    sigma_of = {p.name: p.sigma for p in o.parameters} if o is not None else {}
    if o is not None:
        bs = sigma_of.get("baseline_mm")
        sec.reading = (f"RMS reprojection residual {fmt(o.rms_px)} px over {o.n_observations} observations "
                       f"({o.n_rejected} rejected), σ0 = {fmt(o.sigma0)}; baseline {fmt(o.baseline_mm)} mm"
                       + (f" ± {fmt(bs)}" if bs else "") + ".")
    res = ctx.src.path("orient_residuals")
    figs = []
    if res is not None:
        groups = read_residuals(res)
        size = (m.cameras.left.width, m.cameras.left.height)
        if groups:
            figs.append(figure("Residual vectors on the image", rp.vector_field(
                {k: (g["xy"], g["dxy"]) for k, g in groups.items()}, size, fig_w=6.0),
                "Vectors should point in random directions; a pattern (radial, one corner) means an unmodelled "
                "effect. Residuals in px, magnified."))
            vm = (o.x_variance_model or {}) if o is not None else {}
            a, tau = vm.get("a"), vm.get("tau_px")

            def sig(g: dict[str, np.ndarray]) -> np.ndarray:
                """The σ the adjustment weighted each observation with: sqrt(a·σ_px² + τ²) when
                orientation.json gives its variance model, else the detector's σ_px."""
                if isinstance(a, (int, float)) and isinstance(tau, (int, float)):
                    return np.sqrt(a * g["sigma"] ** 2 + tau ** 2)
                return g["sigma"]

            how = (f"σ = sqrt(a·σ_px² + τ²), the adjustment's variance model (a = {fmt(a)}, τ = {fmt(tau)} px)"
                   if isinstance(a, (int, float)) and isinstance(tau, (int, float)) else "σ = the detector's σ_px")
            figs.append(figure("Normalized residuals vs N(0, 1)", rp.normalized_histogram(
                {k: (g["dxy"] / sig(g)[:, None]).ravel() for k, g in groups.items()}),
                f"Residual / σ per coordinate, {how}: the histogram should follow the N(0, 1) curve; "
                "wider means the σ are optimistic."))
        else:
            figs.append(no_figure("Residuals", f"{res.name} holds no inlier"))
    if figs:
        sec.blocks.append(row(*figs))
    if o is not None:
        ck = (o.initial or {}).get("stereo_checks") or []
        if ck:
            adj = any("baseline_direction_vs_adjusted_deg" in c for c in ck)
            head = ["position", "baseline direction vs nominal, deg", "relative rotation vs nominal, deg",
                    "baseline ratio to nominal"]
            head += ["baseline direction vs adjusted, deg", "relative rotation vs adjusted, deg",
                     "baseline ratio to adjusted"] if adj else []
            keys = ["position", "baseline_direction_err_deg", "rel_rotation_vs_nominal_deg", "baseline_ratio"]
            keys += ["baseline_direction_vs_adjusted_deg", "rel_rotation_vs_adjusted_deg",
                     "baseline_ratio_vs_adjusted"] if adj else []
            sec.blocks.append(table(
                "Stereo check per calibration position: each position's own stereo pose (PnP with the nominal "
                "cameras) vs the nominal rig of session.yaml" + (" and vs the adjusted rig" if adj else ""),
                head, [[c.get(k) for k in keys] for c in ck],
                note="The nominal rig is a starting value: a few degrees from it are expected, and only a gross "
                     "miss (left and right swapped: ~180 deg) refuses the images (orient.stereo_* checks). "
                     "Against the adjusted rig the figures show how far each position's own pose, with the "
                     "nominal cameras, is from the final answer."))
        folded = []
        rows = []
        for side in ("left", "right"):
            c = getattr(o.cameras, side)
            vals = [c.fx, c.fy, c.cx, c.cy, *c.dist]
            names = ["fx", "fy", "cx", "cy", "k1", "k2", "p1", "p2", "k3"]
            for n, v in zip(names, vals):
                rows.append([f"{side}.{n}", v, sigma_of.get(f"{side}.{n}"), "px" if n[0] in "fc" else ""])
        folded.append(table("Interior orientation with σ", ["parameter", "value", "σ", "unit"], rows))
        folded.append(table(f"All adjusted parameters ({len(o.parameters)})", ["name", "value", "σ", "unit"],
                            [[p.name, p.value, p.sigma, p.unit or ""] for p in o.parameters]))
        cov = o.covariance
        if cov is not None and cov.names:
            C = np.asarray(cov.matrix, float)
            d = np.diag(C)
            est = [i for i in range(len(cov.names)) if np.isfinite(d[i]) and d[i] > 0]
            if est:
                folded.append(heatmap("Correlation of the estimated parameters", *rp.correlation_cells(
                    [cov.names[i] for i in est], C[np.ix_(est, est)]),
                    note="Only estimated (non-fixed) parameters; |r| near 1: two parameters are not separable."))
            else:
                folded.append(no_figure("Correlations", "no parameter has a variance"))
        if o.per_image:
            folded.append(table("Per image", ["image", "observations", "rejected", "RMS, px"],
                                [[p.image, p.n, p.n_rejected, p.rms_px] for p in o.per_image]))
        cross = o.x_opencv_crosscheck or {}
        if cross:
            folded.append(table("Cross-check against cv2.stereoCalibrate", ["quantity", "this pipeline", "OpenCV"],
                                [["baseline, mm", o.baseline_mm, cross.get("baseline_mm")],
                                 ["RMS, px", o.rms_px, cross.get("rms_px")]] +
                                [[f"{s}.{k}", getattr(getattr(o.cameras, s), k),
                                  (cross.get("cameras") or {}).get(s, {}).get(k)]
                                 for s in ("left", "right") for k in ("fx", "fy", "cx", "cy")]))
        folded.append(raw_json("orientation.json", lambda: o.model_dump(exclude_unset=True),
                               path=ctx.src.path("orientation")))
        sec.blocks.append(details("Parameters with σ, correlations, per-image RMS, OpenCV cross-check, raw JSON",
                                  folded))
    return sec
