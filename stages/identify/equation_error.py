"""The equation error of the paper's eq. (10) between frames: the stacked Hermite regression rows of
LS and their normal equations, and the rows linearised through the model's Newmark bridge (FSDI and
the regularised LS on the equation error)."""
from __future__ import annotations

import numpy as np
import scipy.sparse as sp

from elastomap.stages.identify.bridge import NewmarkBridge
from elastomap.stages.identify.problem import DiscreteForm
from elastomap.stages.identify.settings import IdentifierSettings


def hermite_normal_equations(form: DiscreteForm):
    """(N, c, rows) of the stacked Hermite regression rows: N = sum_k A_k^T A_k (sparse, (Ne, Ne)),
    c = sum_k A_k^T b_k (Ne,) and the rows [(A_k, b_k)]."""
    ne = form.problem.n_elements
    N = sp.csr_matrix((ne, ne))
    c = np.zeros(ne)
    rows = []
    for k in range(form.problem.n_frames - 1):
        A, b = form.regression(k)
        N = N + (A.T @ A)
        c += A.T @ b
        rows.append((A, b))
    return N, c, rows



def refined_solution(solve, N, c: np.ndarray, rows: list, theta0: np.ndarray) -> np.ndarray:
    """theta0 + N^+ (c - N theta0) with ``solve`` = N^+, then one refinement step on the stacked residual."""
    theta = theta0 + solve(c - N @ theta0)
    return theta + solve(sum(A.T @ (b - A @ theta) for A, b in rows))



def linearised_rows(form: DiscreteForm, k: int, theta: np.ndarray, settings: IdentifierSettings):
    """(J_k dense (nf, Ne), r_k (nf,)) at theta for the step k -> k+1."""
    P, f = form.problem, form.problem.free
    if settings.quadrature == "hermite":
        A, b = form.regression(k)
        return A.toarray(), A @ theta - b
    bridge = NewmarkBridge(P, np.maximum(theta, 1e-12 * settings.theta0), settings.substeps)
    moved = bridge.advance(k, P.U[k, f], P.V[k, f], sensitivities=True)
    A, b = form.regression(k, moved.sum_u, moved.sum_v)
    scaled_K = sp.diags(form.inv_mass) @ bridge.K_ff
    J = A.toarray() + scaled_K @ (moved.dsum_u + P.beta * moved.dsum_v) + P.alpha * moved.dsum_v
    return J, A @ theta - b

