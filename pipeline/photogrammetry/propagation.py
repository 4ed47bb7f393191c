"""Covariance propagation by numerical Jacobians, shared by the registration, target and
LAZMA stages.

The chain that turns image measurements into OSKM positions has three random inputs:

* the rig state (:data:`pipeline.photogrammetry.rig.RIG_STATE_NAMES`, covariance ``C_rig`` from
  ``orientation.json: rig_covariance``),
* the registration state (:data:`pipeline.photogrammetry.rig.REG_STATE_NAMES`), which is itself a function
  of the rig (the arm marks are triangulated with it) plus the arm-mark detection noise:
  ``reg = reg0 + G δrig + δreg_marks``, ``G`` = ``registration.json: rig_jacobian``,
  ``Cov(δreg_marks)`` = ``registration.json: state_covariance_marks``,
* the pixel measurements of the stage itself (picks, matched features).

A common error of the cameras' pose in OSK moves the triangulated marks and the targets
alike, and the registration absorbs it; propagating the rig and registration covariances
as if they were independent would count it twice. :func:`chain_covariance` keeps the
correlation by perturbing the rig and the registration together (``δreg = G δrig``).

References
----------
.. [1] Voronkov, Nikitin, Prokhorova, Elyashev (2018), Sovremennye problemy distantsionnogo
   zondirovaniya Zemli iz kosmosa 15(6), 180–187, DOI 10.21046/2070-7401-2018-15-6-180-187
   (IKI RAS: stereo photogrammetry of the Luna-Glob sampling arm's working area).
   Used here: The accuracy figures of the target and LAZMA chain, here with propagated covariances.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from pipeline.common.errors import InputFileError
from pipeline.photogrammetry.rig import (
    REG_STATE_NAMES,
    RIG_STATE_NAMES,
    Registration,
    Rig,
    perturb_registration,
    perturb_rig,
    registration_state_covariance,
    rig_state_covariance,
)


def numerical_jacobian(f: Callable[[np.ndarray], np.ndarray], x0: np.ndarray,
                       steps: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Central-difference Jacobian of ``f`` at ``x0``.

    Parameters
    ----------
    f : callable (P,) → (M,)
    x0 : (P,) array
    steps : (P,) array
        Step per parameter (same units); a zero step leaves that column zero (a parameter
        with no variance needs no derivative).

    Returns
    -------
    y0 : (M,) array
        ``f(x0)``.
    J : (M, P) array
    """
    x0 = np.asarray(x0, float)
    y0 = np.asarray(f(x0), float).ravel()
    J = np.zeros((y0.size, x0.size))
    for k, h in enumerate(np.asarray(steps, float)):
        if h <= 0:
            continue
        e = np.zeros_like(x0)
        e[k] = h
        J[:, k] = (np.asarray(f(x0 + e), float).ravel() - np.asarray(f(x0 - e), float).ravel()) / (2 * h)
    return y0, J


def sigma_steps(cov: np.ndarray, fraction: float = 1.0) -> np.ndarray:
    """Finite-difference steps: ``fraction`` × the standard deviation of each parameter.

    A one-σ secant averages the Jacobian over the range the errors actually span (an
    unscented-style linearisation); parameters with zero variance get a zero step."""
    d = np.clip(np.diag(np.asarray(cov, float)), 0.0, None)
    return fraction * np.sqrt(d)


# --------------------------------------------------------------------------- chain state


@dataclass(frozen=True)
class ChainState:
    """The random state of the orientation + registration chain, as the downstream stages
    see it.

    Attributes
    ----------
    rig_cov : (30, 30) array or None
        Rig-state covariance (None when ``orient`` wrote none).
    reg_cov : (8, 8) array or None
        Registration-state covariance *not explained by the rig* (arm-mark noise) when
        ``rig_jacobian`` is known, else the whole registration covariance.
    rig_jacobian : (8, 30) array or None
        ``G = d reg_state / d rig_state`` (the registration refitted with a perturbed rig).
    reg_fixed_cov : (8, 8) array or None
        The part of ``reg_cov`` due to the prior σ of fixed radial terms
        (``registration.json: state_covariance_fixed``), kept apart for reporting.
    """

    rig_cov: np.ndarray | None
    reg_cov: np.ndarray | None
    rig_jacobian: np.ndarray | None
    reg_fixed_cov: np.ndarray | None = None

    @property
    def correlated(self) -> bool:
        return self.rig_cov is not None and self.rig_jacobian is not None


def chain_state(rig: Rig, reg: Registration) -> ChainState:
    """Read the chain's covariances from the loaded orientation and registration.

    Raises
    ------
    InputFileError
        ``registration.json: rig_jacobian`` or ``state_covariance_marks`` malformed.
    """
    rig_cov = rig_state_covariance(rig)
    raw = reg.raw or {}
    G = None
    reg_cov = registration_state_covariance(reg)
    fixed = None
    if "state_covariance_fixed" in raw:
        try:
            fixed = np.asarray(raw["state_covariance_fixed"]["matrix"], float).reshape(8, 8)
        except (KeyError, TypeError, ValueError) as exc:
            raise InputFileError("registration.json: state_covariance_fixed", f"malformed ({exc})") from None
    if "rig_jacobian" in raw and "state_covariance_marks" in raw:
        rj, cm = raw["rig_jacobian"], raw["state_covariance_marks"]
        try:
            if tuple(rj["rows"]) != REG_STATE_NAMES or tuple(rj["cols"]) != RIG_STATE_NAMES:
                raise ValueError("rows/cols differ from REG_STATE_NAMES/RIG_STATE_NAMES")
            G = np.asarray(rj["matrix"], float).reshape(len(REG_STATE_NAMES), len(RIG_STATE_NAMES))
            if tuple(cm["names"]) != REG_STATE_NAMES:
                raise ValueError("state_covariance_marks names differ from REG_STATE_NAMES")
            cmarks = np.asarray(cm["matrix"], float).reshape(len(REG_STATE_NAMES), len(REG_STATE_NAMES))
        except (KeyError, TypeError, ValueError) as exc:
            raise InputFileError("registration.json: rig_jacobian", f"malformed ({exc})") from None
        if rig_cov is not None:
            reg_cov = cmarks + (fixed if fixed is not None else 0.0)
        else:
            G = None
    return ChainState(rig_cov, reg_cov, G, fixed)


@dataclass(frozen=True)
class ChainCovariance:
    """Covariance of a chain output, split by source.

    Attributes
    ----------
    rig, reg, meas : (M, M) arrays
        Contributions of the rig (including its effect through the registration when the
        two are correlated), of the registration (arm-mark noise and the prior of fixed
        radial terms), and of the stage's measurements.
    meas_jacobian : (M, Q) array
        ``d output / d measurements`` (to split the measurement part by source).
    """

    rig: np.ndarray
    reg: np.ndarray
    meas: np.ndarray
    meas_jacobian: np.ndarray
    reg_fixed: np.ndarray | None = None
    """The part of ``reg`` due to the prior σ of fixed radial terms."""

    @property
    def total(self) -> np.ndarray:
        return self.rig + self.reg + self.meas

    @property
    def chain(self) -> np.ndarray:
        """Rig + registration part (what a rerun with perturbed detections varies)."""
        return self.rig + self.reg


def chain_covariance(f: Callable[[Rig, Registration, np.ndarray], np.ndarray], rig: Rig,
                     reg: Registration, meas: np.ndarray, meas_cov: np.ndarray,
                     state: ChainState, fraction: float = 1.0,
                     meas_steps: np.ndarray | None = None) -> tuple[np.ndarray, ChainCovariance]:
    """Propagate the chain's covariances into ``f(rig, reg, meas)``.

    Parameters
    ----------
    f : callable (Rig, Registration, (Q,) measurements) → (M,) output
    rig, reg : the estimates
    meas : (Q,) array
        The stage's measurements (e.g. pixel coordinates), at their estimates.
    meas_cov : (Q, Q) array
        Their covariance.
    meas_steps : (Q,) array, optional
        Finite-difference steps of the measurements (default: ``fraction`` × their σ).
    state : ChainState
    fraction : float
        Finite-difference step in units of each parameter's σ.

    Returns
    -------
    y0 : (M,) array
        ``f(rig, reg, meas)``.
    cov : ChainCovariance
    """
    meas = np.asarray(meas, float)
    steps = sigma_steps(meas_cov, fraction) if meas_steps is None else np.asarray(meas_steps, float)
    y0, Jm = numerical_jacobian(lambda m: f(rig, reg, m), meas, steps)
    M = y0.size
    c_meas = Jm @ meas_cov @ Jm.T
    c_rig = np.zeros((M, M))
    c_reg = np.zeros((M, M))
    c_fix = np.zeros((M, M))
    if state.rig_cov is not None:
        G = state.rig_jacobian

        def f_rig(d: np.ndarray) -> np.ndarray:
            r2 = perturb_rig(rig, d)
            g2 = perturb_registration(reg, G @ d) if G is not None else reg
            return f(r2, g2, meas)

        _, Jr = numerical_jacobian(f_rig, np.zeros(len(RIG_STATE_NAMES)), sigma_steps(state.rig_cov, fraction))
        c_rig = Jr @ state.rig_cov @ Jr.T
    if state.reg_cov is not None:
        _, Jg = numerical_jacobian(lambda d: f(rig, perturb_registration(reg, d), meas),
                                   np.zeros(len(REG_STATE_NAMES)), sigma_steps(state.reg_cov, fraction))
        c_reg = Jg @ state.reg_cov @ Jg.T
        if state.reg_fixed_cov is not None:
            c_fix = Jg @ state.reg_fixed_cov @ Jg.T
    return y0, ChainCovariance(c_rig, c_reg, c_meas, Jm, c_fix)


def radius_sigma(cov: np.ndarray) -> float:
    """RMS radius ``sqrt(trace(cov))`` of an error with covariance ``cov`` (mm)."""
    return float(np.sqrt(max(0.0, float(np.trace(np.asarray(cov, float))))))


def chain_variances(f: Callable[[Rig, Registration], np.ndarray], rig: Rig, reg: Registration,
                    state: ChainState, fraction: float = 1.0) -> np.ndarray:
    """The diagonal of the rig + registration covariance of ``f(rig, reg)`` (M,), without the
    (M, M) matrix :func:`chain_covariance` builds: the same Jacobians and steps, so the same
    variances, for outputs of many points at once (a map over every DEM cell).

    Parameters
    ----------
    f : callable (Rig, Registration) → (M,) output
    rig, reg : the estimates
    state : ChainState
    fraction : float
        Finite-difference step in units of each parameter's σ.

    Returns
    -------
    (M,) array
        Variance of each output, in its unit squared.
    """
    y0 = np.asarray(f(rig, reg), float).ravel()
    var = np.zeros(y0.size)
    if state.rig_cov is not None:
        G = state.rig_jacobian

        def f_rig(d: np.ndarray) -> np.ndarray:
            return f(perturb_rig(rig, d), perturb_registration(reg, G @ d) if G is not None else reg)

        Jr = _jacobian_rows(f_rig, np.zeros(len(RIG_STATE_NAMES)), sigma_steps(state.rig_cov, fraction), y0.size)
        var += np.sum((state.rig_cov @ Jr) * Jr, axis=0)
    if state.reg_cov is not None:
        Jg = _jacobian_rows(lambda d: f(rig, perturb_registration(reg, d)), np.zeros(len(REG_STATE_NAMES)),
                            sigma_steps(state.reg_cov, fraction), y0.size)
        var += np.sum((state.reg_cov @ Jg) * Jg, axis=0)
    return var


def _jacobian_rows(f: Callable[[np.ndarray], np.ndarray], x0: np.ndarray, steps: np.ndarray, m: int) -> np.ndarray:
    """:func:`numerical_jacobian`'s J transposed (P, M), built by rows (a parameter's column of a
    Jacobian over 10⁵ map outputs is a strided write; the map's variances ``Σ_jk J_ij C_jk J_ik``
    then come from one (P, P) × (P, M) product, issue 22)."""
    JT = np.zeros((x0.size, m))
    for k, h in enumerate(np.asarray(steps, float)):
        if h <= 0:
            continue
        e = np.zeros_like(x0)
        e[k] = h
        np.subtract(np.asarray(f(x0 + e), float).ravel(), np.asarray(f(x0 - e), float).ravel(), out=JT[k])
        JT[k] /= 2 * h
    return JT
