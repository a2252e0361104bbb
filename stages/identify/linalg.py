"""Linear algebra the identifiers share: a spectral pseudo-inverse and the positive-definite sparse
factor whose failure is the H-infinity existence condition's."""
from __future__ import annotations

import numpy as np
import scipy.linalg as la
import scipy.sparse as sp
import scipy.sparse.linalg as spla


class ExistenceError(RuntimeError):
    """The H-infinity existence condition Sigma > 0 failed."""


ORDERING = "MMD_AT_PLUS_A"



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
        lu = spla.splu(
            sp.csc_matrix(S), permc_spec=ORDERING, diag_pivot_thresh=0.0, options={"SymmetricMode": True}
        )
    except RuntimeError as error:
        raise ExistenceError(f"the theta Schur complement is singular ({error})") from None
    if not np.array_equal(lu.perm_r, lu.perm_c):
        raise ExistenceError("the theta Schur complement needed an off-diagonal pivot: it is not positive definite")
    pivots = lu.U.diagonal()
    if not np.all(pivots > 0):
        raise ExistenceError(f"the theta Schur complement has {np.count_nonzero(pivots <= 0)} non-positive pivots")
    return lu

