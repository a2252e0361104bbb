"""Least squares (paper eq. (10)), stacked over all frame intervals.

Discrete form: the paper's A_c(x) theta = x' - B integrated over each frame interval
(``DiscreteForm.regression``): r_k(theta) = A(T_k) theta - b_k with
A(T_k) = m^-1 G_f(T_k + beta dU_k), T_k = int U dt over the interval, and
theta = argmin sum_k |r_k|^2.

1. First with T_k from the cubic Hermite interpolant of the frames: a linear problem,
   the paper's LS. Its normal matrix sum A^T A (Ne x Ne) is accumulated from sparse rows.
2. With ``quadrature="model"``, T_k is then taken from the model's own motion between the
   frames (``bridge``), which depends on theta; Gauss-Newton with the tangent dT_k/dtheta
   (J_k = A(T_k) + m^-1 K_ff(theta) dT_k/dtheta) until the step is below 1e-10 relative, the
   residual stops falling, or ``max_iterations``. For noise-free Newmark data with the same substeps this is exact;
   Hermite alone leaves the error of interpolating modes above the frame rate.

Only the rows of free dofs hold, so some combinations of moduli can be invisible to the
data (two elements that touch only one and the same free node next to a fixed edge): the
solution is the one nearest theta0, by the pseudo-inverse of the normal matrix on its
numerically non-zero spectrum, with one step of iterative refinement (semi-normal
equations). The count of invisible directions is reported in the diagnostics.

With a spatial prior (``prior``) or ``ls_residual="output"`` the run is handed to
``ls_regularised`` (Gauss-Newton on the MAP criterion, equation or output error).

Above ``ls_sparse.SPARSE_ELEMENTS`` elements step 1 keeps N sparse (``ls_sparse``: the same
pseudo-inverse without an eigendecomposition); the Gauss-Newton steps of 2. stay dense (the
tangent dT_k/dtheta of the model's motion is a dense (nf, Ne) matrix).
"""
from __future__ import annotations

import numpy as np
import scipy.sparse as sp

from elastomap.stages.identify.bridge import NewmarkBridge
from elastomap.stages.identify.equation_error import hermite_normal_equations, refined_solution
from elastomap.stages.identify.linalg import pseudo_inverse
from elastomap.stages.identify.problem import DiscreteForm, IdentificationProblem
from elastomap.stages.identify.settings import IdentificationResult, IdentifierSettings


def hermite_least_squares(form: DiscreteForm, theta0: np.ndarray):
    """Linear LS with Hermite quadrature: (theta, n_null)."""
    N, c, rows = hermite_normal_equations(form)
    N = N.toarray()
    solve, n_null = pseudo_inverse(N)
    return refined_solution(solve, N, c, rows, theta0), n_null


def gauss_newton_step(form: DiscreteForm, theta: np.ndarray, substeps: int):
    """One Gauss-Newton step of the model-quadrature LS: (step, residual norm, n_null)."""
    P, f = form.problem, form.problem.free
    bridge = NewmarkBridge(P, theta, substeps)
    scaled_K = sp.diags(form.inv_mass) @ bridge.K_ff
    ne = P.n_elements
    N = np.zeros((ne, ne))
    g = np.zeros(ne)
    residual2 = 0.0
    for k in range(P.n_frames - 1):
        moved = bridge.advance(k, P.U[k, f], P.V[k, f], sensitivities=True)
        A, b = form.regression(k, moved.sum_u, moved.sum_v)
        r = A @ theta - b
        # r = m^-1 G_f(T_u + beta T_v) theta - b(T_v): both sums move with theta.
        J = A.toarray() + scaled_K @ (moved.dsum_u + P.beta * moved.dsum_v) + P.alpha * moved.dsum_v
        N += J.T @ J
        g += J.T @ r
        residual2 += float(r @ r)
    solve, n_null = pseudo_inverse(N)
    return -solve(g), np.sqrt(residual2), n_null


def identify_ls(
    problem: IdentificationProblem, settings: IdentifierSettings, *, progress=None
) -> IdentificationResult:
    if settings.prior != "none" or settings.ls_residual == "output":
        from elastomap.stages.identify.ls_regularised import identify_ls_regularised

        return identify_ls_regularised(problem, settings, progress=progress)
    form = DiscreteForm.build(problem)
    diagnostics = {"diverged": False, "reason": "", "iterations": 1}
    theta0 = np.full(problem.n_elements, float(settings.theta0))
    from elastomap.stages.identify.ls_sparse import SPARSE_ELEMENTS, sparse_hermite_least_squares

    hermite = sparse_hermite_least_squares if problem.n_elements > SPARSE_ELEMENTS else hermite_least_squares
    theta, n_null = hermite(form, theta0)
    history = [theta]
    if settings.quadrature == "model":
        previous = np.inf
        for it in range(settings.max_iterations - 1):
            if not np.all(np.isfinite(theta)) or np.any(theta <= 0):
                diagnostics["reason"] = "Gauss-Newton skipped: the estimate has non-positive moduli"
                break
            step, residual, n_null = gauss_newton_step(form, theta, settings.substeps)
            if residual >= previous * (1 - 1e-6):
                break  # the residual at theta no longer falls: converged to the data's floor
            previous = residual
            theta = theta + step
            history.append(theta)
            if progress is not None:
                progress(it + 2, settings.max_iterations)
            diagnostics.update(iterations=it + 2, residual_norm=residual)
            if np.linalg.norm(step) <= 1e-10 * np.linalg.norm(theta):
                break
    diagnostics["unidentifiable_directions"] = n_null
    if not np.all(np.isfinite(theta)):
        diagnostics.update(diverged=True, reason="least-squares estimate is not finite")
    return IdentificationResult("ls", theta, np.array(history), diagnostics, settings.to_dict())
