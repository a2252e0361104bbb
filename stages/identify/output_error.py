"""The output error of a model trajectory and its Gauss-Newton normal equations.

With the measurements y_k = (U_f, V_f)(t_k; theta) + e_k, e_k independent with stds (sigma_U,
sigma_V), and the model's motion x_k(theta) from a known initial state by ``bridge``'s Newmark
substeps, the whitened residuals r_k = (y_k - x_k(theta)) / sigma give chi^2 = sum_k |r_k|^2, and
with the tangents J_k = dx_k/dtheta the Fisher information F = sum_k J_k^T R^-1 J_k and the
gradient g = sum_k J_k^T R^-1 (y_k - x_k). The output-error least squares (``ls_regularised``)
iterates on them, the Cramer-Rao bound (``crb``) inverts F at the truth.
"""
from __future__ import annotations

import numpy as np

from elastomap.stages.identify.bridge import NewmarkBridge
from elastomap.stages.identify.modal import (
    contract_modal_forces,
    mass_modes,
    modal_coefficients,
    modal_motion,
    mode_element_stiffness,
)
from elastomap.stages.identify.problem import IdentificationProblem


def output_error_normal_equations(
    problem: IdentificationProblem, theta: np.ndarray, x0: np.ndarray, sigma_u: float, sigma_v: float,
    substeps: int, *, sensitivities: bool = True,
):
    """(F (Ne, Ne), g (Ne,), chi2) of the output error at theta from the free-dof state x0 (2nf,).

    Without ``sensitivities`` F and g are None (the line search needs chi2 only). The tangents
    J_k = dx_k/dtheta are carried in the model's modal coordinates (``modal``): theta is fixed over
    the run, so one eigendecomposition diagonalises every substep, the frame-to-frame tangent
    recursion is a scalar one per mode, xi_{k+1} = c xi_k - (modal force of frame k), and
    du_k = Phi xi_u,k. That costs O(nf Ne) per substep against the O(nf^2 Ne) solves of pushing
    the tangents through ``bridge``'s substeps (equal to round-off, tested). The motion itself runs in the
    same coordinates (``modal.modal_motion``).
    """
    f, nf, ne = problem.free, problem.n_free, problem.n_elements
    bridge = NewmarkBridge(problem, theta, substeps)
    lam, modes = mass_modes(bridge)
    U, V, W = modal_motion(bridge, x0, modes=(lam, modes), trajectory=sensitivities)
    residual_u = (problem.U[1:, f] - U[1:]) / sigma_u
    residual_v = (problem.V[1:, f] - V[1:]) / sigma_v
    chi2 = float(np.sum(residual_u**2) + np.sum(residual_v**2))
    if not sensitivities:
        return None, None, chi2
    c = modal_coefficients(lam, bridge.h, bridge.substeps, problem.alpha, problem.beta)
    modes_full = np.zeros((nf, problem.model.n_dofs))
    modes_full[:, f] = modes.T
    mode_stiffness = mode_element_stiffness(bridge, modes_full)
    force_weights = np.stack([c["force_u"], c["force_v"]])  # (2, nf, substeps + 1)
    xi_u, xi_v = np.zeros((nf, ne)), np.zeros((nf, ne))  # x0 does not depend on theta
    F, g = np.zeros((ne, ne)), np.zeros(ne)
    for k in range(problem.n_frames - 1):
        force_u, force_v = contract_modal_forces(mode_stiffness, problem.model.dofs, force_weights @ W[k])
        xi_u, xi_v = (c["uu"][:, None] * xi_u + c["uv"][:, None] * xi_v - force_u,
                      c["vu"][:, None] * xi_u + c["vv"][:, None] * xi_v - force_v)
        du, dv = modes @ xi_u, modes @ xi_v
        F += du.T @ du / sigma_u**2 + dv.T @ dv / sigma_v**2
        g += du.T @ residual_u[k] / sigma_u + dv.T @ residual_v[k] / sigma_v
    return 0.5 * (F + F.T), g, chi2
