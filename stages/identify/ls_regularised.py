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
non-convex in theta (h = 2: the first full step left RMSE 40 kPa). Before each solve W is
re-chosen by ``priors.select_weight`` when ``prior_weight`` is None and the TV weights are
refreshed at the current theta (iteratively reweighted least squares). Stop when the step is
below 1e-4 of |theta| or after ``max_iterations`` (``TV_ITERATIONS`` at least for TV, whose
reweighting converges linearly). The returned std is the rms error of the estimate,
``priors.error_std`` of the Laplace posterior (F + Q0)^-1 at the final estimate (with
prior ``none`` the pseudo-inverse of F; inf in directions the data cannot see).
"""
from __future__ import annotations

import numpy as np
import scipy.linalg as la

from stages.identify.bridge import NewmarkBridge
from stages.identify.ls import pseudo_inverse
from stages.identify.priors import error_std, initial_state_prior, parameter_information, select_weight
from stages.identify.problem import DiscreteForm, IdentificationProblem
from stages.identify.settings import IdentificationResult, IdentifierSettings, measurement_noise

MAX_REJECTIONS = 12
DAMPING_START, DAMPING_FLOOR = 1e-3, 1e-9
STEP_TOLERANCE = 1e-4
TV_ITERATIONS = 12  # at least, with prior "tv": IRLS converges linearly (h = 2, 30 dB: soft RMSE 2.1 after 8, 1.9 after 12)


def output_error_normal_equations(
    problem: IdentificationProblem, theta: np.ndarray, x0: np.ndarray, sigma_u: float, sigma_v: float,
    substeps: int, *, sensitivities: bool = True,
):
    """(F (Ne, Ne), g (Ne,), chi2) of the output error at theta from the free-dof state x0 (2nf,).

    Without ``sensitivities`` F and g are None (the line search needs chi2 only).
    """
    f, nf = problem.free, problem.n_free
    bridge = NewmarkBridge(problem, theta, substeps)
    u, v = x0[:nf].copy(), x0[nf:].copy()
    du = dv = None
    F = np.zeros((problem.n_elements,) * 2) if sensitivities else None
    g = np.zeros(problem.n_elements) if sensitivities else None
    chi2 = 0.0
    for k in range(problem.n_frames - 1):
        moved = bridge.advance(k, u, v, sensitivities=sensitivities, du0=du, dv0=dv)
        u, v, du, dv = moved.u_end, moved.v_end, moved.du_end, moved.dv_end
        ru = (problem.U[k + 1, f] - u) / sigma_u
        rv = (problem.V[k + 1, f] - v) / sigma_v
        chi2 += float(ru @ ru + rv @ rv)
        if sensitivities:
            F += du.T @ du / sigma_u**2 + dv.T @ dv / sigma_v**2
            g += du.T @ ru / sigma_u + dv.T @ rv / sigma_v
    return (0.5 * (F + F.T) if sensitivities else None), g, chi2


def equation_error_normal_equations(
    form: DiscreteForm, theta: np.ndarray, sigma_b: float, settings: IdentifierSettings, *, sensitivities: bool = True
):
    """(F, g, chi2) of the rows of ``ls`` at theta, each row of noise std sigma_b."""
    from stages.identify.fsdi import linearised_rows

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


def identify_ls_regularised(
    problem: IdentificationProblem, settings: IdentifierSettings, *, progress=None
) -> IdentificationResult:
    mesh, ne = problem.model.mesh, problem.n_elements
    sigma_u, sigma_v = measurement_noise(problem, settings)
    if settings.ls_residual == "output":
        R = np.concatenate([np.full(problem.n_free, sigma_u**2), np.full(problem.n_free, sigma_v**2)])
        x0, _ = initial_state_prior(problem, settings, R)

        def normal_equations(theta, sensitivities=True):
            return output_error_normal_equations(problem, theta, x0, sigma_u, sigma_v, settings.substeps,
                                                 sensitivities=sensitivities)
        n_measurements = 2 * problem.n_free * (problem.n_frames - 1)
    else:
        form = DiscreteForm.build(problem)
        sigma_b = np.sqrt(2.0) * sigma_v

        def normal_equations(theta, sensitivities=True):
            return equation_error_normal_equations(form, theta, sigma_b, settings, sensitivities=sensitivities)
        n_measurements = problem.n_free * (problem.n_frames - 1)

    lo, hi = settings.bounds[0] * settings.theta0, settings.bounds[1] * settings.theta0
    theta0 = np.full(ne, float(settings.theta0))
    theta = theta0.copy()
    regularised = settings.prior != "none"
    weight = settings.prior_weight
    diagnostics = {"diverged": False, "reason": "", "iterations": 0, "noise_std": [sigma_u, sigma_v],
                   "ls_residual": settings.ls_residual, "prior": settings.prior}
    history = []
    F, g, chi2 = normal_equations(theta)
    iterations = max(settings.max_iterations, TV_ITERATIONS) if settings.prior == "tv" else settings.max_iterations
    damping = DAMPING_START
    for it in range(iterations):
        offset = theta - theta0
        if regularised:
            tv_at = theta if settings.prior == "tv" else None
            if settings.prior_weight is None:
                weight, at_end = select_weight(F, g, chi2, offset,
                                               lambda w: parameter_information(mesh, settings, w, tv_at))
                diagnostics["prior_weight_at_grid_end"] = at_end
                diagnostics.setdefault("prior_weights", []).append(float(weight))
            Qd = parameter_information(mesh, settings, weight, tv_at).toarray()
        else:
            Qd = np.zeros((ne, ne))
        A, rhs = F + Qd, g - Qd @ offset
        objective = chi2 + offset @ Qd @ offset
        criterion = lambda c: normal_equations(c, sensitivities=False)[2] + (c - theta0) @ Qd @ (c - theta0)
        candidate, damping = damped_step(A, rhs, theta, objective, criterion, damping, (lo, hi), tries=MAX_REJECTIONS + 1,
                                         solve=None if regularised else (lambda M, r: pseudo_inverse(M)[0](r)))
        if candidate is None:
            break  # no descent even along short damped steps: converged to the data's floor
        moved = np.linalg.norm(candidate - theta)
        theta = candidate
        F, g, chi2 = normal_equations(theta)
        history.append(theta.copy())
        diagnostics.update(iterations=it + 1, chi2_per_measurement=chi2 / n_measurements)
        if progress is not None:
            progress(it + 1, iterations)
        if moved <= STEP_TOLERANCE * np.linalg.norm(theta):
            break
    if regularised:
        tv_at = theta if settings.prior == "tv" else None
        Q = parameter_information(mesh, settings, weight, tv_at)
        diagnostics["prior_weight"] = float(weight)
        Qd = Q.toarray()
        cov_diag = error_std(la.cho_solve(la.cho_factor(F + Qd), np.eye(ne)), Qd, theta - theta0) ** 2
    else:
        w, V = la.eigh(F)
        keep = w > 1e-10 * max(w[-1], np.finfo(float).tiny)
        cov_diag = (V[:, keep] ** 2) @ (1.0 / w[keep])
        cov_diag[np.abs(V[:, ~keep]).max(axis=1, initial=0.0) > 1e-6] = np.inf
    if not np.all(np.isfinite(theta)):
        diagnostics.update(diverged=True, reason="least-squares estimate is not finite")
    diagnostics["at_bounds"] = int(np.count_nonzero((theta <= lo) | (theta >= hi)))
    history = np.array(history) if history else theta[None, :]
    return IdentificationResult("ls", theta, history, diagnostics, settings.to_dict(), np.sqrt(cov_diag))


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


def filter_prior_weight(problem: IdentificationProblem, settings: IdentifierSettings) -> tuple[float | None, str]:
    """(W, where it came from) for the EKF and NPFSI: None for prior ``none``, the given
    ``prior_weight``, or the evidence choice of the regularised output-error LS on the same
    data and prior (one LS run: the filters' own runs are too costly to search W over)."""
    from dataclasses import replace

    if settings.prior == "none":
        return None, "none"
    if settings.prior_weight is not None:
        return float(settings.prior_weight), "given"
    result = identify_ls_regularised(problem, replace(settings, ls_residual="output"))
    return result.diagnostics["prior_weight"], "output-error LS evidence"
