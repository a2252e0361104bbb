"""Contractility: the muscle's active tension per element from the systolic motion, with E known.

In the systolic window (ED the reference, frames k = 0 .. ES) each frame is in equilibrium
(quasi-static, as in ``static``) under the cavity pressure and the muscle's active tension along the
circumferential fibres (``stages.fem.active``):

    K(E) U_k = dp_k R + s_k F a,

dp_k the pressure's rise from ED (kPa), R the unit pressure load, F (n_dofs, Ne) the unit active loads,
a (Ne,) the tensions (kPa at ES) and s_k the twitch, normalised to 1 at ES. E comes from the filling
window (or a prior) and is fixed here, so the model is linear in a: on the free body (rigid motion
removed, as in ``static``'s pressure mode) y_k - dp_k u_p = s_k A a + noise, with u_p = K^+ R and
A = K^+ F from the one factorisation of K(E).

The twitch is measured, not assumed: the active part of the motion y_k - dp_k u_p projected onto the
response w = A 1 of a uniform tension is s_k <w, A a> / <w, w> for any tension pattern a, so its ratio
to the ES frame's is s_k exactly on noise-free data, and on noisy data it averages over the whole wall.

The identifiers, on y_k^a = s_k A a (prior a ~ N(a_bar 1, (prior_std a_bar)^2 C), a_bar the uniform
tension that fits best, C the spatial correlation of ``static.spatial_prior_precision``):

* LS: the output error over all frames with the prior, one linear solve (the problem is linear).
* EKF: the information filter, Lambda_k = Lambda_{k-1} + s_k^2 A^T A / r, r = sigma^2 (1 + process_std^2).
* NPFSI: the same with the H-infinity gain 1 - error_weight / gamma^2 and its existence check.
* FSDI: the equation error K U_k - dp_k R = s_k F a, Sigma_k = Sigma_{k-1} + (1 - gamma^-2) s_k^2 F^T F.

An image tracker sees the motion across the wall and little of it along an untagged wall (``aperture``): the
output-error identifiers weigh each node's along-wall component by ``along_wall_std_ratio``. Then
the frames are mixed so that they err independently (``temporal_noise``: an image tracker errs afresh
each frame, a velocity or sequence tracker accumulates its error along the path; read as independent, a
random walk's frames repeat each other's error and the tensions fit it). The model stays linear: the mixed
data are (M s)_k A a. A fit whose misfit exceeds twice the estimated noise is identified again at its misfit,
as the stiffness is (``static.MISFIT_LIMIT``). A muscle only pulls: the tensions are kept >= 0 (each filter
update projected, LS's solve bounded), as the moduli are kept within their bounds.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.linalg as la

from elastomap.stages.fem.active import active_tension_matrix, ring_center
from elastomap.stages.fem.assembly import ElasticModel, pressure_load
from elastomap.stages.fem.mesh import boundary_edges, edges_within
from elastomap.stages.identify.aperture import wall_frame_weights
from elastomap.stages.identify.priors import error_std
from elastomap.stages.identify.static import (
    MISFIT_LIMIT,
    StaticModel,
    StaticProblem,
    displacement_noise_std,
    gram,
    measured_rows,
    spatial_prior_precision,
)
from elastomap.stages.identify.temporal_noise import whitening_in_time
from elastomap.stages.wall_settings import WallSettings

METHODS = ("ls", "ekf", "npfsi", "fsdi")


class NoContraction(ValueError):
    """The systolic window's motion shows no contraction to identify (the message says what to check)."""


@dataclass(frozen=True)
class ContractilityResult:
    """tension (Ne,) kPa at ES in the units of the pressure (relative when it is nominal); std (Ne,) or
    None; twitch (T,) the measured s_k (1 at the window's last frame, ES); diagnostics (dict)."""

    method: str
    tension: np.ndarray
    std: np.ndarray | None
    twitch: np.ndarray
    diagnostics: dict


def identify_contractility(method: str, model: ElasticModel, E: np.ndarray, U: np.ndarray, pressure_rise_kpa: np.ndarray,
                           settings: WallSettings, *, along_wall_std_ratio: float = 1.0,
                           progress=None) -> ContractilityResult:
    """Active tension per element from the systolic window (module docstring).

    Parameters
    ----------
    model : ElasticModel on a mesh with ``endo`` (mm)
    E : ndarray, shape (Ne,), kPa (from the filling window)
    U : ndarray, shape (T, n_dofs), mm, relative to ED (frame 0); the last frame is ES
    pressure_rise_kpa : ndarray, shape (T,): the cavity pressure minus its value at ED
    settings : WallSettings (prior_std, prior_length, gamma, error_weight, process_std, passes, model_error)
    along_wall_std_ratio : the along-wall displacement's error std over the across-wall one (``aperture``: 1 for
        phase-contrast velocity; an image tracker's from the reference frame's structure tensor); the output-error
        identifiers weigh the two components by it (FSDI's equation error is in forces: not weighed)
    """
    if method not in METHODS:
        raise ValueError(f"method must be one of {', '.join(METHODS)}, got {method!r}")
    U = np.asarray(U, dtype=np.float64)
    dp = np.asarray(pressure_rise_kpa, dtype=np.float64)
    if len(U) < 3 or dp.shape != (len(U),):
        raise ValueError(f"the systolic window needs >= 3 frames (ED .. ES) and one pressure per frame, got {len(U)} "
                         f"frames and {dp.shape} pressures")
    mesh = model.mesh
    unit_pressure = pressure_load(mesh, edges_within(boundary_edges(mesh), mesh.boundary["endo"]), 1.0)
    problem = StaticProblem(model, U, loads=dp[:, None] * unit_pressure[None, :])
    solver = StaticModel(problem, E)
    F = active_tension_matrix(mesh)
    A = solver.solve(F.toarray())  # (n_dofs, Ne): the free body's response to each element's unit tension
    measured = measured_rows(problem)
    y = measured - dp[:, None] * solver.solve(unit_pressure)[None, :]  # the active part, (T, n_dofs)
    w = A.sum(axis=1)
    projection = y @ w / (w @ w)
    if not projection[-1] > 0:
        raise NoContraction("no contraction seen in the systolic window: the wall's motion at ES is not inwards beyond "
                         "what the pressure explains (check the phases in segment/phases.json and the tracking)")
    twitch = projection / projection[-1]
    frames = np.arange(1, len(U))
    a_bar = float(twitch[frames] @ projection[frames] / (twitch[frames] @ twitch[frames]))
    if along_wall_std_ratio != 1.0 and method != "fsdi":
        # Each node's displacement in the wall's frame, the along-wall part scaled to the across-wall part's error.
        weights = wall_frame_weights(mesh.nodes, ring_center(mesh), along_wall_std_ratio)
        y, A, measured = (weights @ y.T).T, weights @ A, (weights @ measured.T).T
    # The tracking error's course in time (``temporal_noise``): the frames mixed so that they err independently.
    courses = np.column_stack([dp, twitch])[frames]
    M, temporal = whitening_in_time(measured[frames], courses, frames)
    data = _WhitenedData(M @ y[frames], M @ twitch[frames],
                         M @ equation_rows(problem, E)[frames] if method == "fsdi" else None)
    sigma = displacement_noise_std(problem, settings, courses=M @ courses, series=M @ measured[frames])
    prior = (settings.prior_std * a_bar) ** -2 * spatial_prior_precision(mesh.centroids(), settings.prior_length)
    a0 = np.full(mesh.n_elements, a_bar)
    diagnostics = {"noise_std": sigma, "uniform_tension": a_bar, "diverged": False, "reason": "", **temporal,
                   "along_wall_std_ratio": along_wall_std_ratio if method != "fsdi" else 1.0}
    estimate = _estimate(method, A, F, data, sigma, prior, a0, settings, progress)
    misfit = float(np.sqrt(np.mean((data.y - np.outer(data.twitch, A @ estimate.tension)) ** 2)))
    if not estimate.reason and settings.measurement_std is None and misfit > MISFIT_LIMIT * sigma:
        # As for the stiffness (``wall.identify_wall``): a fit far outside the noise it estimated is identified
        # again at its own misfit, so that the prior, not the tracking error, shapes what the data cannot decide
        # (a noise the user states is kept).
        diagnostics.update(noise_std_assumed_first=sigma, misfit_first=misfit, noise_std=misfit)
        estimate = _estimate(method, A, F, data, misfit, prior, a0, settings, progress)
    tension, information = estimate.tension, estimate.information
    if estimate.reason:
        diagnostics.update(diverged=True, reason=estimate.reason)
        return ContractilityResult(method, tension, None, twitch, diagnostics)
    std = None
    if information is not None:
        std = error_std(la.cho_solve(la.cho_factor(information), np.eye(len(tension))), prior, tension - a0)
    if not np.all(np.isfinite(tension)):
        diagnostics.update(diverged=True, reason="the tension estimate is not finite")
    return ContractilityResult(method, tension, std, twitch, diagnostics)


@dataclass(frozen=True)
class _WhitenedData:
    """The systolic window's data after ``temporal_noise`` mixing: y (F, n_dofs) the active part of the motion,
    twitch (F,), rows (F, n_dofs) the equation error's K U_k - dp_k R (FSDI only, else None)."""

    y: np.ndarray
    twitch: np.ndarray
    rows: np.ndarray | None


@dataclass(frozen=True)
class _Estimate:
    tension: np.ndarray
    information: np.ndarray | None  # None for FSDI (an equation-error filter has no posterior)
    reason: str = ""  # why the filter stopped, when it did


def _estimate(method, A, F, data: _WhitenedData, sigma, prior, a0, settings, progress) -> _Estimate:
    """The tensions by ``method`` at noise std ``sigma`` (module docstring)."""
    r_inv = 1.0 / (sigma**2 * (1.0 + settings.process_std**2))
    passes = settings.passes or 1
    twitch = data.twitch
    if method == "fsdi":
        return _Estimate(_fsdi(data.rows, F.toarray(), twitch, sigma, prior, a0, settings, passes, progress), None)
    AtA = gram(A)
    if method == "ls":
        information = prior + r_inv * float(twitch @ twitch) * AtA
        rhs = prior @ a0 + r_inv * A.T @ (twitch @ data.y)
        return _Estimate(_contractile_solve(information, rhs), information)
    gain = 1.0 - settings.error_weight / settings.gamma**2 if method == "npfsi" else 1.0
    tension, information = a0.copy(), prior.copy()
    for p in range(passes):
        for k in range(len(twitch)):
            information = information + gain * r_inv * twitch[k] ** 2 * AtA
            try:
                factor = la.cho_factor(information)
            except la.LinAlgError:
                return _Estimate(tension, None, f"existence condition failed at frame {k + 1} (pass {p + 1})")
            innovation = data.y[k] - twitch[k] * (A @ tension)
            tension = np.maximum(tension + la.cho_solve(factor, r_inv * twitch[k] * (A.T @ innovation)), 0.0)
            if progress is not None:
                progress(p * len(twitch) + k + 1, passes * len(twitch))
    return _Estimate(tension, information)


def _contractile_solve(information: np.ndarray, rhs: np.ndarray) -> np.ndarray:
    """argmin a^T I a / 2 - rhs^T a over a >= 0 (I positive definite): LS's tensions, a muscle only pulling.
    The plain solve where it is contractile already; else bounded least squares on I's Cholesky factor,
    |L^T a - L^-1 rhs|^2 (the same criterion up to a constant)."""
    factor = la.cho_factor(information, lower=True)
    tension = la.cho_solve(factor, rhs)
    if np.all(tension >= 0):
        return tension
    from scipy.optimize import lsq_linear

    L = np.tril(factor[0])
    return lsq_linear(L.T, la.solve_triangular(L, rhs, lower=True), bounds=(0.0, np.inf)).x


def equation_rows(problem: StaticProblem, E: np.ndarray) -> np.ndarray:
    """The equation error's data K(E) U_k - dp_k R, (T, n_dofs): the forces the tensions must balance."""
    K = problem.model.stiffness(E)
    return (K @ problem.U.T).T - problem.loads


def _fsdi(rows, F, twitch, sigma, prior, a0, settings, passes, progress):
    """FSDI's tensions (Ne,) from the equation error rows_k = s_k F a (module docstring); its Sigma starts at
    the prior scaled to the rows' noise."""
    scale = sigma * float(np.sqrt(np.mean(np.sum(F**2, axis=0))))
    Sigma = scale**2 * prior
    FtF = gram(F)
    tension = a0.copy()
    for p in range(passes):
        for k in range(len(twitch)):
            Sigma = Sigma + (1.0 - settings.gamma**-2) * twitch[k] ** 2 * FtF
            residual = twitch[k] * (F @ tension) - rows[k]
            tension = np.maximum(tension - la.cho_solve(la.cho_factor(Sigma), twitch[k] * (F.T @ residual)), 0.0)
            if progress is not None:
                progress(p * len(twitch) + k + 1, passes * len(twitch))
    return tension
