"""Linear algebra the identifiers share: a spectral pseudo-inverse, the positive-definite sparse
factor whose failure is the H-infinity existence condition's, and the data-informed preconditioner of
the matrix-free Gauss-Newton systems."""
from __future__ import annotations

import numpy as np
import scipy.linalg as la
import scipy.sparse as sp
import scipy.sparse.linalg as spla

from elastomap.stages.fem.solvers import symmetric_factor


class ExistenceError(RuntimeError):
    """The H-infinity existence condition Sigma > 0 failed."""


# The data-informed preconditioner (``DataPreconditioner``): the range finder's extra probes and subspace iterations.
OVERSAMPLING = 10
POWER_ITERATIONS = 1



def pseudo_inverse(N: np.ndarray, rtol: float = 1e-10):
    """(solve, n_null): x -> N^+ x on the spectrum above rtol * max, and the null count."""
    w, V = la.eigh(N)
    keep = w > rtol * max(w[-1], np.finfo(float).tiny)
    inv_w = np.where(keep, 1.0 / np.where(keep, w, 1.0), 0.0)
    return (lambda x: V @ (inv_w * (V.T @ x))), int(np.count_nonzero(~keep))



def factor_positive_definite(S: sp.spmatrix) -> spla.SuperLU:
    """Sparse LU of the symmetric S with a symmetric ordering and diagonal pivots only.

    Raises ``ExistenceError`` unless S > 0 (every pivot positive, rows and columns permuted
    alike: see the module docstring).
    """
    try:
        lu = symmetric_factor(S)
    except RuntimeError as error:
        raise ExistenceError(f"the theta Schur complement is singular ({error})") from None
    if not np.array_equal(lu.perm_r, lu.perm_c):
        raise ExistenceError("the theta Schur complement needed an off-diagonal pivot: it is not positive definite")
    pivots = lu.U.diagonal()
    if not np.all(pivots > 0):
        raise ExistenceError(f"the theta Schur complement has {np.count_nonzero(pivots <= 0)} non-positive pivots")
    return lu


class DataPreconditioner:
    """An approximate inverse of c Q + D, Q the prior's precision (Ne, Ne) and D (Ne, Ne) the data's
    Gauss-Newton matrix, known only by its products with blocks of columns.

    Q alone preconditions the Gauss-Newton systems well while the prior dominates; as frames add data, D's
    leading directions take over and prior-preconditioned conjugate gradients need hundreds of iterations.
    Those directions are few (the data inform the moduli's smooth patterns first), so they are found once,
    as the leading generalised eigenpairs D v = l Q v by a randomised range finder in Q's metric (a block
    product of ``rank + OVERSAMPLING`` columns for the range and each subspace iteration, one for the
    Rayleigh-Ritz step), and then

        (c Q + Q V diag(l) V^T Q)^-1 = (Q^-1 - V diag(l / (c + l)) V^T) / c,    V^T Q V = I,

    is exact on those directions and Q^-1 / c on the rest. Applying it costs one prior solve.
    """

    def __init__(self, data_columns, Q: sp.spmatrix, prior_factor, rank: int, seed: int = 0,
                 power_iterations: int = POWER_ITERATIONS):
        ne = Q.shape[0]
        width = min(rank + OVERSAMPLING, ne)
        Y = np.random.default_rng(seed).standard_normal((ne, width))
        # Subspace iteration on Q^-1 D, each pass Q-orthonormalised: without it the range of slowly
        # decaying spectra is caught poorly and the preconditioner can be worse than the prior alone.
        for _ in range(1 + power_iterations):
            Y = self.q_orthonormal(prior_factor.solve(data_columns(Y)), Q)
        ritz = Y.T @ data_columns(Y)
        values, vectors = np.linalg.eigh(0.5 * (ritz + ritz.T))
        top = np.argsort(values)[::-1][:rank]
        top = top[values[top] > 0]
        self.V, self.values = Y @ vectors[:, top], values[top]
        self.prior_factor = prior_factor

    @staticmethod
    def q_orthonormal(Y: np.ndarray, Q: sp.spmatrix) -> np.ndarray:
        """A basis of Y's columns with V^T Q V = I (Cholesky QR in Q's metric, twice: one pass squares the
        basis's condition number)."""
        for _ in range(2):
            gram = Y.T @ (Q @ Y)
            eigenvalues, vectors = np.linalg.eigh(0.5 * (gram + gram.T))
            keep = eigenvalues > 1e-12 * eigenvalues[-1]
            Y = Y @ (vectors[:, keep] / np.sqrt(eigenvalues[keep]))
        return Y

    def solve(self, v: np.ndarray, c: float = 1.0) -> np.ndarray:
        """(c Q + D)^-1 v for v (Ne,) or a block (Ne, p), approximately (see the class docstring)."""
        weights = self.values / (c + self.values)
        coefficients = self.V.T @ v
        return (self.prior_factor.solve(v) - self.V @ (weights.reshape(-1, *[1] * (coefficients.ndim - 1)) * coefficients)) / c
