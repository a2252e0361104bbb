"""The wall's edge-preserving prior: total variation on the element graph, its weight from the evidence.

An infarct is a region of stiffer scar with a rim, not a smooth bump. The Gaussian prior of
``static.spatial_prior_precision`` (a 6 mm kernel) smooths that rim; on filling frames whitened in
time (``temporal_noise``: a tracker's error accumulates along the path, so the frames' honest
information is smaller than their count says) it halved a stiff infarct's contrast on the cycle
phantoms (ratio 1.40-1.82 of 3, docs/cycle.md), and the evidence did not ask for a weaker one
(``scripts/experiment_wall_prior_evidence.py``). So the wall takes the ``bench rect`` benchmark's TV prior
(``priors``): Q = q0 (I / Ne + W L_w), L_w the graph Laplacian of the elements sharing an edge with the
IRLS weights delta / sqrt(d^2 + delta^2) of the current estimate's neighbour differences d
(delta = ``priors.TV_DELTA`` theta0), so a jump is smoothed delta / d times less than a small variation.

W comes from the data: the output-error LS (``static.identify_static_output_ls``'s criterion with this
prior, its TV weights refreshed at every Gauss-Newton step) is solved along ``weight_choice``'s path of
weights, each MAP warm-started from the stronger prior's, and W is where the evidence on the Gauss-Newton
linearisation at its own MAP peaks. The filters (EKF, NPFSI) then run with that prior information (the
converged LS estimate's TV weights, the flat start of IRLS being what they cannot redo in one pass),
linearised about that MAP (``static.reference_linearisation``), and LS returns the MAP itself. Not
refitted on its partition as the rect benchmark is: on the wall the partition's regions (2-17 on the
phantoms) gained contrast but cost ranking (infarct auc 0.934 on one cycle phantom;
``scripts/experiment_wall_tv.py``).

Above ``wall.SCALE_ELEMENTS`` the same choice runs matrix-free (``choose_tv_prior(..., matrix_free=True)``): each
MAP by ``output_error_scale.gauss_newton_map`` with the sparse TV information refreshed at every iterate, its
evidence with log det(F + Q) - log det Q by stochastic Lanczos quadrature (``log_determinant``) on the exact
Gauss-Newton products, and nothing of size Ne x Ne.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.linalg as la
import scipy.sparse as sp

from elastomap.stages.identify.log_determinant import log_det_ratio
from elastomap.stages.identify.ls_regularised import PATH_ITERATIONS, STEP_TOLERANCE, TV_ITERATIONS
from elastomap.stages.identify.output_error_scale import gauss_newton_map, map_result
from elastomap.stages.identify.priors import TV_DELTA, error_std, log_evidence, prior_information
from elastomap.stages.identify.settings import IdentificationResult, check_estimate
from elastomap.stages.identify.static import measured_rows, output_error_map, output_misfit
from elastomap.stages.identify.weight_choice import W_END, W_STEP_DECADES, MapFit, choose_weight

MAP_TRIES = 8  # Levenberg-Marquardt solves per Gauss-Newton step before the MAP is taken as converged
# The W path starts at 10^3, not at the benchmark's 10^4: W holds a neighbour difference to prior_std theta0 / sqrt(W)
# (``priors``), 1.2 kPa at 10^3 for 37.5 kPa, so the moduli are already one level plus small variations (the path's
# premise); on the cycle and filling phantoms the wall's evidence peaks at W = 10-30 (on the sample, 10^4 is 3,700
# nats below its peak).
W_START = 1e3
PATH_TOLERANCE = 1e-2  # relative step at which a MAP on the W path is taken as converged (IRLS converges linearly)


@dataclass(frozen=True)
class WallPrior:
    """The TV prior chosen for one problem: its ``information`` (Ne, Ne) kPa^-2 at the LS MAP ``theta`` (Ne,)
    kPa (dense, or sparse where chosen matrix-free), the weight W, the noise std (mm) it was chosen at, the W
    path's diagnostics, and the matrix-free MAP's ``output_error_scale.GaussNewtonMap`` (None when dense)."""

    information: np.ndarray | sp.csr_matrix
    theta: np.ndarray
    weight: float
    noise_std: float
    diagnostics: dict
    gauss_newton: object = None


def tv_information(problem, settings, weight: float, theta: np.ndarray, *, sparse: bool = False):
    """Q (Ne, Ne) kPa^-2 of the TV prior of weight W at the estimate theta (Ne,) kPa (module docstring), dense
    or ``sparse`` (csr)."""
    q0 = (settings.prior_std * settings.theta0) ** -2
    Q = prior_information(problem.model.mesh, "tv", weight, q0, theta=theta, delta=TV_DELTA * settings.theta0)
    return Q.tocsr() if sparse else Q.toarray()


def tv_map_matrix_free(problem, settings, sigma_u: float, weight: float, start: np.ndarray, *, iterations: int,
                       tolerance: float) -> MapFit:
    """``tv_map`` without a dense matrix (module docstring); the ``MapFit``'s ``state`` is the
    ``output_error_scale.GaussNewtonMap``."""
    theta0 = np.full(problem.n_elements, float(settings.theta0))
    bounds = (settings.bounds[0] * settings.theta0, settings.bounds[1] * settings.theta0)
    fit = gauss_newton_map(problem, measured_rows(problem), sigma_u**-2,
                           lambda theta: tv_information(problem, settings, weight, theta, sparse=True), theta0, start,
                           bounds, max_iterations=iterations, tolerance=tolerance)
    state, offset = fit.state, fit.theta - theta0
    log_det, fit.log_det_standard_error = log_det_ratio(lambda V: state.r * state.normal_columns(V), fit.Q,
                                                        fit.prior_factor)
    evidence = -0.5 * (state.chi2 + float(offset @ (fit.Q @ offset))) - 0.5 * log_det
    return MapFit(weight, fit.theta, state.chi2, evidence, fit.converged, fit)


def tv_map(problem, settings, sigma_u: float, weight: float, start: np.ndarray, *, iterations: int,
           tolerance: float) -> MapFit:
    """The output-error MAP of the TV prior of weight W from ``start`` (Ne,) kPa (``output_map``, the TV weights
    refreshed before each step)."""
    return output_map(problem, settings, sigma_u, lambda theta: tv_information(problem, settings, weight, theta),
                      start, iterations=iterations, tolerance=tolerance, weight=weight)


def output_map(problem, settings, sigma_u: float, information, start: np.ndarray, *, iterations: int,
               tolerance: float, weight: float = float("nan")) -> MapFit:
    """The output-error MAP under the prior information ``information(theta)`` (Ne, Ne) kPa^-2, centred on
    theta0 and taken at the current estimate before each step (IRLS for TV), from ``start`` (Ne,) kPa
    (``static.output_error_map``): at most ``iterations`` steps, converged when a step moves theta by at most
    ``tolerance`` of its norm or none descends. Its log evidence is taken at the MAP (``priors.log_evidence``,
    with the prior there); ``weight`` is the MapFit's label."""
    theta0 = np.full(problem.n_elements, float(settings.theta0))
    bounds = (settings.bounds[0] * settings.theta0, settings.bounds[1] * settings.theta0)
    theta, (F, g, chi2), converged = output_error_map(
        problem, information, theta0, start, 1.0 / sigma_u**2, bounds, iterations=iterations, tries=MAP_TRIES,
        on_step=lambda iteration, theta, moved: moved <= tolerance * np.linalg.norm(theta))
    evidence = log_evidence(F, g, chi2, theta - theta0, information(theta))[0]
    return MapFit(weight, theta, chi2, evidence, converged)


def choose_tv_prior(problem, settings, sigma_u: float, *, matrix_free: bool = False, progress=None) -> WallPrior:
    """The TV prior of largest evidence for the static ``problem`` at displacement noise ``sigma_u`` (mm):
    W along ``weight_choice.choose_weight``'s path, the chosen W's MAP solved to ``TV_ITERATIONS``;
    ``matrix_free``: each MAP and its evidence without a dense matrix (``tv_map_matrix_free``).
    ``progress(done, total)`` is told of each MAP solved, out of the path's longest walk and the final solve."""
    tv_solve = tv_map_matrix_free if matrix_free else tv_map
    flat = np.full(problem.n_elements, float(settings.theta0))
    total = int(round((np.log10(W_START) - np.log10(W_END)) / W_STEP_DECADES)) + 2
    solved = 0

    def solve_map(weight: float, start: MapFit | None) -> MapFit:
        nonlocal solved
        fit = tv_solve(problem, settings, sigma_u, weight, flat if start is None else start.theta,
                       iterations=PATH_ITERATIONS, tolerance=PATH_TOLERANCE)
        solved += 1
        if progress is not None:
            progress(min(solved, total - 1), total)
        return fit

    n_measurements = len(problem.frames) * measured_rows(problem).shape[1]
    choice = choose_weight(solve_map, n_measurements, start=W_START)
    fit = tv_solve(problem, settings, sigma_u, choice.weight, choice.fit.theta, iterations=TV_ITERATIONS,
                   tolerance=STEP_TOLERANCE)
    if progress is not None:
        progress(total, total)
    diagnostics = choice.diagnostics() | {"prior": "tv", "prior_map_converged": fit.converged}
    # The matrix-free MAP ends with the TV information at its estimate already built.
    information = fit.state.Q if matrix_free else tv_information(problem, settings, choice.weight, fit.theta)
    return WallPrior(information, fit.theta, choice.weight, sigma_u, diagnostics, fit.state if matrix_free else None)


def tv_ls_result(problem, settings, prior: WallPrior) -> IdentificationResult:
    """The output-error LS's result under the TV prior: its MAP ``prior.theta`` itself, with the rms error std of
    the Laplace posterior there (``priors.error_std``; sampled where the prior was chosen matrix-free)."""
    if prior.gauss_newton is not None:
        return map_result("ls", problem, settings, prior.gauss_newton, prior.noise_std, 1.0,
                          {"ls_residual": "output", "solver": "gauss-newton-krylov"})
    theta = prior.theta
    y = measured_rows(problem)
    F, _, chi2 = output_misfit(problem, theta, y, prior.noise_std**-2, tangent=True)
    covariance = la.cho_solve(la.cho_factor(F + prior.information), np.eye(len(theta)))
    std = error_std(covariance, prior.information, theta - settings.theta0)
    lo, hi = settings.bounds[0] * settings.theta0, settings.bounds[1] * settings.theta0
    diagnostics = {"diverged": False, "reason": check_estimate(theta, int(problem.frames[-1]), 0),
                   "noise_std": prior.noise_std, "ls_residual": "output",
                   "chi2_per_measurement": chi2 / (len(problem.frames) * y.shape[1]),
                   "at_bounds": int(np.count_nonzero((theta <= lo) | (theta >= hi)))}
    diagnostics["diverged"] = bool(diagnostics["reason"])
    return IdentificationResult("ls", theta, theta[None, :], diagnostics, settings.to_dict(), std)
