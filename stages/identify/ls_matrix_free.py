"""The regularised output-error estimate at scale: ``ls_regularised``'s pipeline with no dense matrix.

The same steps as the dense path, each matrix-free:

1. the prior's centre, the constant modulus of least misfit (``ls_regularised.best_level``), from
   forward runs alone (``output_error_dynamic.DynamicOutputError`` without its trajectory);
2. W by the evidence along the W path (``weight_choice``), each weight's MAP estimate by
   Gauss-Newton-Krylov (``output_error_gn.solve_map_matrix_free``) and its evidence with the log
   determinant by stochastic Lanczos quadrature;
3. with prior ``"tv"``: the TV estimate's partition, the boundaries the data do not support merged
   (``priors.merge_unsupported_regions`` on the region-constant Gauss-Newton quadratic, k products
   F B for the k regions), and the smooth prior inside each region with its W again by the evidence.

The per-element std is the rms error of ``priors.error_std`` estimated without the dense covariance
(``posterior_std``); ``identify.json`` says ``"path": "matrix-free"``.

The filters with a spatial prior converge to the same estimate: one EKF pass linearised about the
reference motion is the Gauss-Newton step of this criterion (``filtering``; tested to 1e-7). Above
``MATRIX_FREE_ABOVE`` elements their dense (Ne, Ne) information is what makes them infeasible (the
EKF at h = 1, 896 elements, 3.6 s a frame), so ``identify`` runs this path for them there and says so.
"""
from __future__ import annotations

from dataclasses import replace

import numpy as np

from elastomap.stages.identify.ls_regularised import (
    PATH_ITERATIONS,
    PATH_STEP_TOLERANCE,
    TV_ITERATIONS,
    best_level,
    partition_edge_weights,
    refit_on_partition,
)
from elastomap.stages.identify.output_error_dynamic import DynamicOutputError, noise_and_start
from elastomap.stages.identify.output_error_gn import HESSIAN_SUBSTEPS, solve_map_matrix_free
from elastomap.stages.identify.posterior_std import rms_error_std
from elastomap.stages.identify.priors import (
    neighbour_pairs,
    parameter_information,
    partition_regions,
)
from elastomap.stages.identify.problem import IdentificationProblem
from elastomap.stages.identify.settings import IdentificationResult, IdentifierSettings, measurement_noise
from elastomap.stages.identify.weight_choice import MapFit, choose_weight

# Elements above which the regularised output error and the filters with a spatial prior take this path.
# Measured on the benchmark (30 dB Gaussian, seed 0, the TV MAP at W = 91.5 from the level, 11-12 iterations,
# one BLAS thread): h = 2 (224 elements) dense 16 s against 28 s matrix-free; h = 1 (896) dense 667 s against
# 93 s, the two estimates 0.025 kPa rms apart (one-off runs of ``solve_map`` and ``solve_map_matrix_free``).
MATRIX_FREE_ABOVE = 500
# The MAP solves of a typical run, for the progress bar's total (h = 2, 30 dB: 6 weights and the final solve on the
# TV path, 9 and the final on the refit's); a longer run's total grows as it goes.
EXPECTED_SOLVES = 17


def uses_matrix_free(method: str, problem: IdentificationProblem, settings: IdentifierSettings) -> bool:
    """Whether ``identify`` runs ``method`` on this path: a spatial prior, the output error (LS) or a filter
    that the output error's MAP stands for (EKF, NPFSI with its estimate as regressor), above the size."""
    if settings.prior == "none" or problem.n_elements <= MATRIX_FREE_ABOVE:
        return False
    if method == "ls":
        return settings.ls_residual == "output"
    return method == "ekf" or (method == "npfsi" and settings.npfsi_regressor == "estimate")


def matrix_free_reason(method: str) -> str:
    """What ``identify.json`` says when a filter's result is this path's estimate."""
    return (f"{method} with a spatial prior above {MATRIX_FREE_ABOVE} elements: the output error's MAP estimate, which "
            "the filter's passes converge to, without its dense (Ne, Ne) information")


def forward_misfit(problem: IdentificationProblem, settings: IdentifierSettings):
    """``normal_equations(theta, sensitivities=False) -> (None, None, chi2)`` of the output error by one forward
    run, for ``ls_regularised.best_level``."""
    sigma_u, sigma_v, x0 = noise_and_start(problem, settings)

    def normal_equations(theta, sensitivities=False):
        if sensitivities:
            raise ValueError("the matrix-free misfit has no dense sensitivities")
        return None, None, DynamicOutputError(problem, theta, x0, sigma_u, sigma_v, settings.substeps, sweeps=False).chi2
    return normal_equations


def data_level_matrix_free(problem: IdentificationProblem, settings: IdentifierSettings) -> float:
    """``ls_regularised.data_level`` by forward runs alone (kPa)."""
    return best_level(forward_misfit(problem, replace(settings, ls_residual="output")), settings, problem.n_elements)


class SolveCounter:
    """Counts the MAP solves of a run and reports them to ``progress(done, total)`` (None: silent)."""

    def __init__(self, progress=None):
        self.progress, self.done = progress, 0

    def __call__(self, fit: MapFit) -> MapFit:
        self.done += 1
        if self.progress is not None:
            self.progress(self.done, max(EXPECTED_SOLVES, self.done + 1))
        return fit


def partition_refit(problem: IdentificationProblem, settings: IdentifierSettings, tv_fit: MapFit, n_measurements: int,
                    counter: SolveCounter):
    """(fit, W, diagnostics) of ``ls_regularised.refit_on_partition`` with the matrix-free solver and the merge's
    F B by products; each MAP solve is counted."""
    sigma_u, sigma_v, x0 = noise_and_start(problem, settings)
    gradient = DynamicOutputError(problem, tv_fit.theta, x0, sigma_u, sigma_v, settings.substeps).gradient()
    hessian = DynamicOutputError(problem, tv_fit.theta, x0, sigma_u, sigma_v, min(settings.substeps, HESSIAN_SUBSTEPS))

    def fisher_columns(B):
        return np.column_stack([hessian.gauss_newton_product(column) for column in B.T])

    def solve(weight, start, *, max_iterations, step_tolerance, edge_weights, final):
        return counter(solve_map_matrix_free(problem, settings, weight, start, max_iterations=max_iterations,
                                             step_tolerance=step_tolerance, edge_weights=edge_weights, evidence=not final))

    return refit_on_partition(solve, problem, settings, tv_fit.theta, tv_fit.weight, fisher_columns, gradient,
                              n_measurements)


def identify_ls_matrix_free(problem: IdentificationProblem, settings: IdentifierSettings, *, method: str = "ls",
                            progress=None) -> IdentificationResult:
    """The regularised output-error MAP estimate (module docstring) as ``method``'s result; ``settings.theta0``
    is the prior's centre (``identify`` sets it to the data's level). ``progress(done, total)`` after each MAP
    solve (the total is the typical count, ``EXPECTED_SOLVES``)."""
    settings = replace(settings, ls_residual="output")
    ne = problem.n_elements
    n_measurements = 2 * problem.n_free * (problem.n_frames - 1)
    theta0 = np.full(ne, float(settings.theta0))
    iterations = max(settings.max_iterations, TV_ITERATIONS) if settings.prior == "tv" else settings.max_iterations
    diagnostics = {"diverged": False, "reason": "", "noise_std": list(measurement_noise(problem, settings)),
                   "ls_residual": "output", "prior": settings.prior, "path": "matrix-free"}
    if method != "ls":
        diagnostics["path_reason"] = matrix_free_reason(method)
    counter = SolveCounter(progress)
    if settings.prior_weight is None:
        def path_solve(weight, start):
            return counter(solve_map_matrix_free(problem, settings, weight, theta0 if start is None else start.theta,
                                                 max_iterations=PATH_ITERATIONS, step_tolerance=PATH_STEP_TOLERANCE))
        choice = choose_weight(path_solve, n_measurements)
        weight = choice.weight
        diagnostics.update(choice.diagnostics())
        fit = counter(solve_map_matrix_free(problem, settings, weight, choice.fit.theta, max_iterations=iterations,
                                            evidence=False))
        if settings.prior == "tv" and settings.tv_refit:
            fit, weight, partition = partition_refit(problem, settings, replace(fit, weight=weight), n_measurements,
                                                     counter)
            diagnostics["prior_weight_warnings"] += partition.pop("refit_warnings")
            diagnostics.update(partition)
    else:
        weight = settings.prior_weight
        fit = solve_map_matrix_free(problem, settings, weight, theta0, max_iterations=iterations, progress=progress,
                                    evidence=False)  # one solve: its iterations are the progress
    theta = fit.theta
    diagnostics.update(fit.state, prior_weight=float(weight), chi2_per_measurement=fit.chi2 / n_measurements,
                       converged=fit.converged)
    std = rms_error_std(problem, settings, theta, *final_prior(problem, settings, theta, weight, diagnostics))
    lo, hi = settings.bounds[0] * settings.theta0, settings.bounds[1] * settings.theta0
    if not np.all(np.isfinite(theta)):
        diagnostics.update(diverged=True, reason="least-squares estimate is not finite")
    diagnostics["at_bounds"] = int(np.count_nonzero((theta <= lo) | (theta >= hi)))
    return IdentificationResult(method, theta, theta[None, :], diagnostics, settings.to_dict(), std)


def final_prior(problem: IdentificationProblem, settings: IdentifierSettings, theta: np.ndarray, weight: float,
                diagnostics: dict):
    """(Q, coarse space) of the estimate's prior for ``posterior_std``: the refit's partition graph and its
    regions' indicators, else the prior at theta (TV weights there) and the constant field."""
    pairs = neighbour_pairs(problem.model.mesh)
    cut = diagnostics.get("partition_cut_pairs")
    if cut is None:
        Q = parameter_information(problem.model.mesh, settings, weight, theta if settings.prior == "tv" else None)
        return Q, np.ones((problem.n_elements, 1))
    edge_weights = partition_edge_weights(problem, cut)
    regions = partition_regions(edge_weights, pairs, problem.n_elements)
    Q = parameter_information(problem.model.mesh, settings, weight, None, edge_weights)
    return Q, np.eye(int(regions.max()) + 1)[regions]

