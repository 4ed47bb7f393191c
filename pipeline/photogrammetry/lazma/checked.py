"""The alignment with every consistency check of ``align_lazma`` (issue 20), the checks that need
no alignment on a thread beside it (issue 22: their image work releases the GIL, so they take
the second core).

Order of the verdict, as when the checks ran one after another: a failed check that needs no
alignment (``images_differ``, ``control_marks``, ``same_view``) is the error whatever the
alignment made of the images (it stops the alignment at its next step); then the alignment's own
refusals; then the checks of its result (``reference_marks``, ``reference_roi``, the methods'
agreement, ``control_position``, ``gzu_order``). :func:`pipeline.photogrammetry.checks.enforce`
raises the first failed one; the methods' comparisons warn only (their differences are in the σ).
"""

from __future__ import annotations

import threading
from collections.abc import Callable, Mapping, Sequence
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike

from pipeline.artifacts.base import CheckRec
from pipeline.photogrammetry.checks import enforce
from pipeline.photogrammetry.kinematics import Command
from pipeline.photogrammetry.propagation import chain_state
from pipeline.photogrammetry.rig import Registration, Rig

from .consistency import ArmMarks, MarksSeen, checks_after, checks_before, control_position, gzu_order, same_view_check
from .marks import MarkSet
from .silhouette import image_noise
from .solve import AlignOptions, LazmaSolution, align_gzu, lazma_search

__all__ = ["ABSOLUTE_CHECKS", "LazmaInputs", "align_checked", "command_confirmed"]


ABSOLUTE_CHECKS = ("align_lazma.control_marks", "align_lazma.control_position")
"""The checks that place the GZU absolutely in the control image (against ``control_command``),
in the order of preference: the arm marks (σ: the registration's), else the registration images'
top faces."""


def command_confirmed(checks: Sequence[CheckRec]) -> tuple[str, float] | None:
    """The absolute position check that decided and its refusal level (mm): how far
    ``control_command`` may be from the command the control image was taken at and pass (the
    alignment measures the GZU's motion, not where it is; the final command carries such an
    error whole). None when no such check was made (skipped)."""
    made = {c.name: c for c in checks if c.name in ABSOLUTE_CHECKS and c.measured is not None
            and c.threshold is not None and c.result in ("pass", "warn") and c.sense == "at_most"}
    for name in ABSOLUTE_CHECKS:
        if name in made:
            return name, float(made[name].threshold or 0.0)
    return None


@dataclass(frozen=True)
class LazmaInputs:
    """What ``align_lazma`` reads, for :func:`align_checked`.

    Attributes
    ----------
    ref, ctl : (H, W) float arrays
        The reference and the control left image, [0, 1].
    files : (2,) sequence of str
        Their session-relative paths (named in every refusal).
    identical : bool
        The two files hold the same bytes.
    background : callable → (H, W) float array or None
        The survey's left image (the same fixed camera, arm stowed), read when first needed;
        None when absent.
    background_file : str
        Its session-relative path.
    registration_left : mapping pose → str
        The registration poses' left images that exist (``control_position``'s templates).
    read : callable str → (H, W) float array
        Reads one of them.
    """

    ref: np.ndarray
    ctl: np.ndarray
    files: Sequence[str]
    identical: bool
    background: Callable[[], np.ndarray | None]
    background_file: str
    registration_left: Mapping[str, str]
    read: Callable[[str], np.ndarray]


def align_checked(inp: LazmaInputs, control: Command, rig: Rig, reg: Registration, gzu_center_pskm: ArrayLike,
                  gzu_top_pskm: ArrayLike, roi_px: ArrayLike | None, arm: ArmMarks, opts: AlignOptions,
                  seed: int) -> tuple[LazmaSolution, list[CheckRec]]:
    """Align the GZU (:func:`.solve.align_gzu`) and make every check of the inputs and the result.

    Parameters
    ----------
    inp : LazmaInputs
    control : Command
        ``lazma.control_command`` (deg, mm).
    rig, reg : Rig, Registration
        The adjusted orientation and the arm registration.
    gzu_center_pskm, gzu_top_pskm : (3,) array_like
        The GZU's centre and top-face centre in PSKM, mm.
    roi_px : (4,) array_like or None
        ``lazma.gzu_roi_px`` (the GZU's box in the reference image), when given.
    arm : ArmMarks
        The arm marks of the manifest.
    opts : AlignOptions
    seed : int
        The alignment's RANSAC seed.

    Returns
    -------
    LazmaSolution, list of CheckRec
        The alignment and every check record (passed or warnings; a failed one is raised).

    Raises
    ------
    StageFailure
        The first failed check (naming both images and the evidence), or the alignment's own
        refusal.
    """
    ref, ctl, files = inp.ref, inp.ctl, list(inp.files)
    search = lazma_search(ref.shape, control, rig, reg, gzu_center_pskm, gzu_top_pskm, opts)
    raw = reg.raw or {}
    res = [p["residual_mm"]["norm"] for p in raw.get("poses", []) if p.get("used") and p.get("residual_mm")]
    stop = threading.Event()

    def before() -> tuple[list[CheckRec], MarksSeen, list[float]]:
        """The checks that need no alignment (their records, the marks seen, each image's noise);
        a failed one stops the alignment (``stop``: its result is not needed then)."""
        try:
            recs, seen = checks_before(ref, ctl, inp.identical, search, control, rig, reg, res, raw.get("rms_mm"),
                                       gzu_center_pskm, arm, opts.patch_mm, files)
            if any(c.result == "fail" for c in recs):
                stop.set()
                return recs, seen, []     # the first failure is the error: same_view is not needed
            bg = inp.background()
            # each image's noise once: same_view and gzu_order both use it
            noise = [image_noise(ref), image_noise(ctl)] + ([image_noise(bg)] if bg is not None else [])
            recs.append(same_view_check(ref, ctl, bg, files, inp.background_file,
                                        noise if bg is not None and bg.shape == ref.shape else None))
        except BaseException:
            stop.set()
            raise
        if any(c.result == "fail" for c in recs):
            stop.set()
        return recs, seen, noise

    with ThreadPoolExecutor(1, thread_name_prefix="align_lazma-checks") as pool:
        pending = pool.submit(before)
        try:
            sol = align_gzu(ref, ctl, control, rig, reg, chain_state(rig, reg), gzu_center_pskm, gzu_top_pskm,
                            roi_px, opts, seed, search, MarkSet.of(arm), (files[0], files[1]), stop)
        except BaseException:
            enforce(pending.result()[0])
            raise
        first, seen, noise = pending.result()
    enforce(first)
    return sol, enforce(first + checks_after(sol, seen, rig, reg, roi_px, opts.patch_mm, files)
                        + [control_position(sol, ctl, control, seen, rig, reg, gzu_center_pskm, gzu_top_pskm,
                                            inp.registration_left, inp.read, files),
                           gzu_order(sol, ref, ctl, None, seen, rig, reg, files,
                                     f"{inp.background_file} not found", noise[:2])]
                        + list(sol.body.get("checks", [])))
