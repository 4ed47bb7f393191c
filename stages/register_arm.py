"""Stage ``register_arm``: OSK → OSKM from the arm marks of the registration poses.

Reads the marks folder (``marks/<registration image>.csv``), ``detections.json`` and
``orientation.json``; writes ``registration.json`` (SESSION_FORMAT.md): ``osk_to_oskm``,
``parameters`` (name, value, sigma), ``covariance`` / ``state_covariance`` (the registration
state :data:`pipeline.photogrammetry.rig.REG_STATE_NAMES`, rad and mm: arm marks + orientation + the prior
of fixed radial terms), ``state_covariance_marks``, ``state_covariance_fixed`` and
``rig_jacobian`` (for correlated propagation, see :mod:`pipeline.photogrammetry.propagation`),
``kinematic_error``, ``poses`` (per pose: used or the reason it was dropped, GZU centre
in OSK and commanded in OSKM, residual), ``rms_mm``, ``sigma0``.
"""

from __future__ import annotations

import numpy as np

from pipeline.artifacts import Registration, write_artifact
from pipeline.artifacts.base import CheckRec
from pipeline.common.errors import StageFailure
from pipeline.common.io import read_json
from pipeline.common.seeding import seed_opencv
from pipeline.common.workers import blas_threads
from pipeline.engine.stage import StageContext, StageParams, StageResult, settings
from pipeline.photogrammetry.checks import enforce, warnings_of
from pipeline.photogrammetry.kinematics import command_to_oskm
from pipeline.photogrammetry.marks_chi2 import MarksTest, marks_rejection, marks_scale, marks_tests, rig_secants
from pipeline.photogrammetry.propagation import sigma_steps
from pipeline.photogrammetry.registration import (
    FitOptions,
    PoseGzu,
    RegistrationFit,
    design_from_manifest,
    fit_setting_aside,
    fit_state,
    gzu_of_poses,
    load_pose_marks,
    measure_pose,
    pose_inconsistency,
    pose_problem,
    realized_gzu,
    state_difference,
)
from pipeline.photogrammetry.rig import REG_STATE_NAMES, RIG_STATE_NAMES, load_rig, rig_state_covariance
from pipeline.photogrammetry.slot_checks import (
    chi2_bound,
    fit_sigma0,
    gzu_residual,
    pose_checks,
    radial_miss,
    sigma0_warn_level,
)

MIN_POSES = 3


class Params(StageParams):
    """Parameters of ``register_arm``."""

    estimate_r_scale: bool = True
    """Estimate the arm's radial scale error where the poses determine it."""
    estimate_dr: bool = True
    """Estimate the arm's radial offset error where the poses determine it."""
    max_radial_sigma_mm: float = 5.0
    """A radial term whose σ (mm of radius at the farthest pose) would not be below this (the
    few mm by which the arm misses) is not determined by the poses and is fixed."""
    r_scale_prior_sigma: float = 0.003
    """σ assumed for r_scale when it is fixed (the arm misses by a few mm: 3 mm at 1 m); enters
    the covariance as a consider parameter (0: a fixed term is taken as exact)."""
    dr_prior_sigma_mm: float = 3.0
    """σ assumed for dr when it is fixed, mm (as above)."""
    arm_sigma_mm: float = 0.0
    """Random (non-radial) error of the arm's realization per axis, mm, added to the weights."""
    max_fit_rms_mm: float = 3.0
    """A pose whose marks fit their design geometry worse than this (RMS, mm) is dropped (a gross check)."""
    max_gap_px: float = 2.0
    """A pose with a mark whose left and right rays miss each other by more (px) is dropped (a gross check)."""
    max_residual_mm: float = 20.0
    """A registration whose largest GZU residual after the fit (mm) exceeds this is refused (exit 2):
    the poses' images and commands do not agree (pose folders swapped or renamed, a command
    mistyped). The arm misses a command by a few mm (SESSION_FORMAT.md), which the radial terms
    mostly absorb: on bench_small the residuals reach 1.7 mm (RMS 1.2 mm), and 12.6 mm with one
    mark 1.2 px off and the marks' χ² test off (``test_misdetected_mark_drops_its_pose``); with the
    images of pose_01 and pose_02 swapped they are 111–630 mm (RMS 384 mm, sigma0 921), with
    pose_03's r mistyped 620 for 520 mm up to 97 mm, which the fit otherwise only reported as a
    warning or not at all (``bench/bad_inputs.py``; one pose's command mistyped is now set aside
    first: :func:`pipeline.photogrammetry.registration.odd_pose_out`)."""
    max_radial_miss_mm: float = 30.0
    """A registration whose radial terms make the arm miss its commands by more than this (mm, at
    the poses' radii) is refused (exit 2; :func:`pipeline.photogrammetry.slot_checks.radial_miss`):
    the arm misses by a few mm; two arm marks' ids swapped in the manifest gave 105 mm with every
    other check passed and every command 106 mm off."""
    marks_chi2_level: float = 0.9999
    """A pose whose marks disagree with the design geometry beyond what their σ allows (the χ²
    test :func:`pipeline.photogrammetry.marks_chi2.marks_test`: detection σ plus the
    orientation's covariance, 6 dof with three marks) at this level (bound 27.9, scaled up by
    the session's median χ² over 5.35 when that is above 1) is dropped, naming the suspect mark
    (1: no test). Measured on rendered sessions with the arm-mark σ that includes the errors
    of whole border sides (pipeline.photogrammetry.marks.arm.SideSystematics; bench/mark_sigma.py
    for the σ, the poses through register_arm): the poses of bench_small, hist_a–e and hist_x15
    reach χ² 14.8 (20.8 with the residual-only σ before), the 40 measured poses of dim16,
    blurred bench_small, dict5x5, wide_lowsun and gzu_checker/stem/stripes_small 14.2 (64.4
    before): none is dropped, nor would be without the median's scale (before, gzu_stem_small
    pose_02 was dropped: its M1 0.115 px off the truth with σ 0.016 px; the 2048² sessions were
    not measured again). The misdetected marks of hist_e and hist_x15 (pose_04, before the
    detector kept their border lines) gave 75–86."""


def _behind(pg: PoseGzu, rig) -> bool:
    """The pose's triangulated marks lie behind the left camera (left and right images swapped)."""
    z = rig.osk_to_left.apply(np.asarray(pg.marks_osk, float))[:, 2]
    return bool(np.isfinite(z).any() and np.nanmedian(z) < 0)


def _measure_all(poses, design, rig, params: Params, images: dict[str, dict[str, str]], secants=None
                 ) -> tuple[dict[str, PoseGzu], dict[str, str], dict[str, MarksTest], list[CheckRec]]:
    """Per pose: the GZU measurement of the usable poses, the reason of the dropped ones, the
    marks' χ² test of the measured ones (its bound scaled by the session's median, see
    :func:`~pipeline.photogrammetry.marks_chi2.marks_scale`), and each pose's checks
    (:func:`~pipeline.photogrammetry.slot_checks.pose_checks`: a pose that misses one is set aside)."""
    measured: dict[str, PoseGzu] = {}
    dropped: dict[str, str] = {}
    tests: dict[str, MarksTest] = {}
    problems: dict[str, str] = {}
    gauged: dict[str, PoseGzu] = {}
    first = {pm.name: pose_problem(pm, design, rig) for pm in poses}
    for pm in poses:
        if first[pm.name] is None:
            gauged[pm.name] = measure_pose(pm, design, rig)
    # the marks' χ² tests of the poses that triangulate, their rig part projected together
    finite = [(pm, g) for pm in poses if (g := gauged.get(pm.name)) is not None and np.all(np.isfinite(g.gzu_osk))]
    tests.update({pm.name: mt for (pm, _), mt in zip(finite, marks_tests(finite, design, rig, secants))})
    for pm in poses:
        why = first[pm.name]
        if why is None:
            pg = gauged[pm.name]
            why = pose_inconsistency(pg, params.max_fit_rms_mm, params.max_gap_px)
            if why is not None and _behind(pg, rig):
                why += " (the marks triangulate behind the cameras: left and right images swapped?)"
            if why is None:
                measured[pm.name] = pg
        else:
            problems[pm.name] = why
        if why is not None:
            dropped[pm.name] = why
    scale = marks_scale([tests[n] for n in measured]) if params.marks_chi2_level < 1 else 1.0
    chi2_why: dict[str, str] = {}
    if params.marks_chi2_level < 1:
        for n in list(measured):
            why = marks_rejection(tests[n], params.marks_chi2_level, scale)
            if why is not None:
                dropped[n] = chi2_why[n] = why
                del measured[n]
    checks: list[CheckRec] = []
    for pm in poses:
        g, mt = gauged.get(pm.name), tests.get(pm.name)
        checks += pose_checks(
            pm.name, [images[pm.name]["left"], images[pm.name]["right"]], problems.get(pm.name),
            None if g is None else g.fit_rms_mm, None if g is None else float(np.max(g.gap_px)),
            params.max_fit_rms_mm, params.max_gap_px, None if mt is None or params.marks_chi2_level >= 1 else mt.chi2,
            None if mt is None else chi2_bound(mt.dof, params.marks_chi2_level, scale), chi2_why.get(pm.name),
            behind=g is not None and _behind(g, rig))
    return measured, dropped, tests, checks


def _rig_jacobian(poses, design, base: RegistrationFit, covs: np.ndarray, params: Params,
                  rig_cov: np.ndarray, secants) -> np.ndarray:
    """G = d reg_state / d rig_state (8, 30): the poses remeasured and the fit redone (same
    weights) with the rig moved by ±σ of each rig-state component (``secants``:
    :func:`~pipeline.photogrammetry.marks_chi2.rig_secants` of those steps)."""
    steps = sigma_steps(rig_cov)
    G = np.zeros((len(REG_STATE_NAMES), len(RIG_STATE_NAMES)))
    cmds = [pm.command for pm in poses]
    rays: dict = {}             # each camera's rays of the poses' marks, per interior orientation
    for k, (h, ends) in enumerate(zip(steps, secants)):
        if ends is None:
            continue
        fits = [fit_state(gzu_of_poses(poses, design, r2, rays), covs, cmds, base, params.arm_sigma_mm)
                for r2 in ends]
        G[:, k] = state_difference(fits[0], fits[1]) / (2 * h)
    return G


def run(ctx: StageContext) -> StageResult:
    """Register the arm: per-pose GZU centres in OSK, then OSK → OSKM (+ radial error)."""
    with blas_threads(1):       # small dense solves: a BLAS thread pool only spins (workers.blas_threads)
        return _run(ctx)


def _run(ctx: StageContext) -> StageResult:
    """Register the arm: per-pose GZU centres in OSK, then OSK → OSKM (+ radial error)."""
    seed_opencv(ctx.seed)
    m = ctx.session.manifest
    params: Params = ctx.params
    rig = load_rig(ctx.inputs["orientation"])
    det = read_json(ctx.inputs["detections"], "detections.json").get("images", {})
    csv_of = {rel: e["marks_csv"] for rel, e in det.items() if isinstance(e, dict) and e.get("marks_csv")}
    design = design_from_manifest(m.manipulator)
    images = ctx.session.registration_images()
    poses = load_pose_marks(ctx.inputs["marks"], m.registration.poses, images, csv_of)
    rig_cov = rig_state_covariance(rig)
    # the rig moved by ±1σ of each state component, once for every pose's χ² test and for G
    secants = None if rig_cov is None else rig_secants(rig, sigma_steps(rig_cov))
    used, dropped, tests, checks = _measure_all(poses, design, rig, params, images, secants)
    def dropped_line(n: str) -> str:
        return f"registration pose {n} dropped ({images[n]['left']}, {images[n]['right']} set aside): {dropped[n]}"

    warnings = [dropped_line(n) for n in dropped]
    if len(used) < MIN_POSES:
        detail = "; ".join(f"{n}: {why}" for n, why in dropped.items())
        raise StageFailure("registration.poses",
                           f"only {len(used)} usable registration poses (at least {MIN_POSES} needed): {detail}")
    use = [pm for pm in poses if pm.name in used]
    # one pose whose GZU alone does not follow its command (its command mistyped) is set aside, as a
    # pose whose marks do not fit (its sigma0 alone would refuse the registration)
    pf = fit_setting_aside(np.array([used[pm.name].gzu_osk for pm in use]), np.array([used[pm.name].cov for pm in use]),
                           [pm.command for pm in use], settings(FitOptions, params),
                           lambda f: fit_sigma0(f.sigma0, f.dof).result == "fail", sigma0_warn_level, MIN_POSES)
    if pf.set_aside is not None:
        name = use[pf.set_aside[0]].name
        dropped[name] = (f"its GZU centre does not follow its command as the other poses' do (sigma0 "
                         f"{pf.set_aside[1]:.1f} with it, {pf.set_aside[2]:.1f} without): is its command in "
                         "session.yaml (registration.poses) right?")
        del used[name]
        warnings.append(dropped_line(name))
    use = [use[i] for i in pf.kept]
    cmds = [pm.command for pm in use]
    C = np.array([used[pm.name].cov for pm in use])
    choice, fit = pf.choice, pf.fit
    checks += enforce([gzu_residual(fit.residuals, [pm.name for pm in use], params.max_residual_mm),
                       radial_miss([c.r_mm for c in cmds], fit.r_scale, fit.dr_mm, [pm.name for pm in use],
                                   params.max_radial_miss_mm),
                       fit_sigma0(fit.sigma0, fit.dof, residuals_mm=np.linalg.norm(fit.residuals, axis=1),
                                  poses=[pm.name for pm in use])])
    said = warnings_of(checks)       # (the sigma0 check's warning says the residuals exceed their σ)
    warnings += said
    if fit.variance_factor > 1 and not any("register_arm.fit_sigma0" in w for w in said):
        warnings.append(f"registration residuals exceed the detection σ (sigma0 {fit.sigma0:.2f}); "
                        "covariance scaled by sigma0²")

    if rig_cov is not None:
        assert secants is not None
        G = _rig_jacobian(use, design, fit, C, params, rig_cov, secants)
        state_cov = fit.state_cov + fit.fixed_cov + G @ rig_cov @ G.T
    else:
        G = None
        state_cov = fit.state_cov + fit.fixed_cov
        warnings.append("orientation.json has no rig_covariance: the registration covariance "
                        "omits the orientation's uncertainty")

    sig = np.sqrt(np.clip(np.diag(state_cov), 0, None))
    rv = fit.osk_to_oskm.rotvec()
    values = list(np.degrees(rv)) + list(fit.osk_to_oskm.t) + [fit.r_scale, fit.dr_mm]
    sigmas = list(np.degrees(sig[:3])) + list(sig[3:])
    pnames = ["osk_to_oskm.rx_deg", "osk_to_oskm.ry_deg", "osk_to_oskm.rz_deg",
              "osk_to_oskm.tx_mm", "osk_to_oskm.ty_mm", "osk_to_oskm.tz_mm", "r_scale", "dr_mm"]
    realized = realized_gzu(cmds, fit.r_scale, fit.dr_mm)
    res_by = {pm.name: fit.residuals[k] for k, pm in enumerate(use)}
    real_by = {pm.name: realized[k] for k, pm in enumerate(use)}
    pose_rows = []
    for pm in poses:
        row = {"name": pm.name, "command": pm.command.to_json(), "used": pm.name in used,
               "gzu_oskm_commanded": command_to_oskm(pm.command)}
        if pm.name in used:
            pg = used[pm.name]
            r = res_by[pm.name]
            row.update(gzu_osk=pg.gzu_osk, gzu_osk_cov=pg.cov, gzu_oskm_realized=real_by[pm.name],
                       residual_mm={"xyz": r, "norm": float(np.linalg.norm(r))},
                       marks_fit_rms_mm=pg.fit_rms_mm, marks_gap_px=pg.gap_px)
        else:
            row["reason"] = dropped[pm.name]
        if pm.name in tests and np.isfinite(tests[pm.name].chi2):
            mt = tests[pm.name]
            row.update(marks_chi2=mt.chi2, marks_chi2_dof=mt.dof, marks_suspect=mt.worst_mark)
        pose_rows.append(row)
    kin = {"r_scale": fit.r_scale, "dr_mm": fit.dr_mm,
           "sigma_r_scale": float(sig[6]), "sigma_dr_mm": float(sig[7]),
           "estimated": {"r_scale": choice.r_scale, "dr_mm": choice.dr_mm},
           "reason": dict(choice.reasons)}
    norms = np.linalg.norm(fit.residuals, axis=1)
    rms = float(np.sqrt(np.mean(norms ** 2)))
    cov_block = {"names": list(REG_STATE_NAMES), "matrix": state_cov}
    out = {
        "osk_to_oskm": fit.osk_to_oskm.to_json(),
        "parameters": [{"name": n, "value": float(v), "sigma": float(s)} for n, v, s in zip(pnames, values, sigmas)],
        "covariance": cov_block,
        "state_covariance": cov_block,
        "state_covariance_marks": {"names": list(REG_STATE_NAMES), "matrix": fit.state_cov},
        "state_covariance_fixed": {"names": list(REG_STATE_NAMES), "matrix": fit.fixed_cov},
        "kinematic_error": kin,
        "poses": pose_rows,
        "rms_mm": rms,
        "sigma0": fit.sigma0,
        "dof": fit.dof,
        "variance_factor": fit.variance_factor,
        "n_poses_used": len(used),
        "checks": checks,
    }
    if G is not None:
        out["rig_jacobian"] = {"rows": list(REG_STATE_NAMES), "cols": list(RIG_STATE_NAMES), "matrix": G}
    write_artifact(ctx.outputs["registration"], Registration.build(out, ctx.session.id))
    metrics = {"rms_mm": rms, "max_residual_mm": float(norms.max()), "sigma0": fit.sigma0,
               "n_poses_used": float(len(used)), "n_poses_dropped": float(len(dropped)),
               "sigma_rot_deg": float(np.degrees(np.linalg.norm(sig[:3]))),
               "sigma_t_mm": float(np.linalg.norm(sig[3:6])),
               "r_scale": fit.r_scale, "dr_mm": fit.dr_mm,
               "sigma_r_scale": float(sig[6]), "sigma_dr_mm": float(sig[7]),
               "r_scale_estimated": float(choice.r_scale), "dr_estimated": float(choice.dr_mm)}
    ctx.log.info("register_arm: %d poses, RMS %.2f mm, r_scale %.5f, dr %.2f mm", len(used), rms,
                 fit.r_scale, fit.dr_mm)
    return StageResult(metrics=metrics, details={"kinematic_error": kin, "dropped": dropped},
                       warnings=warnings)


if __name__ == "__main__":
    from pipeline.cli import stage_main

    stage_main("register_arm")
