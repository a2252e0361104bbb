"""The model's motion between two frames: Newmark average-acceleration substeps.

The frames are too far apart (dt) to resolve every mode the data hold (the benchmark's
step in top acceleration at t = 0 excites modes above the frame Nyquist rate), so an
integral such as int U dt between frames cannot come from interpolation alone. Given a
modulus estimate, the model itself fills the gap: from a state at frame k it integrates
M a + C v + K u = R with ``substeps`` Newmark steps, the prescribed dofs following the
cubic Hermite interpolant of their frame values and the loads linear between frames.

The Newmark scheme is the trapezoidal rule on the first-order form, so over a frame
interval it satisfies exactly

    M (V_{k+1} - V_k) + C (U_{k+1} - U_k) + K T_k[u] = T_k[R],
    T_k[u] = sum_j h/2 (u_j + u_{j+1})  (the trapezoidal sum of the substeps),

which is the regression row of LS and FSDI with T_k[u] in place of int U dt.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.linalg as la
from scipy.sparse import diags as sp_diags

from elastomap.stages.fem.solvers import symmetric_factor
from elastomap.stages.identify.problem import IdentificationProblem

DENSE_LIMIT = 1500  # free dofs up to which the substep matrix is factorised densely


def hermite_point(p: float, dt: float, Uk, Vk, Uk1, Vk1):
    """Cubic Hermite value and slope at fraction p of the interval."""
    value = (2 * p**3 - 3 * p**2 + 1) * Uk + dt * (p**3 - 2 * p**2 + p) * Vk + (-2 * p**3 + 3 * p**2) * Uk1 + dt * (p**3 - p**2) * Vk1
    slope = ((6 * p**2 - 6 * p) * Uk + dt * (3 * p**2 - 4 * p + 1) * Vk + (-6 * p**2 + 6 * p) * Uk1 + dt * (3 * p**2 - 2 * p) * Vk1) / dt
    return value, slope


@dataclass(frozen=True)
class BridgeResult:
    """End state (free dofs) and trapezoidal sums (all dofs) of one frame interval.

    With sensitivities: the derivatives of the free-dof end state and of the free part
    of T_k[u] with respect to theta, each (nf, Ne).
    """

    u_end: np.ndarray  # (nf,)
    v_end: np.ndarray  # (nf,)
    sum_u: np.ndarray  # (n_dofs,) T_k[u]
    sum_v: np.ndarray  # (n_dofs,) T_k[v]
    du_end: np.ndarray | None = None
    dv_end: np.ndarray | None = None
    dsum_u: np.ndarray | None = None
    dsum_v: np.ndarray | None = None
    trajectory: np.ndarray | None = None  # (substeps + 1, n_dofs): u + beta v at each substep, all dofs


class NewmarkBridge:
    """Newmark substeps of the problem's model for one modulus estimate theta (Ne,).

    Builds and factorises the free-dof matrices once; :meth:`advance` then costs
    ``substeps`` sparse triangular solves. Up to ``dense_up_to`` free dofs the substep matrix is
    factorised densely instead: the tangents of every modulus are many right-hand sides, which a dense
    Cholesky solves on BLAS-3; one right-hand side at a time (the matrix-free sweeps) wants 0.
    """

    def __init__(self, problem: IdentificationProblem, theta: np.ndarray, substeps: int, *,
                 dense_up_to: int = DENSE_LIMIT):
        self.problem = problem
        self.substeps = int(substeps)
        f = problem.free
        self.prescribed = np.setdiff1d(np.arange(problem.model.n_dofs), f)
        K = problem.model.stiffness(theta)
        m = problem.mass_diagonal()
        self.m = m
        self.K_ff = K[f][:, f].tocsc()
        self.K_fp = K[f][:, self.prescribed].tocsc()
        self.h = problem.dt / self.substeps
        h, a, b = self.h, problem.alpha, problem.beta
        S = sp_diags((1 + 0.5 * h * a) * m) + (0.5 * h * b + 0.25 * h * h) * self.K_ff
        if len(f) <= dense_up_to:
            # Small systems with many right-hand sides (the tangents): dense Cholesky runs on BLAS-3.
            factor = la.cho_factor(S.toarray())
            self.solve = lambda rhs: la.cho_solve(factor, rhs)
        else:
            self.solve = symmetric_factor(S).solve
        # Free-row index of every element dof (-1 where prescribed), for dense G_f.
        row_of = np.full(problem.model.n_dofs, -1)
        row_of[f] = np.arange(len(f))
        rows = row_of[problem.model.dofs]  # (Ne, nd)
        self._g_keep = rows >= 0
        self._g_rows = rows[self._g_keep]
        self._g_cols = np.broadcast_to(np.arange(problem.n_elements)[:, None], rows.shape)[self._g_keep]

    def boundary(self, k: int, p: float):
        """Prescribed (u_p, v_p) at fraction p of interval k."""
        P, pr = self.problem, self.prescribed
        if P.boundary_motion is not None:
            up, vp = P.boundary_motion(P.times[k] + p * P.dt)
            return np.asarray(up, dtype=np.float64), np.asarray(vp, dtype=np.float64)
        return hermite_point(p, P.dt, P.U[k, pr], P.V[k, pr], P.U[k + 1, pr], P.V[k + 1, pr])

    def _sensitivity_force(self, u_f, up, v_f, vp):
        """-dF/dtheta of the internal force K u + beta K v: -G_f(u + beta v), dense (nf, Ne)."""
        P, f, pr = self.problem, self.problem.free, self.prescribed
        field = np.empty(P.model.n_dofs)
        field[f] = u_f + P.beta * v_f
        field[pr] = up + P.beta * vp
        values = P.model.element_forces(field)  # (Ne, nd)
        out = np.zeros((len(f), P.n_elements))
        # Within one element column every row appears once, so plain assignment suffices.
        out[self._g_rows, self._g_cols] = -values[self._g_keep]
        return out

    def _acceleration_rhs(self, R_f, u_f, v_f, up, vp):
        P = self.problem
        return R_f - P.alpha * self.m * v_f - P.beta * (self.K_ff @ v_f + self.K_fp @ vp) - self.K_ff @ u_f - self.K_fp @ up

    def advance(
        self,
        k: int,
        u_f: np.ndarray,
        v_f: np.ndarray,
        *,
        sensitivities: bool = False,
        du0: np.ndarray | None = None,
        dv0: np.ndarray | None = None,
        state_tangent: bool = False,
        trajectory: bool = False,
    ) -> BridgeResult:
        """Integrate from frame k (free-dof state u_f, v_f) to frame k+1.

        With ``sensitivities`` it also carries d(u, v, a)/dtheta through the substeps (the
        tangent of the same Newmark scheme), starting from du0, dv0 (nf, Ne; zero if omitted).
        With ``state_tangent`` as well, the tangents gain 2 nf leading columns: the
        derivatives with respect to the initial (u_f, v_f), so that the result's du_end,
        dv_end are the rows [d/du0, d/dv0, d/dtheta] of the transition's Jacobian.
        With ``trajectory`` the result keeps u + beta v at every substep (``modal`` needs it).
        """
        P, f, pr = self.problem, self.problem.free, self.prescribed
        h = self.h
        Rk, Rk1 = P.load(k)[f], P.load(k + 1)[f]
        up, vp = self.boundary(k, 0.0)
        a_f = self._acceleration_rhs(Rk, u_f, v_f, up, vp) / self.m
        nf = len(f)
        lead = 2 * nf if state_tangent else 0

        def tangent_rhs(u_f, up, v_f, vp, su, sv):
            """-(dK/dtheta u + beta dK/dtheta v) - alpha M sv - K (su + beta sv), one sparse product."""
            rhs = -(P.alpha * self.m[:, None]) * sv - self.K_ff @ (su + P.beta * sv)
            rhs[:, lead:] += self._sensitivity_force(u_f, up, v_f, vp)
            return rhs

        if sensitivities:
            ne = P.n_elements
            su = np.zeros((nf, ne)) if du0 is None else np.array(du0)
            sv = np.zeros((nf, ne)) if dv0 is None else np.array(dv0)
            if lead:
                su = np.hstack([np.eye(nf), np.zeros((nf, nf)), su])
                sv = np.hstack([np.zeros((nf, nf)), np.eye(nf), sv])
            sa = tangent_rhs(u_f, up, v_f, vp, su, sv) / self.m[:, None]
            ssum = np.zeros_like(su)
            ssum_v = np.zeros_like(su)
        sum_u = np.zeros(P.model.n_dofs)
        sum_v = np.zeros(P.model.n_dofs)
        u_prev = np.empty(P.model.n_dofs)
        v_prev = np.empty(P.model.n_dofs)
        u_prev[f], u_prev[pr], v_prev[f], v_prev[pr] = u_f, up, v_f, vp
        path = [u_prev + P.beta * v_prev] if trajectory else None
        for s in range(1, self.substeps + 1):
            p = s / self.substeps
            up, vp = self.boundary(k, p)
            R = (1 - p) * Rk + p * Rk1
            u_pred = u_f + h * v_f + 0.25 * h * h * a_f
            v_pred = v_f + 0.5 * h * a_f
            # Solve the substep for a_{n+1}: S a = R - C v_pred - K u_pred with the boundary at t_{n+1}.
            a_f = self.solve(self._acceleration_rhs(R, u_pred, v_pred, up, vp))
            u_f = u_pred + 0.25 * h * h * a_f
            v_f = v_pred + 0.5 * h * a_f
            if sensitivities:
                # Differentiate M a + C v + K u = R at the new step; dK/dtheta u = G(u).
                su_pred = su + h * sv + 0.25 * h * h * sa
                sv_pred = sv + 0.5 * h * sa
                sa = self.solve(tangent_rhs(u_f, up, v_f, vp, su_pred, sv_pred))
                su_new = su_pred + 0.25 * h * h * sa
                sv_new = sv_pred + 0.5 * h * sa
                ssum += 0.5 * h * (su + su_new)
                ssum_v += 0.5 * h * (sv + sv_new)
                su, sv = su_new, sv_new
            u_next = np.empty_like(u_prev)
            v_next = np.empty_like(v_prev)
            u_next[f], u_next[pr], v_next[f], v_next[pr] = u_f, up, v_f, vp
            sum_u += 0.5 * h * (u_prev + u_next)
            sum_v += 0.5 * h * (v_prev + v_next)
            u_prev, v_prev = u_next, v_next
            if trajectory:
                path.append(u_next + P.beta * v_next)
        path = np.array(path) if trajectory else None
        if sensitivities:
            return BridgeResult(u_f, v_f, sum_u, sum_v, su, sv, ssum, ssum_v, path)
        return BridgeResult(u_f, v_f, sum_u, sum_v, trajectory=path)
