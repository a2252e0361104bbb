"""log det(Q + F) - log det Q without forming either: stochastic Lanczos quadrature in Q's metric.

The evidence of a Gaussian prior (``priors.log_evidence``) needs log det(I + A), A = Q^-1 F, for the
prior precision Q (sparse, factorised) and a Gauss-Newton matrix F known by its products. A is
self-adjoint in the inner product <x, y>_Q = x^T Q y, and for probes w with E[w w^T] = Q^-1,

    E[w^T Q log(I + A) w] = tr log(I + A),

while w^T Q log(I + A) w = |w|_Q^2 e1^T log(I + T) e1 for the Lanczos tridiagonal T of A in the Q inner
product started at w (Gauss quadrature, exact for polynomials of degree 2m - 1; Ubaru, Chen and Saad
2017, doi:10.1137/16M1104974). The probes are w = P^T L^-T D^-1/2 xi with Rademacher xi and
Q = P^T L D L^T P the symmetric factor, so cov(w) = Q^-1. All probes run at once: each Lanczos step is
one block product of F (one call of ``fisher_columns`` with ``probes`` columns) and one block solve
with Q. Fully re-orthogonalised in Q's metric (m is small), so no ghost eigenvalues.
"""
from __future__ import annotations

import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as spla

LOG_DET_PROBES = 16
LANCZOS_STEPS = 30


def prior_probes(factor, n: int, count: int, seed: int) -> np.ndarray:
    """(n, count) probes with covariance Q^-1 from the symmetric factor ``factor`` of Q
    (``linalg.factor_positive_definite``: L U of Q permuted symmetrically, U = D L^T)."""
    xi = np.random.default_rng(seed).choice([-1.0, 1.0], size=(n, count))
    pivots = factor.U.diagonal()
    upper = sp.csr_matrix(factor.L.T)
    solved = spla.spsolve_triangular(upper, xi / np.sqrt(pivots)[:, None], lower=False, unit_diagonal=True)
    # SuperLU: Q[i, j] = (L U)[perm_r[i], perm_c[j]], so Q = P^T L D L^T P with (P^T y)[i] = y[perm_r[i]].
    return solved[factor.perm_r]


def log_det_ratio(fisher_columns, Q: sp.spmatrix, factor, *, probes: int = LOG_DET_PROBES, steps: int = LANCZOS_STEPS,
                  seed: int = 0) -> tuple[float, float]:
    """(estimate, its standard error) of log det(Q + F) - log det Q = tr log(I + Q^-1 F) (module docstring);
    ``fisher_columns(V)`` = F V for V (n, p), ``factor`` Q's symmetric factor."""
    n = Q.shape[0]
    steps = min(steps, n)
    W = prior_probes(factor, n, probes, seed)
    norms = np.sqrt(np.einsum("ip,ip->p", W, Q @ W))
    basis = np.zeros((steps + 1, n, probes))
    basis[0] = W / norms
    alpha, beta = np.zeros((steps, probes)), np.zeros((steps, probes))
    for j in range(steps):
        v = basis[j]
        Fv = fisher_columns(v)
        alpha[j] = np.einsum("ip,ip->p", v, Fv)
        u = factor.solve(Fv)
        # Full re-orthogonalisation in Q's metric: u -= V (V^T Q u), probe by probe.
        Qu = Q @ u
        coefficients = np.einsum("jip,ip->jp", basis[: j + 1], Qu)
        u -= np.einsum("jip,jp->ip", basis[: j + 1], coefficients)
        beta[j] = np.sqrt(np.maximum(np.einsum("ip,ip->p", u, Q @ u), 0.0))
        basis[j + 1] = u / np.where(beta[j] > 0, beta[j], 1.0)
    values = np.empty(probes)
    for p in range(probes):
        T = np.diag(alpha[:, p]) + np.diag(beta[:-1, p], 1) + np.diag(beta[:-1, p], -1)
        theta, vectors = np.linalg.eigh(T)
        values[p] = norms[p] ** 2 * float(vectors[0] ** 2 @ np.log1p(np.maximum(theta, 0.0)))
    return float(np.mean(values)), float(np.std(values, ddof=1) / np.sqrt(probes))
