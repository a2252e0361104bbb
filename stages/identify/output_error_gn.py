"""The dynamic output error's MAP estimate at scale: Levenberg-Marquardt Gauss-Newton-Krylov, matrix-free.

The criterion is ``ls_regularised``'s output error with a spatial prior,

    chi^2(theta) + |theta - theta0|^2_Q,    Q = ``priors.parameter_information`` (sparse (Ne, Ne)),

with the model's motion x_k(theta) from ``output_error_dynamic.DynamicOutputError``. Each iterate
costs one forward run and one adjoint sweep (the gradient g = J^T R^-1 r), and the Gauss-Newton step
solves (F + (1 + mu) Q) d = g - Q (theta - theta0) by flexible conjugate gradients whose products
F v are one tangent and one adjoint sweep; nothing of size Ne x Ne or dofs x Ne is formed. The damping
is along the prior (a large mu is a short step towards the prior's shape), the moduli are projected
onto their bounds, a step is taken when the criterion falls (then mu / 3), else mu x 4 and solve again.
With prior ``"tv"`` the weights of the neighbour pairs are refreshed at every iterate (IRLS), as in
``ls_regularised``.

The preconditioner is the quasi-static Fisher information (``quasi_static_fisher``): (F_qs + c Q)^-1
applied by an inner conjugate-gradient solve to ``INNER_TOLERANCE``, itself preconditioned by the
leading generalised eigenpairs of F_qs against Q (``linalg.DataPreconditioner``). F_qs
costs two static solves per motion shape and column, against the 2 x (frames x substeps) sparse
solves of one product F v. On the benchmark (h = 1, 30 dB, one Gauss-Newton system at the truth, to 1e-3) the
outer iterations fall from 60 (the prior alone, stopped at that cap unconverged) to 17; with the exact
(Q + F_qs)^-1 they would be 13 (one-off checks). Because the inner solve is inexact the outer
iteration is the flexible (Polak-Ribiere) form of conjugate gradients (Notay 2000,
doi:10.1137/S1064827599362314), which stays a descent method for a preconditioner that varies slightly
from one application to the next.
"""
from __future__ import annotations

import numpy as np
import scipy.sparse.linalg as spla

from elastomap.stages.identify.linalg import DataPreconditioner, factor_positive_definite
from elastomap.stages.identify.log_determinant import log_det_ratio
from elastomap.stages.identify.output_error_dynamic import DynamicOutputError, noise_and_start
from elastomap.stages.identify.priors import parameter_information
from elastomap.stages.identify.problem import IdentificationProblem
from elastomap.stages.identify.quasi_static_fisher import QuasiStaticFisher
from elastomap.stages.identify.settings import IdentifierSettings
from elastomap.stages.identify.weight_choice import MapFit

# Relative residual of the Gauss-Newton system: an inexact Newton step. At h = 2 (30 dB, TV, W = 91.5) 1e-3 and
# 1e-2 gave the same region means and RMSE to 0.01 kPa in the same 11 iterations, with 226 and 170 products F v.
CG_TOLERANCE = 1e-2
CG_MAX_ITERATIONS = 200
INNER_TOLERANCE = 1e-2     # of the preconditioner's own solve (1e-4 saved 5 outer iterations of 22 at h = 1, cost 2x inner)
INNER_MAX_ITERATIONS = 100
PRECONDITIONER_RANK = 40
DAMPING_START, DAMPING_FLOOR, DAMPING_TRIES = 1e-2, 1e-6, 12
STEP_TOLERANCE = 1e-4      # relative change of theta at which the iteration has converged
# Substeps per frame of the model whose products F v the conjugate gradients take. The criterion, its
# gradient and every step's acceptance use ``settings.substeps`` (so the estimate is that criterion's MAP);
# only the Gauss-Newton matrix is the coarser model's, and it differs little: |F_1 v - F_10 v| / |F_10 v|
# <= 2.1e-3 for the constant, a random and the gradient direction on the benchmark at h = 1 and 0.5
# (30 dB), below the conjugate gradients' own tolerance, for a fifth of the sweep's solves.
HESSIAN_SUBSTEPS = 1


def flexible_conjugate_gradients(matvec, rhs: np.ndarray, preconditioner, tolerance: float,
                                 max_iterations: int = CG_MAX_ITERATIONS) -> tuple[np.ndarray, int]:
    """(x, iterations) with |matvec(x) - rhs| <= tolerance |rhs|, for a symmetric positive-definite ``matvec``
    (n,) -> (n,) and an approximately symmetric positive-definite ``preconditioner`` (n,) -> (n,)."""
    x, r = np.zeros_like(rhs), rhs.copy()
    target = tolerance * np.linalg.norm(rhs)
    if np.linalg.norm(r) <= target:
        return x, 0
    z = preconditioner(r)
    p, rz = z.copy(), float(r @ z)
    for iteration in range(1, max_iterations + 1):
        Ap = matvec(p)
        alpha = rz / float(p @ Ap)
        x += alpha * p
        r_next = r - alpha * Ap
        if np.linalg.norm(r_next) <= target:
            return x, iteration
        z = preconditioner(r_next)
        beta = float(z @ (r_next - r)) / rz  # Polak-Ribiere: exact CG's beta for a fixed preconditioner
        r, rz = r_next, float(r_next @ z)
        p = z + beta * p
    return x, max_iterations


class QuasiStaticPreconditioner:
    """An approximate (F_qs + c Q)^-1 (module docstring): F_qs a ``QuasiStaticFisher``, Q (Ne, Ne) sparse
    with its ``factor_positive_definite`` factor."""

    def __init__(self, fisher: QuasiStaticFisher, Q, prior_factor, rank: int = PRECONDITIONER_RANK):
        self.fisher, self.Q = fisher, Q
        self.data = DataPreconditioner(fisher.columns, Q, prior_factor, rank)
        self.inner_iterations: list[int] = []

    def solve(self, r: np.ndarray, c: float = 1.0) -> np.ndarray:
        n, count = len(r), [0]
        solution, _ = spla.cg(
            spla.LinearOperator((n, n), matvec=lambda v: self.fisher.product(v) + c * (self.Q @ v), dtype=np.float64),
            r, rtol=INNER_TOLERANCE, maxiter=INNER_MAX_ITERATIONS,
            M=spla.LinearOperator((n, n), matvec=lambda v: self.data.solve(v, c), dtype=np.float64),
            callback=lambda _: count.__setitem__(0, count[0] + 1))
        self.inner_iterations.append(count[0])
        return solution


def solve_map_matrix_free(problem: IdentificationProblem, settings: IdentifierSettings, weight: float, start: np.ndarray,
                          *, max_iterations: int, step_tolerance: float = STEP_TOLERANCE,
                          edge_weights: np.ndarray | None = None, evidence: bool = True, progress=None) -> MapFit:
    """The MAP estimate at the prior weight W by matrix-free Gauss-Newton-Krylov from ``start`` (Ne,) kPa
    (module docstring); TV weights refreshed at each iterate unless the fixed ``edge_weights`` of a
    partition are given. The ``MapFit``'s log evidence (``evidence``; else NaN) is ``priors.log_evidence``'s
    at the estimate with log det(F + Q) - log det Q by stochastic Lanczos quadrature on the quasi-static
    F_qs (``log_determinant``; at h = 2, 30 dB it is 11-49 below the exact F's over W = 10 ... 10^4, and
    its fall over those 3 decades 328 against the exact 362); its ``state`` is a dict of diagnostics:
    iterations, outer and inner conjugate-gradient counts, forward runs."""
    mesh, ne = problem.model.mesh, problem.n_elements
    sigma_u, sigma_v, x0 = noise_and_start(problem, settings)
    lo, hi = settings.bounds[0] * settings.theta0, settings.bounds[1] * settings.theta0
    theta0 = np.full(ne, float(settings.theta0))
    tv = settings.prior == "tv" and edge_weights is None

    def motion(theta, substeps=settings.substeps):
        return DynamicOutputError(problem, theta, x0, sigma_u, sigma_v, substeps)

    theta = np.clip(np.asarray(start, dtype=np.float64).copy(), lo, hi)
    state = motion(theta)
    outer, inner, forward_runs, converged, mu, iterations = [], [], 1, False, DAMPING_START, 0
    for it in range(max_iterations):
        Q = parameter_information(mesh, settings, weight, theta if tv else None, edge_weights).tocsc()
        offset = theta - theta0
        objective = state.chi2 + float(offset @ (Q @ offset))
        rhs = state.gradient() - Q @ offset
        hessian = state if settings.substeps <= HESSIAN_SUBSTEPS else motion(theta, HESSIAN_SUBSTEPS)
        if hessian is not state:
            state.paths = None  # the gradient is taken: one trajectory alive at a time (the trial's), half the memory
        preconditioner = QuasiStaticPreconditioner(QuasiStaticFisher(problem, theta, state.U, state.V, sigma_u, sigma_v),
                                                   Q, factor_positive_definite(Q))
        accepted = None
        for _ in range(DAMPING_TRIES):
            step, count = flexible_conjugate_gradients(
                lambda v, c=1.0 + mu: hessian.gauss_newton_product(v) + c * (Q @ v), rhs,
                lambda r, c=1.0 + mu: preconditioner.solve(r, c), CG_TOLERANCE)
            outer.append(count)
            candidate = np.clip(theta + step, lo, hi)
            trial = motion(candidate)
            forward_runs += 1
            moved_offset = candidate - theta0
            if trial.chi2 + float(moved_offset @ (Q @ moved_offset)) < objective:
                accepted = (candidate, trial)
                mu = max(mu / 3.0, DAMPING_FLOOR)
                break
            mu *= 4.0
        inner.extend(preconditioner.inner_iterations)
        if accepted is None:
            converged = True  # no descent even along short, prior-shaped steps: the criterion's floor
            break
        moved = float(np.linalg.norm(accepted[0] - theta))
        theta, state = accepted
        iterations = it + 1
        if progress is not None:
            progress(iterations, max_iterations)
        if moved <= step_tolerance * np.linalg.norm(theta):
            converged = True
            break
    diagnostics = {"iterations": iterations, "cg_iterations": outer, "inner_cg_iterations": int(np.sum(inner)),
                   "forward_runs": forward_runs}
    log_evidence = float("nan")
    if evidence:
        Q = parameter_information(mesh, settings, weight, theta if tv else None, edge_weights).tocsc()
        fisher = QuasiStaticFisher(problem, theta, state.U, state.V, sigma_u, sigma_v)
        log_det, log_det_error = log_det_ratio(fisher.columns, Q, factor_positive_definite(Q))
        offset = theta - theta0
        log_evidence = -0.5 * (state.chi2 + float(offset @ (Q @ offset))) - 0.5 * log_det
        diagnostics["log_det_standard_error"] = log_det_error
    return MapFit(float(weight), theta, float(state.chi2), log_evidence, converged, diagnostics)
