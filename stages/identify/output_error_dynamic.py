"""The dynamic output error matrix-free: its tangent and adjoint through the Newmark substeps.

The model's motion x_k(theta) (free-dof displacement and velocity at frame k) comes from
``bridge.NewmarkBridge``'s substeps from a known initial state. The output-error least squares
(``ls_regularised``) needs J_k = dx_k/dtheta; the dense path builds every column (Ne tangents
carried through the run, in modal coordinates). Here J is never formed:

* the tangent J d for one direction d (Ne,) is one linear sweep of the same substeps, its source
  at each substep -K(d)_f (u + beta v) (K is linear in the moduli, so dK/dtheta d = K(d));
* the adjoint J^T w for weights w_k on the frames is one backward sweep of the transposed
  substeps, and g_e = -sum_n mu_n . K_e (u_n + beta v_n) gathers it element by element;

each sweep costs the forward run's sparse solves, O(dofs) per substep with the factor of the
substep matrix S = (1 + h alpha / 2) M + (h beta / 2 + h^2 / 4) K_ff computed once. So the
Gauss-Newton gradient J^T R^-1 r costs one adjoint sweep and a Gauss-Newton Hessian-vector product
J^T R^-1 J d one tangent and one adjoint sweep, with no dense Ne x Ne or dofs x Ne matrix.
The trajectory u + beta v at every substep is kept for the sweeps ((frames x substeps, dofs)).
"""
from __future__ import annotations

import numpy as np

from elastomap.stages.identify.bridge import NewmarkBridge
from elastomap.stages.identify.priors import initial_state_prior
from elastomap.stages.identify.problem import IdentificationProblem
from elastomap.stages.identify.settings import IdentifierSettings, measurement_noise

GATHER_ROWS = 64  # trajectory rows (frames x (substeps + 1)) the adjoint contracts in one batched product


def noise_and_start(problem: IdentificationProblem, settings: IdentifierSettings) -> tuple[float, float, np.ndarray]:
    """(sigma_u mm, sigma_v mm/s, the initial state x0 (2 nf,)) of the output error for ``settings``."""
    sigma_u, sigma_v = measurement_noise(problem, settings)
    R = np.concatenate([np.full(problem.n_free, sigma_u**2), np.full(problem.n_free, sigma_v**2)])
    return sigma_u, sigma_v, initial_state_prior(problem, settings, R)[0]


class DynamicOutputError:
    """The output error of ``problem``'s model at the moduli theta (Ne,) kPa from the free-dof state
    x0 (2 nf,), with measurement stds sigma_u (mm) and sigma_v (mm/s).

    Attributes after construction: ``U``, ``V`` (n_frames, nf) the model's motion (frame 0 = x0),
    ``residual_u``, ``residual_v`` (n_frames - 1, nf) the whitened residuals (y_k - x_k) / sigma of
    frames 1.., ``chi2`` their sum of squares. Without ``sweeps`` the trajectory the tangent and adjoint
    need ((n_frames - 1) (substeps + 1) n_dofs numbers) is not kept: the misfit alone.
    """

    def __init__(self, problem: IdentificationProblem, theta: np.ndarray, x0: np.ndarray, sigma_u: float,
                 sigma_v: float, substeps: int, *, sweeps: bool = True):
        self.problem, self.sigma = problem, (float(sigma_u), float(sigma_v))
        self.bridge = NewmarkBridge(problem, np.asarray(theta, dtype=np.float64), substeps, dense_up_to=0)
        nf, f = problem.n_free, problem.free
        self.U, self.V = np.empty((problem.n_frames, nf)), np.empty((problem.n_frames, nf))
        self.U[0], self.V[0] = x0[:nf], x0[nf:]
        paths = []
        for k in range(problem.n_frames - 1):
            moved = self.bridge.advance(k, self.U[k], self.V[k], trajectory=sweeps)
            self.U[k + 1], self.V[k + 1] = moved.u_end, moved.v_end
            paths.append(moved.trajectory)
        # (n_frames - 1, substeps + 1, n_dofs): u + beta v, boundary included
        self.paths = np.array(paths) if sweeps else None
        self.residual_u = (problem.U[1:, f] - self.U[1:]) / sigma_u
        self.residual_v = (problem.V[1:, f] - self.V[1:]) / sigma_v
        self.chi2 = float(np.sum(self.residual_u**2) + np.sum(self.residual_v**2))

    def _constants(self):
        if self.paths is None:
            raise ValueError("this motion was run without its trajectory (sweeps=False): no tangent or adjoint")
        b = self.bridge
        P = self.problem
        return b.h, 0.25 * b.h * b.h, 0.5 * b.h, P.alpha, P.beta, b.m, b.K_ff

    def tangent(self, direction: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(dU, dV), each (n_frames - 1, nf): J d for frames 1.., the model motion's derivative along d (Ne,)."""
        direction = np.asarray(direction, dtype=np.float64)
        h, c1, c2, alpha, beta, m, K = self._constants()
        nf, n = self.problem.n_free, self.problem.n_frames - 1
        # K is linear in the moduli: every substep's source -K(d)_f w_j is one sparse product, a frame's at once.
        stiffness_along = self.problem.model.stiffness(direction)[self.problem.free]
        du, dv = np.zeros(nf), np.zeros(nf)
        out_u, out_v = np.empty((n, nf)), np.empty((n, nf))
        for k in range(n):
            sources = -(stiffness_along @ self.paths[k].T)  # (nf, substeps + 1)
            da = (-alpha * m * dv - K @ (du + beta * dv) + sources[:, 0]) / m
            for j in range(1, self.bridge.substeps + 1):
                du_p, dv_p = du + h * dv + c1 * da, dv + c2 * da
                da = self.bridge.solve(-alpha * m * dv_p - K @ (du_p + beta * dv_p) + sources[:, j])
                du, dv = du_p + c1 * da, dv_p + c2 * da
            out_u[k], out_v[k] = du, dv
        return out_u, out_v

    def adjoint(self, weight_u: np.ndarray, weight_v: np.ndarray) -> np.ndarray:
        """J^T w (Ne,): sum_k dU_k/dtheta^T weight_u[k] + dV_k/dtheta^T weight_v[k], frames 1..; weights
        (n_frames - 1, nf). One backward sweep of the transposed substeps.

        Each substep's source contributes -mu_j[e]^T K'_e w_j[e] to element e; summed over the sweep that is
        -<K'_e, sum_j mu_j[e] w_j[e]^T>, so the outer products are accumulated a frame at a time and contracted
        with the unit element stiffness once.
        """
        h, c1, c2, alpha, beta, m, K = self._constants()
        model, free = self.problem.model, self.problem.free
        nf, n, substeps = self.problem.n_free, self.problem.n_frames - 1, self.bridge.substeps
        lu, lv = np.zeros(nf), np.zeros(nf)
        outer = np.zeros(model.unit_stiffness.shape)  # (Ne, nd, nd): sum_j mu_j[e] w_j[e]^T
        # A block of frames' multipliers and trajectory rows is contracted at once: one batched product
        # per block instead of one per frame (the per-call cost dominates with few substeps).
        rows_per_block = max(1, GATHER_ROWS // (substeps + 1))
        block_mu, block_frames = [], []

        def flush():
            if block_frames:
                mu = np.concatenate(block_mu)[:, model.dofs]  # (rows, Ne, nd)
                path = self.paths[block_frames].reshape(-1, model.n_dofs)[:, model.dofs]
                outer[...] += np.matmul(mu.transpose(1, 2, 0), path.transpose(1, 0, 2))
                block_mu.clear()
                block_frames.clear()

        for k in range(n - 1, -1, -1):
            multipliers = np.zeros((substeps + 1, model.n_dofs))  # frame k's mu_j on every dof, 0 where prescribed
            lu, lv, la = lu + weight_u[k], lv + weight_v[k], np.zeros(nf)
            for j in range(substeps, 0, -1):
                # du_j = du_p + c1 da_j, dv_j = dv_p + c2 da_j, S da_j = q_j
                lq = self.bridge.solve(la + c1 * lu + c2 * lv)
                multipliers[j, free] = lq
                Klq = K @ lq
                lu_p, lv_p = lu - Klq, lv - alpha * m * lq - beta * Klq
                # du_p = du + h dv + c1 da, dv_p = dv + c2 da (the previous substep's state)
                lu, lv, la = lu_p, h * lu_p + lv_p, c1 * lu_p + c2 * lv_p
            # da_0 = (-alpha m dv - K (du + beta dv) + s_0) / m at the interval's start
            lq = la / m
            multipliers[0, free] = lq
            Klq = K @ lq
            lu, lv = lu - Klq, lv - alpha * m * lq - beta * Klq
            block_mu.append(multipliers)
            block_frames.append(k)
            if len(block_frames) >= rows_per_block:
                flush()
        flush()
        return -np.einsum("eij,eij->e", model.unit_stiffness, outer)

    def gradient(self) -> np.ndarray:
        """g = J^T R^-1 (y - x) (Ne,), the Gauss-Newton gradient (half the negative gradient of chi^2)."""
        su, sv = self.sigma
        return self.adjoint(self.residual_u / su, self.residual_v / sv)

    def gauss_newton_product(self, direction: np.ndarray) -> np.ndarray:
        """F d = J^T R^-1 J d (Ne,), the Fisher information applied to d (one tangent, one adjoint sweep)."""
        su, sv = self.sigma
        du, dv = self.tangent(direction)
        return self.adjoint(du / su**2, dv / sv**2)
