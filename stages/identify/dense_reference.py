"""Plain dense implementations of the filter updates: explicit inverses, no structure.

These are the references that the structured implementations (``ekf``, ``npfsi``,
``fsdi``) are tested and timed against: the same mathematics written the most direct way.
z = (x, theta), H = [I 0], L = [0 I]; R (nx,) and W (nx,) diagonal weights.
"""
from __future__ import annotations

import numpy as np

from elastomap.stages.identify.bridge import NewmarkBridge


def ekf_transition(problem, k, z, substeps):
    """Mean and Jacobian blocks (x^-, Jx, Jt) of the Newmark prediction from frame k, the tangent
    pushed through every substep from the identity (what ``modal`` replaces)."""
    nf = problem.n_free
    moved = NewmarkBridge(problem, z[2 * nf :], substeps).advance(k, z[:nf], z[nf : 2 * nf], sensitivities=True, state_tangent=True)
    J = np.vstack([moved.du_end, moved.dv_end])  # (2nf, 2nf + Ne)
    return np.concatenate([moved.u_end, moved.v_end]), J[:, : 2 * nf], J[:, 2 * nf :]


def ekf_step(z, P, Phi, x_pred, y, R, Qx):
    """EKF predict (with the given mean x_pred and Jacobian Phi (n, n)) and Joseph-form update."""
    n, nx = len(z), len(y)
    Q = np.zeros((n, n))
    Q[:nx, :nx] = np.diag(Qx)
    z = np.concatenate([x_pred, z[nx:]])
    P = Phi @ P @ Phi.T + Q
    H = np.eye(nx, n)
    K = P @ H.T @ np.linalg.inv(H @ P @ H.T + np.diag(R))
    z = z + K @ (y - H @ z)
    I_KH = np.eye(n) - K @ H
    P = I_KH @ P @ I_KH.T + K @ np.diag(R) @ K.T
    return z, P


def hinf_update(z, P, y, R, gamma2_inv_Q_or_weight, *, q_form="information"):
    """H-infinity measurement update in covariance form, with explicit inverses.

    Returns (z, P^+, min eigenvalue of Sigma^+ = (P^+)^-1: the existence condition).
    For ``q_form="information"`` the weight is c in gamma^-2 Q = c * (marginal information
    gain about theta), computed here from marginal covariances.
    """
    n, nx = len(z), len(y)
    H = np.eye(nx, n)
    R_inv = np.diag(1.0 / R)
    info_kalman = np.linalg.inv(P) + H.T @ R_inv @ H
    if q_form == "information":
        before = np.linalg.inv(P[nx:, nx:])
        after = np.linalg.inv(np.linalg.inv(info_kalman)[nx:, nx:])
        subtract = gamma2_inv_Q_or_weight * (after - before)
    else:
        subtract = gamma2_inv_Q_or_weight * np.eye(n - nx)
    Sigma = info_kalman.copy()
    Sigma[nx:, nx:] -= subtract
    existence = float(np.linalg.eigvalsh(0.5 * (Sigma + Sigma.T)).min())
    P_post = np.linalg.inv(Sigma)
    z = z + P_post @ H.T @ R_inv @ (y - H @ z)
    return z, P_post, existence


def hinf_predict(P_post, Phi, W):
    """Covariance prediction P^- = Phi P^+ Phi^T + diag(W, 0)."""
    n, nx = len(P_post), len(W)
    Q = np.zeros((n, n))
    Q[:nx, :nx] = np.diag(W)
    return Phi @ P_post @ Phi.T + Q


def fsdi_step(Sigma, theta, J, r, gamma):
    """FSDI update with the explicit inverse of Sigma."""
    Sigma = Sigma + (1 - gamma**-2) * J.T @ J
    return Sigma, theta - np.linalg.inv(Sigma) @ J.T @ r


def least_squares(A, b):
    """Dense least squares of the stacked rows (minimum-norm where rank deficient)."""
    return np.linalg.lstsq(A, b, rcond=None)[0]
