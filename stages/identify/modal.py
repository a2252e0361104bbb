"""The Jacobian of the Newmark frame transition in the model's modal coordinates.

The EKF (and the dense NPFSI with its own regressor) need, every frame, the Jacobian of
``bridge``'s ``substeps`` Newmark steps, Phi = [[dx/dx0, dx/dtheta], [0, I]] with
x = (u_f, v_f). Pushing the identity through the substeps (``NewmarkBridge.advance`` with
``state_tangent``) costs ``substeps`` solves with 2 nf + Ne right-hand sides: O(substeps nf^2 n)
with a dense factor, most of the EKF's time. The structure allows far less.

With the lumped mass m and Rayleigh damping C = alpha M + beta K_ff, the generalised
eigenproblem K_ff phi_i = lambda_i M phi_i (Phi^T M Phi = I, one symmetric eigendecomposition
of M^-1/2 K_ff M^-1/2) diagonalises M, C, K_ff and the substep matrix
S = (1 + h alpha / 2) M + (h beta / 2 + h^2 / 4) K_ff at once. In modal coordinates
(u = Phi xi) the tangent recursion of ``bridge`` splits into nf scalar recursions, one per mode:

    a_0 = -alpha v_0 - lambda (u_0 + beta v_0) + f_0,
    for s = 1..S:  u' = u + h v + h^2/4 a,  v' = v + h/2 a,
                   a = (-alpha v' - lambda (u' + beta v') + f_s) / s_i,  s_i = 1 + h alpha/2 + (h beta/2 + h^2/4) lambda,
                   u = u' + h^2/4 a,  v = v' + h/2 a,

linear in (u_0, v_0, f_0 .. f_S). The input f_s = Phi^T g_s is the modal force of the
modulus tangent, g_s = -G_f(w_s) with w_s = u_s + beta v_s the model's (full-dof) state at
substep s; for the state tangent it is zero. Running the scalar recursion on unit inputs gives
per mode the coefficients c (``modal_coefficients``), and then exactly (to round-off):

    dx/dx0 = [[Phi diag(c_uu) Phi^T M, Phi diag(c_uv) Phi^T M],
              [Phi diag(c_vu) Phi^T M, Phi diag(c_vv) Phi^T M]],
    du/dtheta_e = Phi [sum_s c_u,s (Phi^T g_s)_e] = -Phi [phi_i,e^T K'_e (sum_s c_u,is w_s)_e]_i,

the last because column e of G_f(w) is element e's unit-modulus force K'_e w_e: the mode-
weighted trajectory W_u = C_u (nf, S+1) @ w (S+1, n_dofs) contracts with K'_e element by element
(O(nf Ne nd^2)). Cost per frame: one dense eigendecomposition (about 9 nf^3 flops) and a few
products of nf^3 and nf^2 Ne flops, against ``substeps`` (2 nf + Ne) nf^2 of the tangent sweep.
"""
from __future__ import annotations

import numpy as np
import scipy.linalg as la

from elastomap.stages.identify.bridge import NewmarkBridge


def mass_modes(bridge: NewmarkBridge) -> tuple[np.ndarray, np.ndarray]:
    """(lambda (nf,), Phi (nf, nf)) with K_ff Phi = M Phi diag(lambda), Phi^T M Phi = I."""
    scale = 1.0 / np.sqrt(bridge.m)
    A = bridge.K_ff.toarray()
    A *= scale[:, None]
    A *= scale[None, :]
    lam, V = la.eigh(A, overwrite_a=True, driver="evd")
    return lam, scale[:, None] * V


def modal_coefficients(lam: np.ndarray, h: float, substeps: int, alpha: float, beta: float) -> dict:
    """Coefficients of the scalar recursions of the module docstring, per mode.

    Returns ``uu``, ``uv``, ``vu``, ``vv`` (nf,): d(u_S, v_S)/d(u_0, v_0); ``force_u``,
    ``force_v`` (nf, substeps + 1): d(u_S, v_S)/d f_s.
    """
    n_inputs = 2 + substeps + 1  # u_0, v_0, f_0 .. f_S
    u = np.zeros((len(lam), n_inputs))
    v = np.zeros_like(u)
    u[:, 0] = 1.0
    v[:, 1] = 1.0
    damping = alpha + beta * lam
    a = -damping[:, None] * v - lam[:, None] * u
    a[:, 2] += 1.0
    s_i = 1.0 + 0.5 * h * alpha + (0.5 * h * beta + 0.25 * h * h) * lam
    for s in range(1, substeps + 1):
        u_pred = u + h * v + 0.25 * h * h * a
        v_pred = v + 0.5 * h * a
        a = -damping[:, None] * v_pred - lam[:, None] * u_pred
        a[:, 2 + s] += 1.0
        a /= s_i[:, None]
        u = u_pred + 0.25 * h * h * a
        v = v_pred + 0.5 * h * a
    return {"uu": u[:, 0], "uv": u[:, 1], "vu": v[:, 0], "vv": v[:, 1], "force_u": u[:, 2:], "force_v": v[:, 2:]}


def mode_element_stiffness(bridge: NewmarkBridge, modes_full: np.ndarray) -> np.ndarray:
    """[phi_i,e^T K'_e]_(i, e, b), (nf, Ne, nd): the modes' unit-modulus element forces, for a fixed theta.

    Computed once per set of modes; every modal force of the module docstring is then one product
    per element dof (:func:`contract_modal_forces`).
    """
    model = bridge.problem.model
    return np.einsum("iea,eab->ieb", modes_full[:, model.dofs], model.unit_stiffness, optimize=True)


def contract_modal_forces(mode_stiffness: np.ndarray, dofs: np.ndarray, weighted: np.ndarray) -> np.ndarray:
    """[phi_i,e^T K'_e W_i,e]_(i, e), (..., nf, Ne), for weighted W (..., nf, n_dofs) and
    :func:`mode_element_stiffness`."""
    return np.einsum("ieb,...ieb->...ie", mode_stiffness, weighted[..., dofs])


class ModalTransition:
    """Mean and Jacobian of ``bridge.advance`` from frame k (``__call__``), with what depends on the
    moduli alone (the modes, the scalar recursions' coefficients, Jx, the modes' element forces)
    computed once: a filter linearised about a fixed reference calls it every frame with the same
    bridge (``filtering.transition``). Jx does not depend on k (the frame interval is constant)."""

    def __init__(self, bridge: NewmarkBridge):
        problem = bridge.problem
        self.bridge = bridge
        lam, self.modes = mass_modes(bridge)
        self.lam = lam
        self.coefficients = c = modal_coefficients(lam, bridge.h, bridge.substeps, problem.alpha, problem.beta)
        mass_modes_t = self.modes.T * bridge.m[None, :]  # Phi^T M, (nf, nf)
        nf = len(lam)
        self.Jx = np.empty((2 * nf, 2 * nf))
        for rows, (first, second) in ((slice(0, nf), ("uu", "uv")), (slice(nf, 2 * nf), ("vu", "vv"))):
            self.Jx[rows, :nf] = self.modes @ (c[first][:, None] * mass_modes_t)
            self.Jx[rows, nf:] = self.modes @ (c[second][:, None] * mass_modes_t)
        modes_full = np.zeros((nf, problem.model.n_dofs))
        modes_full[:, problem.free] = self.modes.T
        self.mode_stiffness = mode_element_stiffness(bridge, modes_full)

    def __call__(self, k: int, u_f: np.ndarray, v_f: np.ndarray, regressor: tuple[np.ndarray, np.ndarray] | None = None,
                 *, regressor_path: np.ndarray | None = None):
        """(x^- (2nf,), Jx (2nf, 2nf), Jt (2nf, Ne)) from the free-dof state (u_f, v_f) (nf,) each at frame k;
        with ``regressor`` (u, v) (nf,) each, Jt on that motion from frame k (``modal_transition``), or with
        ``regressor_path`` (substeps + 1, n_dofs) on that motion's u + beta v over the interval, already known
        (``modal_motion``'s trajectory)."""
        bridge, c = self.bridge, self.coefficients
        moved = bridge.advance(k, u_f, v_f, trajectory=regressor_path is None and regressor is None)
        if regressor_path is not None:
            w = regressor_path
        else:
            w = moved.trajectory if regressor is None else bridge.advance(k, *regressor, trajectory=True).trajectory
        # w (S+1, n_dofs): u_s + beta v_s
        forces = contract_modal_forces(self.mode_stiffness, bridge.problem.model.dofs,
                                       np.stack([c["force_u"], c["force_v"]]) @ w)
        Jt = -np.vstack([self.modes @ forces[0], self.modes @ forces[1]])
        return np.concatenate([moved.u_end, moved.v_end]), self.Jx.copy(), Jt


def modal_transition(bridge: NewmarkBridge, k: int, u_f: np.ndarray, v_f: np.ndarray,
                     regressor: tuple[np.ndarray, np.ndarray] | None = None):
    """Mean and Jacobian of ``bridge.advance`` from frame k: (x^- (2nf,), Jx (2nf, 2nf), Jt (2nf, Ne)).

    Equal to the tangent sweep of ``advance(..., sensitivities=True, state_tangent=True)``
    to round-off (tested), at a fraction of its cost (module docstring). With ``regressor``
    (u, v) (nf,) each, Jt is evaluated on that motion from frame k instead of (u_f, v_f): Jt is
    linear in the motion, and the filters give it the model's noise-free motion
    (``filtering.reference_motion``).
    """
    return ModalTransition(bridge)(k, u_f, v_f, regressor)


def boundary_path(bridge: NewmarkBridge) -> tuple[np.ndarray, np.ndarray]:
    """The prescribed dofs' displacement and velocity at every substep of every frame interval,
    (n_frames - 1, substeps + 1, n_prescribed) each, as ``bridge.advance`` takes them."""
    path = [[bridge.boundary(k, s / bridge.substeps) for s in range(bridge.substeps + 1)]
            for k in range(bridge.problem.n_frames - 1)]
    return (np.array([[u for u, _ in row] for row in path]), np.array([[v for _, v in row] for row in path]))


def modal_motion(bridge: NewmarkBridge, x0: np.ndarray, *, modes: tuple | None = None, trajectory: bool = False):
    """The model's motion from the free-dof state x0 (2 nf,) by ``bridge``'s Newmark substeps, run in modal
    coordinates: (U, V) (n_frames, nf), frame 0 being x0, and with ``trajectory`` W (n_frames - 1,
    substeps + 1, n_dofs), u + beta v at every substep of every interval (all dofs; as
    ``advance(..., trajectory=True)``), else None.

    The substep recursion of the module docstring with the forcing f_s = Phi^T (R_s - K_fp (u_p + beta v_p)_s)
    of the loads and the prescribed motion: nf scalar recursions advanced together, O(nf) per substep
    against ``advance``'s solve and sparse products (equal to round-off, tested). ``modes``: (lambda, Phi)
    of ``mass_modes`` where already computed.
    """
    problem = bridge.problem
    f, nf, n, S, h = problem.free, problem.n_free, problem.n_frames - 1, bridge.substeps, bridge.h
    lam, Phi = mass_modes(bridge) if modes is None else modes
    fraction = np.arange(S + 1) / S
    loads = np.array([problem.load(k)[f] for k in range(n + 1)])  # (n + 1, nf)
    up, vp = boundary_path(bridge)  # (n, S + 1, n_prescribed)
    boundary = (up + problem.beta * vp).reshape(n * (S + 1), -1)
    rhs = ((1 - fraction)[None, :, None] * loads[:-1, None] + fraction[None, :, None] * loads[1:, None]
           - (bridge.K_fp @ boundary.T).T.reshape(n, S + 1, nf))
    force = rhs @ Phi  # (n, S + 1, nf): Phi^T r
    to_modal = Phi.T * bridge.m[None, :]  # Phi^-1 = Phi^T M
    xu, xv = to_modal @ x0[:nf], to_modal @ x0[nf:]
    damping = problem.alpha + problem.beta * lam
    scale = 1.0 + 0.5 * h * problem.alpha + (0.5 * h * problem.beta + 0.25 * h * h) * lam
    ends_u, ends_v, path = [xu], [xv], []
    for k in range(n):
        a = force[k, 0] - damping * xv - lam * xu  # the acceleration at the interval's start, as ``advance``
        if trajectory:
            path.append(xu + problem.beta * xv)
        for s in range(1, S + 1):
            u_pred, v_pred = xu + h * xv + 0.25 * h * h * a, xv + 0.5 * h * a
            a = (force[k, s] - damping * v_pred - lam * u_pred) / scale
            xu, xv = u_pred + 0.25 * h * h * a, v_pred + 0.5 * h * a
            if trajectory:
                path.append(xu + problem.beta * xv)
        ends_u.append(xu)
        ends_v.append(xv)
    U, V = np.array(ends_u) @ Phi.T, np.array(ends_v) @ Phi.T
    if not trajectory:
        return U, V, None
    W = np.empty((n, S + 1, problem.model.n_dofs))
    W[:, :, f] = (np.array(path) @ Phi.T).reshape(n, S + 1, nf)
    W[:, :, bridge.prescribed] = up + problem.beta * vp
    return U, V, W
