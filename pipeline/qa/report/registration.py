"""Section of ``register_arm``: GZU residuals per pose, the top view of the working area,
the kinematic error; the parameters folded."""

from __future__ import annotations

import numpy as np

from pipeline.photogrammetry.kinematics import Command, command_to_oskm
from pipeline.qa.report import plots as rp
from pipeline.qa.report.blocks import Section, details, figure, fmt, heatmap, no_figure, raw_json, row, table
from pipeline.qa.report.inputs import Ctx


def section_registration(ctx: Ctx) -> Section:
    sec = Section("registration", "Arm registration (OSK → OSKM)", [ctx.producer("registration") or ""])
    ctx.missing(sec, ["registration"])
    reg = ctx.src.artifact("registration")
    m = ctx.manifest
    commanded = {p.name: command_to_oskm(Command(p.az_deg, p.r_mm, p.h_mm)) for p in m.registration.poses}
    residuals: dict[str, np.ndarray] = {}
    measured: dict[str, np.ndarray] = {}
    figs = []
    if reg is not None:
        k = reg.kinematic_error
        used = [p for p in reg.poses if p.used]
        sec.reading = (f"GZU residual RMS {fmt(reg.rms_mm)} mm over {len(used)} of {len(reg.poses)} poses "
                       f"(σ0 = {fmt(reg.sigma0)}); radial kinematic error r_scale = {fmt(k.r_scale, 6)} "
                       f"± {fmt(k.sigma_r_scale)}, dr = {fmt(k.dr_mm)} ± {fmt(k.sigma_dr_mm)} mm.")
        for p in reg.poses:
            if p.residual_mm is not None:
                residuals[p.name] = np.asarray(p.residual_mm.xyz, float)
            if p.gzu_oskm_realized is not None:
                measured[p.name] = np.asarray(p.gzu_oskm_realized, float)
        if residuals:
            figs.append(figure("GZU residual per pose",
                               rp.pose_residuals(residuals, {p.name: p.used for p in reg.poses}),
                               "Measured minus model GZU centre per pose, mm (X, Y, Z and norm); a pose far above "
                               "the others is suspect."))
        else:
            figs.append(no_figure("GZU residual per pose", "registration.json lists no pose residual"))
    meta = ctx.src.artifact("dem_meta")
    tg = ctx.src.artifact("targets")
    targets = {tid: np.asarray(t.xyz_oskm, float) for tid, t in (tg.targets.items() if tg else [])
               if t.xyz_oskm is not None}
    cc = m.lazma.control_command
    lim = m.manipulator.limits
    figs.append(figure("Working area, top view (OSKM)", rp.working_area(
        {"az_deg": lim.az_deg, "r_mm": lim.r_mm}, commanded, measured, residuals,
        meta.extent() if meta is not None else None, targets,
        command_to_oskm(Command(cc.az_deg, cc.r_mm, cc.h_mm)), fig_w=5.2),
        "The arm's reach (azimuth and radius limits), the registration poses, the DEM grid, the targets and "
        "the LAZMA control point, X and Y in mm."))
    sec.blocks.append(row(*figs))
    if reg is not None:
        rows = [[p.name, p.command.az_deg, p.command.r_mm, p.command.h_mm, *(p.residual_mm.xyz if p.residual_mm
                                                                            else [None] * 3),
                 p.residual_mm.norm if p.residual_mm else None, "yes" if p.used else f"no ({p.reason or ''})"]
                for p in reg.poses]
        folded = [table("Per pose", ["pose", "az, deg", "r, mm", "h, mm", "dX, mm", "dY, mm", "dZ, mm", "|d|, mm",
                                     "used"], rows),
                  table("Parameters with σ", ["name", "value", "σ"],
                        [[p.name, p.value, p.sigma] for p in reg.parameters])]
        cov = reg.state_covariance or reg.covariance
        if cov is not None:
            C = np.asarray(cov.matrix, float)
            est = [i for i in range(len(cov.names)) if np.isfinite(C[i, i]) and C[i, i] > 0]
            if est:
                folded.append(heatmap("Correlation of the estimated registration parameters", *rp.correlation_cells(
                    [cov.names[i] for i in est], C[np.ix_(est, est)]),
                    note="Only estimated (non-fixed) parameters; |r| near 1: two parameters are not separable."))
        folded.append(raw_json("registration.json", lambda: reg.model_dump(exclude_unset=True),
                               path=ctx.src.path("registration")))
        sec.blocks.append(details("Per-pose table, parameters with σ, correlations, raw JSON", folded))
    return sec
