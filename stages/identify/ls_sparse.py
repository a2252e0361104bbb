"""The Hermite least squares of ``ls`` with sparse normal equations, for large meshes.

Same problem and same solution as ``ls.hermite_least_squares``: theta = theta0 + N^+ (c - N theta0)
with N = sum_k A_k^T A_k, c = sum_k A_k^T b_k, N^+ the pseudo-inverse on the spectrum above
1e-10 of the largest eigenvalue, then one step of iterative refinement on the stacked rows.
N is never densified: it has the element-adjacency pattern (A_k has the pattern of G_f, so
(A_k^T A_k)_{ee'} is non-zero only where elements e and e' share a free dof).

N^+ without an eigendecomposition: N has a few exact null directions (elements that touch
one and the same free node and no other, next to a fixed edge: 4 at h = 2, 32 at h = 0.25 on
the benchmark) and its other eigenvalues lie far above the cut (about 1e-2 of the largest).
The null directions V0 are found by shift-invert Lanczos (ARPACK ``eigsh``) on the sparse
factor of N + eps I, eps = 1e-10 lambda_max, asking for more eigenpairs until one exceeds the
cut. Then, with Pi = I - V0 V0^T,

    N^+ r = lim Pi x_j,   x_{j+1} = x_j + (N + eps I)^-1 Pi (r - N x_j),   x_0 = 0,

iterative refinement of the regularised solve, whose error shrinks by eps / (lambda + eps) per
step on each eigen-direction lambda of the range (1e-8 here: two steps reach rounding).
The factor is SuperLU with a symmetric ordering (``npfsi_sparse.factor_positive_definite``).
"""
from __future__ import annotations

import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as spla

from elastomap.stages.identify.equation_error import hermite_normal_equations, refined_solution
from elastomap.stages.identify.linalg import factor_positive_definite
from elastomap.stages.identify.problem import DiscreteForm

RTOL = 1e-10  # the cut of linalg.pseudo_inverse
SPARSE_ELEMENTS = 1000  # ls takes this path above this many elements (its dense eigh took 1 s at 896, 36 s at 3584)
REFINEMENT_STEPS = 3


def null_directions(N: sp.spmatrix, factor, cut: float, *, seed: int = 0) -> np.ndarray:
    """Orthonormal eigenvectors of N (n, n) with eigenvalue <= cut, shape (n, m); ``factor``
    solves with N + cut I (the shift sigma = -cut of the Lanczos iteration)."""
    n = N.shape[0]
    inverse = spla.LinearOperator((n, n), matvec=factor.solve, dtype=np.float64)
    v0 = np.random.default_rng(seed).standard_normal(n)
    k = 16
    while True:
        k = min(k, n - 2)
        values, vectors = spla.eigsh(N, k=k, sigma=-cut, OPinv=inverse, which="LM", v0=v0)
        if values.max() > cut or k == n - 2:
            return vectors[:, values <= cut]
        k *= 2


def sparse_pseudo_inverse(N: sp.spmatrix, rtol: float = RTOL):
    """(solve, n_null): x -> N^+ x on the spectrum above rtol * lambda_max, as ``linalg.pseudo_inverse``."""
    n = N.shape[0]
    if n < 20:
        raise ValueError(f"the sparse pseudo-inverse is for large systems, got {n} unknowns")
    lam_max = float(spla.eigsh(N, k=1, which="LA", return_eigenvectors=False, v0=np.ones(n))[0])
    cut = rtol * lam_max
    factor = factor_positive_definite(N + cut * sp.identity(n, format="csr"))
    V0 = null_directions(N, factor, cut)

    def project(x):
        return x - V0 @ (V0.T @ x)

    def solve(r):
        r = project(r)
        x = np.zeros(n)
        for _ in range(REFINEMENT_STEPS):
            x = x + project(factor.solve(r - N @ x))
        return x

    return solve, V0.shape[1]


def sparse_hermite_least_squares(form: DiscreteForm, theta0: np.ndarray):
    """``ls.hermite_least_squares`` with sparse normal equations: (theta, n_null)."""
    N, c, rows = hermite_normal_equations(form)
    N = (0.5 * (N + N.T)).tocsr()
    solve, n_null = sparse_pseudo_inverse(N)
    return refined_solution(solve, N, c, rows, theta0), n_null
