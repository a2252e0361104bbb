"""The wall's identifiers at scale, matrix-free with a sparse prior: the EKF and NPFSI as an information filter
applied by solves (``identify_static_filter_matrix_free``), and LS on the output error by Gauss-Newton-Krylov
(``identify_static_output_gn``).

The output-error criterion is ``static.identify_static_output_ls``'s,

    J(theta) = sum_k r |y_k - h_k(theta)|^2 + (theta - theta0)^T Q (theta - theta0),

with r = 1 / sigma_U^2 and Q the sparse Matérn precision of ``gmrf`` in place of the dense Gaussian-kernel
one. The model displacement solves K(theta) h_k = R_k (``static.StaticModel``: the free body's rigid-free
solution, or the interior with the contours prescribed), and its tangent needs no dense matrix: since
K(theta) = sum_e theta_e K_e, dh_k/dtheta v = -K^-1 G(u_k) v with G(u) v = K(v) u sparse (``g_matrix``), and
because the solution operator is symmetric (``StaticModel.solve``) the adjoint is H_k^T w = -G(u_k)^T K^-1 w.
One Gauss-Newton iteration therefore costs one sparse factorisation of K(theta); the gradient one solve per
load shape (one for a cavity pressure, whatever the number of frames: ``Linearisation``); each
Hessian-vector product (sum_k r H_k^T H_k + Q) v two.
The step solves that system, damped along the prior (Levenberg-Marquardt), by conjugate gradients
preconditioned with Q (one sparse factorisation, the prior's own scale) and, once the data dominate, with
their leading directions as well (``DataPreconditioner``), the moduli projected onto their
bounds.
Nothing of size Ne x Ne or dofs x Ne is formed: the cost per iteration grows with the factor's fill and the
conjugate-gradient iterations, not with Ne^2. Both report the dense paths' per-element rms error
(``priors.error_std``) from sampled solves of the posterior information (``sampled_error_std``).
"""
from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as spla

from elastomap.stages.identify.gmrf import matern_precision
from elastomap.stages.identify.linalg import DataPreconditioner, factor_positive_definite
from elastomap.stages.identify.ls_regularised import STEP_TOLERANCE
from elastomap.stages.identify.settings import IdentificationResult, check_estimate
from elastomap.stages.identify.static import StaticModel, StaticProblem, displacement_noise_std, measured_rows
from elastomap.stages.wall_settings import WallSettings

CG_TOLERANCE = 1e-3      # relative residual of the Gauss-Newton system: a Newton-Krylov inexact step
# The filter's per-frame update is one linearised step; solved to 1e-2 its map is the one of 1e-3 (sample study
# at 1.5 mm, tracked: auc 0.9966 both, ratio 2.94 both) in two thirds of the iterations.
FILTER_CG_TOLERANCE = 1e-2
CG_MAX_ITERATIONS = 300
DAMPING_START = 1.0      # Levenberg-Marquardt damping, in units of the prior's precision
DAMPING_FLOOR = 1e-3
DAMPING_TRIES = 12
# The data-informed preconditioner (``linalg.DataPreconditioner``): its rank and the conjugate-gradient count
# beyond which it is built again (the data's information has grown, or theta has moved). The finer the mesh,
# the more of the moduli's patterns the 20 frames inform above the prior: the sample study's NPFSI at 0.5 mm
# took 703 CG iterations and 12 builds at rank 40, 361 and 4 at rank 80 (64 s -> 35 s; 1.5 and 1 mm a fifth
# faster, 3 mm alike, the map the same to 1e-3 auc); rank 120 and 160 saved no more iterations than they cost.
PRECONDITIONER_RANK = 80
REBUILD_AFTER_ITERATIONS = 25


class Linearisation:
    """The model at one theta (Ne,): its displacements, the residuals and the tangent operators.

    A free body's loads over the frames span few shapes (one for a cavity pressure: R_k = p_k R), so the
    frames' displacements are h_k = sum_j C_kj b_j with b_j = K^-1 B_j for the load basis B (r, n_dofs) and
    the frames' coefficients C (T, r) of an SVD of the loads: tangent and adjoint then cost r solves, not T.
    With the contours prescribed (no load) each frame is its own component (C the identity).
    """

    def __init__(self, problem: StaticProblem, theta: np.ndarray, y: np.ndarray, r: float):
        self.problem, self.r = problem, r
        self.model = StaticModel(problem, theta)
        frames = problem.frames
        rows = self.model.rows
        if problem.mode == "pressure":
            C, singular, basis = np.linalg.svd(problem.loads[frames], full_matrices=False)
            rank = int(np.count_nonzero(singular > 1e-12 * singular[0])) if singular[0] > 0 else 0
            self.C = C[:, :rank]
            B = self.model.solve((singular[:rank, None] * basis[:rank]).T)  # (n_dofs, r)
        else:
            self.C = np.eye(len(frames))
            B = np.stack([self.model.displacement(int(k)) for k in frames], axis=1)  # (n_dofs, T)
        self.G = [problem.model.g_matrix(B[:, j])[rows].tocsr() for j in range(B.shape[1])]  # each (m, Ne)
        self.mixing = self.C.T @ self.C  # (r, r)
        self.residual = y[frames].T - B[rows] @ self.C.T  # (m, T)
        self.chi2 = r * float(np.sum(self.residual**2))

    def component_tangents(self, v: np.ndarray) -> np.ndarray:
        """T_j v = -K^-1 G(b_j) v for every component, (m, r)."""
        return -self.model.solve(np.column_stack([G @ v for G in self.G]))

    def component_adjoint(self, w: np.ndarray) -> np.ndarray:
        """sum_j T_j^T w_j, (Ne,), for w (m, r): the solution operator is symmetric."""
        solved = self.model.solve(w)
        return -sum(G.T @ solved[:, j] for j, G in enumerate(self.G))

    def tangent(self, v: np.ndarray) -> np.ndarray:
        """H v stacked over the frames, (m, T)."""
        return self.component_tangents(v) @ self.C.T

    def gradient(self) -> np.ndarray:
        """r sum_k H_k^T (y_k - h_k): minus half the data term's gradient."""
        return self.r * self.component_adjoint(self.residual @ self.C)

    def normal(self, v: np.ndarray) -> np.ndarray:
        """r sum_k H_k^T H_k v: the Gauss-Newton matrix of the data term times v."""
        return self.r * self.component_adjoint(self.component_tangents(v) @ self.mixing)

    def adjoint_columns(self, W: np.ndarray) -> np.ndarray:
        """sum_j T_j^T W[:, j, :] for W (m, r, p): ``component_adjoint`` of p right-hand sides at once, (Ne, p)."""
        m, rank, p = W.shape
        solved = self.model.solve(W.reshape(m, rank * p)).reshape(-1, rank, p)
        return -sum(G.T @ solved[:, j] for j, G in enumerate(self.G))

    def information_samples(self, rng: np.random.Generator, count: int) -> np.ndarray:
        """``count`` draws (Ne, count) with covariance sum_ij T_i^T M_ij T_j (``normal_columns``' matrix, M this
        linearisation's ``mixing`` (r, r)): T^T (L (x) I) xi with M = L L^T and xi white over (measured rows,
        components); each draw is the information a white measurement noise would carry."""
        values, vectors = np.linalg.eigh(0.5 * (self.mixing + self.mixing.T))
        root = vectors * np.sqrt(np.clip(values, 0.0, None))  # M = root root^T (M is C^T C: semi-definite)
        xi = rng.standard_normal((len(self.residual), len(self.G), count))
        return self.adjoint_columns(np.einsum("mip,ji->mjp", xi, root))

    def normal_columns(self, V: np.ndarray, mixing: np.ndarray | None = None) -> np.ndarray:
        """sum_ij T_i^T M_ij T_j V for the columns of V (Ne, p) at once, M the components' ``mixing`` (r, r)
        (default this linearisation's, so that r x this is ``normal`` column by column): two solves with
        r p right-hand sides, one factor."""
        mixing = self.mixing if mixing is None else mixing
        rank, p = len(self.G), V.shape[1]
        tangents = -self.model.solve(np.hstack([G @ V for G in self.G])).reshape(-1, rank, p)
        return self.adjoint_columns(np.einsum("mip,ij->mjp", tangents, mixing))


def conjugate_gradients(matvec, rhs: np.ndarray, preconditioner, tolerance: float) -> tuple[np.ndarray, int]:
    """Preconditioned CG on the symmetric positive-definite operator ``matvec`` (Ne,) -> (Ne,), to a relative
    residual ``tolerance`` within ``CG_MAX_ITERATIONS``: (solution, iterations taken)."""
    n = len(rhs)
    count = [0]
    solution, _ = spla.cg(spla.LinearOperator((n, n), matvec=matvec, dtype=np.float64), rhs, rtol=tolerance,
                          maxiter=CG_MAX_ITERATIONS,
                          M=spla.LinearOperator((n, n), matvec=preconditioner, dtype=np.float64),
                          callback=lambda _: count.__setitem__(0, count[0] + 1))
    return solution, count[0]


def block_conjugate_gradients(matmat, rhs: np.ndarray, preconditioner, tolerance: float) -> tuple[np.ndarray, int]:
    """Preconditioned CG on the columns of ``rhs`` (Ne, p) at once, each its own Krylov sequence (per-column step
    lengths), so that every product is one block product (``matmat`` (Ne, p) -> (Ne, p): solves with p
    right-hand sides on one factor); to a relative residual ``tolerance`` per column within
    ``CG_MAX_ITERATIONS``: (solutions (Ne, p), iterations taken)."""
    X = np.zeros_like(rhs)
    R = rhs.copy()
    Z = preconditioner(R)
    P = Z.copy()
    rz = np.einsum("ij,ij->j", R, Z)
    target = tolerance * np.linalg.norm(rhs, axis=0)
    iterations = 0
    for iterations in range(CG_MAX_ITERATIONS + 1):
        active = np.linalg.norm(R, axis=0) > target
        if not active.any() or iterations == CG_MAX_ITERATIONS:
            break
        AP = matmat(P[:, active])
        alpha = rz[active] / np.einsum("ij,ij->j", P[:, active], AP)
        X[:, active] += alpha * P[:, active]
        R[:, active] -= alpha * AP
        Z_active = preconditioner(R[:, active])
        rz_new = np.einsum("ij,ij->j", R[:, active], Z_active)
        P[:, active] = Z_active + (rz_new / rz[active]) * P[:, active]
        rz[active] = rz_new
    return X, iterations


# Draws of the sampled rms error (``sampled_error_std``): the variance's relative error is sqrt(2 / draws), 18 %,
# the std's half of it, as the ``rect`` benchmark's (``posterior_std.STD_SAMPLES``).
STD_SAMPLES = 64
# Each draw's solve to a relative residual of 1e-2, as the filter's own updates: its error is small beside the
# draws' sampling error (about 9 % of the std).
STD_CG_TOLERANCE = 1e-2
# The std's 65 solves share one preconditioner, built once: exact on F's 160 leading directions it takes them in
# 6 block iterations at 1 mm and 11 at 0.5 mm, where the filter's rank 40 took 35 and 62 (the sample study: the
# std in 0.85 s against 2.1 s at 1 mm, 10.3 s against 28.0 s at 0.5 mm; 320 no faster).
STD_PRECONDITIONER_RANK = 160


def sampled_error_std(linearisation: Linearisation, scale: float, Q: sp.spmatrix, prior_factor, offset: np.ndarray, *,
                      samples: int = STD_SAMPLES, seed: int = 0) -> tuple[np.ndarray, dict]:
    """``priors.error_std`` at scale: the rms error (Ne,) sqrt(diag(P F P) + b^2), P = (F + Q)^-1, b = P Q offset,
    with no Ne x Ne matrix, F = ``scale`` x the linearisation's ``normal_columns`` information. Draws s with
    covariance F (``Linearisation.information_samples``) make P s of covariance P F P, so diag(P F P) is the mean
    square of ``samples`` such solves, by block conjugate gradients preconditioned with F's
    ``STD_PRECONDITIONER_RANK`` leading directions at this information (``DataPreconditioner``, built here);
    b is one solve more. Returns (the rms error (Ne,), diagnostics: the block iterations and the seconds)."""
    started = time.perf_counter()
    rng = np.random.default_rng(seed)

    def data_columns(V):
        return scale * linearisation.normal_columns(V)

    rhs = np.column_stack([np.sqrt(scale) * linearisation.information_samples(rng, samples), Q @ offset])
    preconditioner = DataPreconditioner(data_columns, Q, prior_factor, STD_PRECONDITIONER_RANK)
    solved, iterations = block_conjugate_gradients(lambda V: data_columns(V) + Q @ V, rhs, preconditioner.solve,
                                                   STD_CG_TOLERANCE)
    std = np.sqrt(np.mean(solved[:, :samples] ** 2, axis=1) + solved[:, samples] ** 2)
    return std, {"std_cg_iterations": iterations, "std_seconds": time.perf_counter() - started}


def sparse_prior(problem: StaticProblem, settings: WallSettings) -> sp.csr_matrix:
    """The moduli's prior precision at scale: the Matérn one of ``settings.prior_length`` (mm) and std
    ``prior_std`` x theta0, or, for a length of 0 (the paper's independent elements), its diagonal."""
    std = settings.prior_std * settings.theta0
    if settings.prior_length <= 0:
        return sp.identity(problem.n_elements, format="csr") / std**2
    return matern_precision(problem.model.mesh, settings.prior_length, std)


@dataclass
class GaussNewtonMap:
    """What ``gauss_newton_map`` ends with: the estimate (Ne,) kPa, its linearisation, the prior information Q
    (Ne, Ne) sparse there with its factor, whether it converged, and the iteration's record."""

    theta: np.ndarray
    state: Linearisation
    Q: sp.csr_matrix
    prior_factor: object
    converged: bool
    history: list
    cg_iterations: list
    preconditioner_builds: int
    log_det_standard_error: float = float("nan")  # of the evidence's log determinant, where one was estimated


def gauss_newton_map(problem: StaticProblem, y: np.ndarray, r: float, information, theta0: np.ndarray,
                     start: np.ndarray, bounds: tuple, *, max_iterations: int, tolerance: float,
                     precondition: bool = True, progress=None) -> GaussNewtonMap:
    """The output error's MAP, chi^2 + |theta - theta0|^2_Q, from ``start`` (Ne,) kPa by Levenberg-Marquardt
    Gauss-Newton-Krylov (``identify_static_output_gn``), with the prior information ``information(theta)``
    (Ne, Ne) sparse taken at each iterate (IRLS for TV; a constant for a Gaussian prior): at most
    ``max_iterations`` steps, converged when a step moves theta by at most ``tolerance`` of its norm or none
    descends. ``progress(done, max_iterations)`` after each step."""
    lo, hi = bounds
    theta = np.clip(np.asarray(start, dtype=np.float64), lo, hi)
    state = Linearisation(problem, theta, y, r)
    Q = sp.csr_matrix(information(theta))
    prior_factor = factor_positive_definite(Q)
    history, cg_iterations, mu, builds, converged = [], [], DAMPING_START, 0, False
    preconditioner, slow = None, False  # the prior's alone until a solve is slow (``DataPreconditioner``)
    for it in range(max_iterations):
        objective = state.chi2 + float((theta - theta0) @ (Q @ (theta - theta0)))
        rhs = state.gradient() - Q @ (theta - theta0)  # minus half the objective's gradient
        if slow and precondition:
            # Built at this iterate: the Gauss-Newton matrix moves with theta, and one of an earlier iterate
            # preconditioned worse than the prior alone (the sample at 3 mm: 300 iterations where it took 86).
            preconditioner = DataPreconditioner(lambda V: state.r * state.normal_columns(V), Q, prior_factor,
                                                PRECONDITIONER_RANK)
            builds += 1
        accepted = None
        for _ in range(DAMPING_TRIES):
            step, iterations = conjugate_gradients(
                lambda v, mu=mu: state.normal(v) + (1.0 + mu) * (Q @ v), rhs,
                (lambda v, mu=mu: prior_factor.solve(v) / (1.0 + mu)) if preconditioner is None
                else (lambda v, mu=mu: preconditioner.solve(v, 1.0 + mu)), CG_TOLERANCE)
            cg_iterations.append(iterations)
            slow = iterations > REBUILD_AFTER_ITERATIONS
            candidate = np.clip(theta + step, lo, hi)
            taken = candidate - theta
            predicted = 2.0 * float(rhs @ taken) - float(taken @ (state.normal(taken) + Q @ taken))
            trial = Linearisation(problem, candidate, y, r)
            value = trial.chi2 + float((candidate - theta0) @ (Q @ (candidate - theta0)))
            if predicted > 0 and objective - value >= 0.25 * predicted:
                accepted = (candidate, trial)
                mu = max(mu / 3.0, DAMPING_FLOOR) if objective - value >= 0.75 * predicted else mu
                break
            mu *= 4.0
        if accepted is None:
            converged = True  # no decrease even along short, prior-shaped steps: the criterion's floor
            break
        moved = np.linalg.norm(accepted[0] - theta)
        theta, state = accepted
        history.append(theta.copy())
        if progress is not None:
            progress(it + 1, max_iterations)
        refreshed = sp.csr_matrix(information(theta))
        if (refreshed != Q).nnz:
            # TV's weights moved: the prior's factor with them. A data preconditioner built on the former Q is kept
            # (still a symmetric positive-definite one, and the weights move little from one iterate to the next)
            # until a solve is slow again: rebuilt at every iterate it took 43 % of the sample's TV run at 1 mm.
            Q, prior_factor = refreshed, factor_positive_definite(refreshed)
        if moved <= tolerance * np.linalg.norm(theta):
            converged = True
            break
    return GaussNewtonMap(theta, state, Q, prior_factor, converged, history, cg_iterations, builds)


def identify_static_output_gn(problem: StaticProblem, settings: WallSettings, *, prior: sp.spmatrix | None = None,
                              precondition: bool = True, uncertainty: bool = True, progress=None) -> IdentificationResult:
    """Output-error LS at scale (module docstring); ``prior`` the precision (Ne, Ne), by default the Matérn
    one of ``settings.prior_length`` and ``settings.prior_std`` x theta0.

    Levenberg-Marquardt on the Gauss-Newton system with the damping along the prior, (F + (1 + mu) Q) step =
    g: a large mu is a short step towards the prior's shape, and the prior-preconditioned conjugate
    gradients stay exact for the damped part. A step is taken when the objective falls by at least a quarter
    of what the quadratic model predicts (mu shrinks), else mu grows and the step is solved again.
    After a solve of more than ``REBUILD_AFTER_ITERATIONS``, the data's leading directions at the next
    iterate join the preconditioner (``DataPreconditioner``; ``precondition`` False keeps the prior's alone).
    ``uncertainty``: the per-element rms error (``sampled_error_std``; False leaves it out).
    """
    ne = problem.n_elements
    sigma_u = displacement_noise_std(problem, settings)
    theta0 = np.full(ne, float(settings.theta0))
    Q = sparse_prior(problem, settings) if prior is None else sp.csr_matrix(prior)
    bounds = (settings.bounds[0] * settings.theta0, settings.bounds[1] * settings.theta0)
    fit = gauss_newton_map(problem, measured_rows(problem), 1.0 / sigma_u**2, lambda _: Q, theta0, theta0, bounds,
                           max_iterations=settings.max_iterations, tolerance=STEP_TOLERANCE, precondition=precondition,
                           progress=progress)
    diagnostics = {"ls_residual": "output", "solver": "gauss-newton-krylov", "prior": "matern"}
    return map_result("ls", problem, settings, fit, sigma_u, 1.0, diagnostics, uncertainty=uncertainty)


def map_result(method: str, problem: StaticProblem, settings: WallSettings, fit: GaussNewtonMap, sigma_u: float,
               gain: float, diagnostics: dict, *, uncertainty: bool = True) -> IdentificationResult:
    """``method``'s result at the estimate ``fit.theta``: the checks, the counts and (``uncertainty``) the
    per-element rms error of the information Q + gain r F at it (``sampled_error_std``)."""
    theta, state = fit.theta, fit.state
    lo, hi = settings.bounds[0] * settings.theta0, settings.bounds[1] * settings.theta0
    reason = check_estimate(theta, int(problem.frames[-1]), 0)
    diagnostics = {"diverged": bool(reason), "reason": reason, "noise_std": sigma_u, "iterations": len(fit.history),
                   "cg_iterations": fit.cg_iterations, "preconditioner_builds": fit.preconditioner_builds,
                   "chi2_per_measurement": state.chi2 / (len(problem.frames) * len(state.residual)),
                   "at_bounds": int(np.count_nonzero((theta <= lo) | (theta >= hi)))} | diagnostics
    history = np.array(fit.history) if fit.history else theta[None, :]
    # The rms error sampled, not from a low-rank posterior: 60 of 192 generalised eigenpairs underestimated the
    # dense one by up to 47 % on the test ring (the data inform many directions weakly).
    std = None
    if uncertainty:
        std, notes = sampled_error_std(state, gain * state.r, fit.Q, fit.prior_factor, theta - settings.theta0)
        diagnostics.update(notes)
    return IdentificationResult(method, theta, history, diagnostics, settings.to_dict(), std)


def frame_blocks(count: int, growth: int = 2) -> list[range]:
    """Consecutive blocks of ``count`` frames growing ``growth``-fold in length (1, 2, 4, ...; 1: a block per
    frame): the frames whose information the matrix-free filter keeps at one linearisation."""
    blocks, start, size = [], 0, 1
    while start < count:
        blocks.append(range(start, min(count, start + size)))
        start, size = start + size, growth * size
    return blocks


def identify_static_filter_matrix_free(method: str, problem: StaticProblem, settings: WallSettings, *,
                                       prior: sp.spmatrix | None = None, reference: np.ndarray | None = None,
                                       growth: int = 2, precondition: bool = True, uncertainty: bool = True,
                                       progress=None) -> IdentificationResult:
    """EKF / NPFSI in information form (``static._filter``) without the dense Ne x Ne information: frame by
    frame, theta_k = theta_{k-1} + Lambda_k^-1 r H_k^T (y_k - h_k) with Lambda_k = Q + g r sum_{j<=k} H_j^T H_j
    (g = 1 - 1/gamma^2 for NPFSI's information form, 1 for the EKF), applied through the load components and
    solved by prior-preconditioned conjugate gradients. The dense filter keeps each H_j at its own frame's
    estimate (``growth`` 1 reproduces it); here the frames' information is kept in blocks growing in length
    (``frame_blocks``), each re-linearised at the estimate while it fills and frozen at its last frame's, so
    that a product costs two solves per block (about log of the frames). ``precondition``: once a frame's
    solve takes more than ``REBUILD_AFTER_ITERATIONS``, the next frames' are preconditioned with the data's
    leading directions as well (``DataPreconditioner``); False keeps the prior alone. ``uncertainty``: the
    per-element rms error (``sampled_error_std``, every frame linearised at the estimate; False leaves it out).
    ``reference`` (Ne,) kPa: every frame linearised once about it instead (``static.reference_linearisation``, as
    the dense filter runs with the TV prior: about its LS MAP), one factorisation for the whole run."""
    ne = problem.n_elements
    sigma_u = displacement_noise_std(problem, settings)
    r = 1.0 / (sigma_u**2 * (1.0 + settings.process_std**2))
    gain = 1.0 - settings.error_weight / settings.gamma**2 if method == "npfsi" else 1.0
    theta0 = np.full(ne, float(settings.theta0))
    Q = sparse_prior(problem, settings) if prior is None else sp.csr_matrix(prior)
    prior_factor = factor_positive_definite(Q)
    lo, hi = settings.bounds[0] * settings.theta0, settings.bounds[1] * settings.theta0
    y = measured_rows(problem)
    theta, history, cg_iterations, frozen = theta0.copy(), [], [], []
    preconditioner, rebuilt = prior_factor.solve, 0
    fixed = None if reference is None else Linearisation(problem, np.asarray(reference, np.float64), y, r)
    for block in frame_blocks(len(problem.frames), growth):
        for i in block:
            if fixed is None:
                state = Linearisation(problem, theta, y, r)
                seen = state.C[block.start: i + 1]
                kept = frozen + [(state, seen.T @ seen)]
                residual = state.residual[:, i]
            else:  # h_i(theta) = h_i(reference) + H_i (theta - reference), every H_i at the reference
                state, seen = fixed, fixed.C[: i + 1]
                kept = [(state, seen.T @ seen)]
                residual = state.residual[:, i] - state.tangent(theta - reference)[:, i]
            rhs = r * state.component_adjoint(residual[:, None] * state.C[i][None, :])
            step, iterations = conjugate_gradients(lambda v, kept=kept: Q @ v + gain * r * sum(
                lin.component_adjoint(lin.component_tangents(v) @ mixing) for lin, mixing in kept), rhs,
                preconditioner, FILTER_CG_TOLERANCE)
            cg_iterations.append(iterations)
            if iterations > REBUILD_AFTER_ITERATIONS and precondition:
                data = DataPreconditioner(lambda V, kept=kept: gain * r * sum(
                    lin.normal_columns(V, mixing) for lin, mixing in kept), Q, prior_factor, PRECONDITIONER_RANK)
                preconditioner, rebuilt = data.solve, rebuilt + 1
            theta = np.clip(theta + step, lo, hi)
            history.append(theta.copy())
            if progress is not None:
                progress(i + 1, len(problem.frames))
        frozen.append(kept[-1])
    reason = check_estimate(theta, int(problem.frames[-1]), 0)
    diagnostics = {"diverged": bool(reason), "reason": reason, "noise_std": sigma_u, "solver": "matrix-free filter",
                   "prior": "matern", "cg_iterations": cg_iterations, "preconditioner_builds": rebuilt,
                   "at_bounds": int(np.count_nonzero((theta <= lo) | (theta >= hi)))}
    # priors.error_std of the information Q + g r sum_k H_k^T H_k with every frame linearised at the final
    # estimate (the Laplace approximation there), not at the blocks' kept estimates as the filter's own
    # information is: the same calibration at an eighth of the cost at 1 mm (the sample study, 3 mm, true motion:
    # +-2 std covered 94.3 % of the errors, 95.3 % from the blocks', 88.0 % the dense filter's; 1 mm tracked:
    # 3.8 s against 12.1 s).
    std = None
    if uncertainty:
        std, notes = sampled_error_std(Linearisation(problem, theta, y, r), gain * r, Q, prior_factor, theta - theta0)
        diagnostics.update(notes)
    return IdentificationResult(method, theta, np.array(history), diagnostics, settings.to_dict(), std)
