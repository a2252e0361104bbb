"""Least squares with a spatial prior, on the equation error (paper eq. (10)) or the output error.

Both minimise, by Gauss-Newton, the MAP criterion

    chi^2(theta) + |theta - theta0|^2_Q0,     Q0 = ``priors.parameter_information`` (none: Q0 = 0),

``ls_residual`` says what chi^2 measures:

* ``"equation"`` -- the rows of ``ls``: r_k = b_k - A(T_k) theta with the model quadrature
  (``quadrature="model"``, Jacobian J_k of ``ls.gauss_newton_step``) or the Hermite one, each
  row with the noise std sigma_b = sqrt(2) sigma_V of b_k (as FSDI). This is the paper's LS
  with a Tikhonov (smooth) or TV term: (N + Q0) theta = c + Q0 theta0 for the linear rows.
  The regressor applies the stiffness to the measured displacement, and on the benchmark its
  noise outweighs the inertial signal by 3000 along the constant field alone (h = 2, 30 dB:
  1^T N 1 = 16.1 against 0.0053 noise-free), so no prior on how theta varies rescues it.
* ``"output"`` -- the measurements against the model's own motion, y_k - x_k(theta) for k >= 1,
  with x_k the Newmark substeps of ``bridge`` from the initial state of
  ``priors.initial_state_prior`` and the residuals whitened by (sigma_U, sigma_V): the
  likelihood of the data (maximum likelihood for prior ``none``). J_k = dx_k/dtheta are the
  tangents of ``crb`` carried through the whole trajectory and F = sum J_k^T R^-1 J_k is the
  Fisher information. Started from the measured first frame the motion carries that frame's
  noise for the whole run (see ``priors``), so this form wants ``initial_state="rest"``.

Each iterate, Levenberg-Marquardt: g = J^T R^-1 r, solve (A + mu diag(A)) d = g - Q0 (theta - theta0)
with A = F + Q0, project onto ``bounds``; accept when the criterion falls (then mu / 3), else
mu * 4 and solve again (at most 12 times). Plain Gauss-Newton steps (mu -> 0) overshoot from
theta0 on noise-free data, whose tiny noise floor makes the long trajectory's misfit steep and
non-convex in theta (h = 2: the first full step left RMSE 40 kPa). The TV weights are refreshed
at the current theta before each solve (iteratively reweighted least squares). With
``prior_weight`` None, W is chosen by ``weight_choice`` along a path of weights, each with its
own converged MAP estimate (``solve_map``), and the chosen one is then solved to the full tolerance; a TV
estimate is then refitted on its own partition (``refit_on_partition``, ``priors``). Stop when the step is
below 1e-4 of |theta| or after ``max_iterations`` (``TV_ITERATIONS`` at least for TV, whose
reweighting converges linearly). The returned std is the rms error of the estimate,
``priors.error_std`` of the Laplace posterior (F + Q0)^-1 at the final estimate (with
prior ``none`` the pseudo-inverse of F; inf in directions the data cannot see).
"""
from __future__ import annotations

from dataclasses import replace

import numpy as np
import scipy.linalg as la

from elastomap.stages.identify.linalg import pseudo_inverse
from elastomap.stages.identify.output_error import output_error_normal_equations
from elastomap.stages.identify.priors import (
    TV_DELTA,
    error_std,
    initial_state_prior,
    merge_unsupported_regions,
    neighbour_pairs,
    parameter_information,
    partition_regions,
    partition_weights,
)
from elastomap.stages.identify.problem import DiscreteForm, IdentificationProblem
from elastomap.stages.identify.settings import IdentificationResult, IdentifierSettings, PriorChoice, measurement_noise
from elastomap.stages.identify.weight_choice import MapFit, choose_weight, evidence_of

MAX_REJECTIONS = 12
DAMPING_START, DAMPING_FLOOR = 1e-3, 1e-9
STEP_TOLERANCE = 1e-4
TV_ITERATIONS = 12  # at least, with prior "tv": IRLS converges linearly (h = 2, 30 dB: soft RMSE 2.1 after 8, 1.9 after 12)
PATH_ITERATIONS = 20  # at most, per weight on the W path (warm-started: 1-3 where it is converged)
PATH_STEP_TOLERANCE = 1e-3
LEVEL_POINTS_PER_DECADE = 4  # of the level grid over the bounds, before the golden-section refinement
LEVEL_TOLERANCE = 1e-3  # relative, of the golden-section search for the level


def record_iteration(history: list, diagnostics: dict, theta: np.ndarray, moved: float, iteration: int,
                     max_iterations: int, progress=None) -> bool:
    """Book one accepted iterate of a least-squares loop (its history, ``diagnostics["iterations"]``, the
    progress callback); whether it moved theta by at most ``STEP_TOLERANCE`` of its norm (converged)."""
    history.append(theta.copy())
    diagnostics["iterations"] = iteration + 1
    if progress is not None:
        progress(iteration + 1, max_iterations)
    return moved <= STEP_TOLERANCE * np.linalg.norm(theta)


def equation_error_normal_equations(
    form: DiscreteForm, theta: np.ndarray, sigma_b: float, settings: IdentifierSettings, *, sensitivities: bool = True
):
    """(F, g, chi2) of the rows of ``ls`` at theta, each row of noise std sigma_b."""
    from elastomap.stages.identify.equation_error import linearised_rows

    P = form.problem
    F = np.zeros((P.n_elements,) * 2) if sensitivities else None
    g = np.zeros(P.n_elements) if sensitivities else None
    chi2 = 0.0
    for k in range(P.n_frames - 1):
        J, r = linearised_rows(form, k, theta, settings)  # r = A theta - b
        chi2 += float(r @ r) / sigma_b**2
        if sensitivities:
            F += J.T @ J / sigma_b**2
            g -= J.T @ r / sigma_b**2
    return F, g, chi2


def misfit_of(problem: IdentificationProblem, settings: IdentifierSettings):
    """(normal_equations(theta, sensitivities=True) -> (F, g, chi2), the number of scalar measurements)
    for ``settings.ls_residual``."""
    sigma_u, sigma_v = measurement_noise(problem, settings)
    if settings.ls_residual == "output":
        R = np.concatenate([np.full(problem.n_free, sigma_u**2), np.full(problem.n_free, sigma_v**2)])
        x0, _ = initial_state_prior(problem, settings, R)

        def normal_equations(theta, sensitivities=True):
            return output_error_normal_equations(problem, theta, x0, sigma_u, sigma_v, settings.substeps,
                                                 sensitivities=sensitivities)
        return normal_equations, 2 * problem.n_free * (problem.n_frames - 1)
    form = DiscreteForm.build(problem)
    sigma_b = np.sqrt(2.0) * sigma_v

    def normal_equations(theta, sensitivities=True):
        return equation_error_normal_equations(form, theta, sigma_b, settings, sensitivities=sensitivities)
    return normal_equations, problem.n_free * (problem.n_frames - 1)


def solve_map(normal_equations, problem: IdentificationProblem, settings: IdentifierSettings, weight: float | None,
              start: np.ndarray, *, max_iterations: int, step_tolerance: float = STEP_TOLERANCE, progress=None,
              edge_weights: np.ndarray | None = None) -> MapFit:
    """The MAP estimate at a fixed prior weight W (None: no prior), by Levenberg-Marquardt from ``start`` (Ne,).

    TV weights are refreshed at each iterate (IRLS), unless fixed ``edge_weights`` (n_pairs,) of a
    partition are given. Returns a ``MapFit`` whose ``state`` is
    (F, g, prior information Qd (Ne, Ne) at the estimate, history (iterations, Ne), iterations);
    its log evidence is evaluated at the estimate (``-inf`` for no prior).
    """
    mesh, ne = problem.model.mesh, problem.n_elements
    lo, hi = settings.bounds[0] * settings.theta0, settings.bounds[1] * settings.theta0
    theta0 = np.full(ne, float(settings.theta0))
    regularised = weight is not None
    tv = settings.prior == "tv" and edge_weights is None

    def information(at):
        if not regularised:
            return np.zeros((ne, ne))
        return parameter_information(mesh, settings, weight, at if tv else None, edge_weights).toarray()

    theta = np.clip(np.asarray(start, dtype=np.float64).copy(), lo, hi)
    F, g, chi2 = normal_equations(theta)
    history, converged, damping, iterations = [], False, DAMPING_START, 0
    for it in range(max_iterations):
        offset = theta - theta0
        Qd = information(theta)
        A, rhs = F + Qd, g - Qd @ offset
        objective = chi2 + offset @ Qd @ offset
        criterion = lambda c: normal_equations(c, sensitivities=False)[2] + (c - theta0) @ Qd @ (c - theta0)  # noqa: E731
        candidate, damping = damped_step(A, rhs, theta, objective, criterion, damping, (lo, hi), tries=MAX_REJECTIONS + 1,
                                         solve=None if regularised else (lambda M, r: pseudo_inverse(M)[0](r)))
        if candidate is None:
            converged = True  # no descent even along short damped steps: the criterion's floor
            break
        moved = np.linalg.norm(candidate - theta)
        theta = candidate
        F, g, chi2 = normal_equations(theta)
        history.append(theta.copy())
        iterations = it + 1
        if progress is not None:
            progress(it + 1, max_iterations)
        if moved <= step_tolerance * np.linalg.norm(theta):
            converged = True
            break
    Qd = information(theta)
    evidence = evidence_of(F, g, chi2, theta - theta0, Qd) if regularised else -np.inf
    return MapFit(float(weight) if regularised else 0.0, theta, float(chi2), evidence, converged,
                  (F, g, Qd, np.array(history) if history else theta[None, :], iterations))


def best_level(normal_equations, settings: IdentifierSettings, n_elements: int) -> float:
    """The constant modulus (kPa) of least misfit within ``settings.bounds`` around theta0.

    A log grid of ``LEVEL_POINTS_PER_DECADE`` per decade, at fixed kPa, brackets the minimum, a
    golden-section search refines it. One number, by misfit evaluations only (no tangents): the global start of the
    W path, which no local method can give from a far theta0.
    """
    lo, hi = settings.bounds[0] * settings.theta0, settings.bounds[1] * settings.theta0

    def misfit(log_level: float) -> float:
        return normal_equations(np.full(n_elements, np.exp(log_level)), sensitivities=False)[2]

    # The grid's points are fixed in kPa (10^(j / n)), not placed relative to theta0: every start whose
    # range holds the minimum brackets it identically, so the level, and all that follows, is the same.
    steps = np.arange(np.ceil(np.log10(lo) * LEVEL_POINTS_PER_DECADE), np.floor(np.log10(hi) * LEVEL_POINTS_PER_DECADE) + 1)
    grid = steps / LEVEL_POINTS_PER_DECADE * np.log(10.0)
    values = [misfit(x) for x in grid]
    i = int(np.argmin(values))
    a, b = grid[max(i - 1, 0)], grid[min(i + 1, len(grid) - 1)]
    ratio = (np.sqrt(5.0) - 1.0) / 2.0
    c, d = b - ratio * (b - a), a + ratio * (b - a)
    fc, fd = misfit(c), misfit(d)
    while b - a > LEVEL_TOLERANCE:
        if fc < fd:
            b, d, fd = d, c, fc
            c = b - ratio * (b - a)
            fc = misfit(c)
        else:
            a, c, fc = c, d, fd
            d = a + ratio * (b - a)
            fd = misfit(d)
    return float(np.exp(0.5 * (a + b)))


def data_level(problem: IdentificationProblem, settings: IdentifierSettings) -> float:
    """The constant modulus (kPa) that fits the data best by the output error (``best_level``).

    With a spatial prior this, not theta0, is the prior's mean: the prior says how the moduli vary
    around a level, and the level is the data's (type-II maximum likelihood of the prior mean). It
    is found globally, so the estimate no longer depends on theta0, which only sets the search range.
    """
    normal_equations, _ = misfit_of(problem, replace(settings, ls_residual="output"))
    return best_level(normal_equations, settings, problem.n_elements)


def identify_ls_regularised(
    problem: IdentificationProblem, settings: IdentifierSettings, *, progress=None
) -> IdentificationResult:
    ne = problem.n_elements
    normal_equations, n_measurements = misfit_of(problem, settings)
    lo, hi = settings.bounds[0] * settings.theta0, settings.bounds[1] * settings.theta0
    theta0 = np.full(ne, float(settings.theta0))
    regularised = settings.prior != "none"
    diagnostics = {"diverged": False, "reason": "", "iterations": 0, "noise_std": list(measurement_noise(problem, settings)),
                   "ls_residual": settings.ls_residual, "prior": settings.prior}
    iterations = max(settings.max_iterations, TV_ITERATIONS) if settings.prior == "tv" else settings.max_iterations
    if regularised and settings.prior_weight is None:
        # The path's intermediate estimates only rank the weights: the evidence of the linearised problem
        # is second order in their error, so they stop at a looser step; the chosen one is then polished.
        # It starts at theta0, which ``identify`` has set to the data's level (``data_level``).
        def path_solve(weight, start):
            return solve_map(normal_equations, problem, settings, weight, theta0 if start is None else start.theta,
                             max_iterations=PATH_ITERATIONS, step_tolerance=PATH_STEP_TOLERANCE)
        choice = choose_weight(path_solve, n_measurements)
        weight = choice.weight
        diagnostics.update(choice.diagnostics())
        fit = solve_map(normal_equations, problem, settings, weight, choice.fit.theta, max_iterations=iterations,
                        progress=progress)
        if settings.prior == "tv" and settings.tv_refit:
            def solve(weight, start, *, final, **options):  # the dense evidence costs nothing: made for every solve
                return solve_map(normal_equations, problem, settings, weight, start, **options)
            F, g = fit.state[:2]
            fit, weight, partition = refit_on_partition(solve, problem, settings, fit.theta, weight, F, g, n_measurements)
            diagnostics["prior_weight_warnings"] += partition.pop("refit_warnings")
            diagnostics.update(partition)
    else:
        weight = settings.prior_weight if regularised else None
        fit = solve_map(normal_equations, problem, settings, weight, theta0, max_iterations=iterations, progress=progress)
    theta = fit.theta
    F, _, Qd, history, n_iterations = fit.state
    diagnostics.update(iterations=n_iterations, chi2_per_measurement=fit.chi2 / n_measurements, converged=fit.converged)
    if regularised:
        diagnostics["prior_weight"] = float(weight)
        cov_diag = error_std(la.cho_solve(la.cho_factor(F + Qd), np.eye(ne)), Qd, theta - theta0) ** 2
    else:
        w, V = la.eigh(F)
        keep = w > 1e-10 * max(w[-1], np.finfo(float).tiny)
        cov_diag = (V[:, keep] ** 2) @ (1.0 / w[keep])
        cov_diag[np.abs(V[:, ~keep]).max(axis=1, initial=0.0) > 1e-6] = np.inf
    if not np.all(np.isfinite(theta)):
        diagnostics.update(diverged=True, reason="least-squares estimate is not finite")
    diagnostics["at_bounds"] = int(np.count_nonzero((theta <= lo) | (theta >= hi)))
    return IdentificationResult("ls", theta, history, diagnostics, settings.to_dict(), np.sqrt(cov_diag))


def refit_on_partition(solve, problem: IdentificationProblem, settings: IdentifierSettings, tv_theta: np.ndarray,
                       tv_weight: float, fisher, gradient: np.ndarray, n_measurements: int) -> tuple[MapFit, float, dict]:
    """The TV estimate tv_theta (Ne,) refitted on its partition (``priors``): (fit, its W, diagnostics).

    The pairs of the TV estimate that differ by more than ``priors.JUMP_DELTAS`` delta are cut,
    the boundaries the data do not support merged away (``priors.merge_unsupported_regions``, on the
    Gauss-Newton quadratic at the TV estimate: ``fisher`` F (Ne, Ne) or B -> F B, ``gradient`` g (Ne,));
    the smooth prior on the pairs inside each region gets its W by the evidence along the W path (started
    from the TV estimate) and is solved to the full tolerance. ``solve(weight, start, *, max_iterations,
    step_tolerance, edge_weights, final)`` is the path's MAP solver (``solve_map``, or its matrix-free twin;
    ``final`` marks the solve at the chosen W, whose evidence is not needed). The
    diagnostics say how many regions remain, the TV estimate's W and the refit's path;
    ``partition_cut_pairs`` lists the pairs between regions (indices into ``priors.neighbour_pairs``),
    from which the filters rebuild the graph.
    """
    pairs = neighbour_pairs(problem.model.mesh)
    cut = partition_weights(tv_theta, pairs, TV_DELTA * settings.theta0)
    regions = merge_unsupported_regions(partition_regions(cut, pairs, problem.n_elements), pairs, tv_theta, fisher,
                                        gradient, n_measurements)
    edge_weights = (regions[pairs[:, 0]] == regions[pairs[:, 1]]).astype(np.float64)

    def path_solve(weight, start):
        return solve(weight, tv_theta if start is None else start.theta, max_iterations=PATH_ITERATIONS,
                     step_tolerance=PATH_STEP_TOLERANCE, edge_weights=edge_weights, final=False)

    choice = choose_weight(path_solve, n_measurements)
    fit = solve(choice.weight, choice.fit.theta, max_iterations=settings.max_iterations, step_tolerance=STEP_TOLERANCE,
                edge_weights=edge_weights, final=True)
    return fit, choice.weight, refit_diagnostics(tv_weight, regions, edge_weights, choice)


def refit_diagnostics(tv_weight: float, regions: np.ndarray, edge_weights: np.ndarray, choice) -> dict:
    """What ``refit_on_partition`` (and its matrix-free twin) reports of a refit: the TV estimate's W, the
    partition (its cut pairs and regions) and the refit's W path (``weight_choice.WeightChoice``)."""
    path = choice.diagnostics()
    # The evidence largest at the strongest prior is no warning here: it says that each region of the partition
    # is one level (the benchmark's truth), recorded as ``partition_constant``.
    at_top = [w for w in path["prior_weight_warnings"] if w.startswith("the evidence is largest at the strongest")]
    return {
        "tv_prior_weight": float(tv_weight), "prior_weight_source": "evidence along the W path, refitted on the TV "
        "estimate's partition", "partition_cut_pairs": np.flatnonzero(edge_weights == 0).tolist(),
        "partition_regions": int(regions.max() + 1), "partition_constant": bool(at_top),
        "refit_weights_tried": path["prior_weights_tried"],
        "refit_warnings": [w for w in path["prior_weight_warnings"] if w not in at_top]}


def partition_edge_weights(problem: IdentificationProblem, cut_pairs) -> np.ndarray:
    """The partition's edge weights (n_pairs,) from the indices of its cut pairs (``refit_on_partition``)."""
    weights = np.ones(len(neighbour_pairs(problem.model.mesh)))
    weights[np.asarray(cut_pairs, dtype=np.int64)] = 0.0
    return weights


def damped_step(A: np.ndarray, rhs: np.ndarray, theta: np.ndarray, objective: float, criterion, damping: float,
                bounds: tuple, *, tries: int, solve=None):
    """One Levenberg-Marquardt step: (candidate, damping), candidate None when no descent.

    Solves (A + mu diag(A)) d = rhs (``solve(M, r)``, by default a positive-definite solve),
    projects theta + d onto ``bounds`` (lo, hi) and accepts it when ``criterion(candidate)`` is
    below ``objective`` (mu / 3 then, floored at DAMPING_FLOOR); otherwise mu * 4 and again, at most
    ``tries`` solves.
    """
    for _ in range(tries):
        damped = A + damping * np.diag(np.diag(A))
        step = la.solve(damped, rhs, assume_a="pos") if solve is None else solve(damped, rhs)
        candidate = np.clip(theta + step, *bounds)
        if criterion(candidate) < objective:
            return candidate, max(damping / 3.0, DAMPING_FLOOR)
        damping *= 4.0
    return None, damping


def choose_prior(problem: IdentificationProblem, settings: IdentifierSettings) -> PriorChoice:
    """The spatial prior of the EKF, FSDI and NPFSI (``PriorChoice``).

    W is None for prior ``none``, the given ``prior_weight``, or the evidence choice of the
    regularised output-error LS on the same data and prior (``weight_choice``: the filters' own runs
    are too costly to search W over). That LS's converged estimate comes with it: its TV edge
    weights are the filters' first-pass prior (the flat start of IRLS left the filters, with their
    few passes, 3 % short on the hard region's contrast at 20 dB where the LS itself was within 1 %).
    """
    if settings.prior == "none":
        return PriorChoice(None)
    if settings.prior_weight is not None:
        weight = float(settings.prior_weight)
        return PriorChoice(weight, {"prior_weight": weight, "prior_weight_source": "given"})
    result = identify_ls_regularised(problem, replace(settings, ls_residual="output"))
    keys = ("prior_weight", "prior_weight_source", "prior_weights_tried", "discrepancy_weight", "prior_weight_warnings",
            "tv_prior_weight", "partition_regions", "partition_constant", "partition_cut_pairs", "refit_weights_tried")
    cut = result.diagnostics.get("partition_cut_pairs")
    return PriorChoice(result.diagnostics["prior_weight"],
                       {key: result.diagnostics[key] for key in keys if key in result.diagnostics}, result.E,
                       None if cut is None else partition_edge_weights(problem, cut))
