"""Static and dynamic (Newmark average acceleration) solutions with prescribed displacements.

Degrees of freedom split into free ones (where the equations of motion hold) and
prescribed ones (whose displacement history is given; their reactions are unknown).
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Callable

import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as spla


def free_dofs(n_dofs: int, prescribed: np.ndarray) -> np.ndarray:
    """The complement of ``prescribed`` in range(n_dofs), sorted."""
    mask = np.ones(n_dofs, dtype=bool)
    mask[np.asarray(prescribed, dtype=np.int64)] = False
    return np.flatnonzero(mask)


def symmetric_factor(A: sp.spmatrix) -> spla.SuperLU:
    """Sparse LU of the symmetric positive-definite A (n, n) with a symmetric fill-reducing ordering.

    Minimum degree on A^T + A with diagonal pivots keeps L's pattern U's transpose: on the ``rect``
    benchmark's Newmark substep matrix this factor has 2.1x (h = 0.5) and 2.5x (h = 0.25) fewer
    non-zeros than SuperLU's default column ordering and solves 1.9x and 3.4x faster.
    """
    return spla.splu(sp.csc_matrix(A), permc_spec="MMD_AT_PLUS_A", diag_pivot_thresh=0.0,
                     options={"SymmetricMode": True})


def solve_static(
    K: sp.spmatrix, f: np.ndarray, prescribed: np.ndarray = (), values: np.ndarray | float = 0.0
) -> np.ndarray:
    """Solve K u = f on the free dofs with u = values on the prescribed ones.

    Returns the full displacement vector (n_dofs,). Raises when the free-free block is
    singular (rigid-body motion left unconstrained).
    """
    K = sp.csr_matrix(K)
    n = K.shape[0]
    prescribed = np.asarray(prescribed, dtype=np.int64)
    free = free_dofs(n, prescribed)
    u = np.zeros(n)
    u[prescribed] = values
    rhs = np.asarray(f, dtype=np.float64)[free] - K[free][:, prescribed] @ u[prescribed]
    singular = "static system is singular: constrain the rigid-body motion"
    try:
        lu = spla.splu(K[free][:, free].tocsc())
    except RuntimeError as error:  # SuperLU: "Factor is exactly singular"
        raise np.linalg.LinAlgError(singular) from error
    # In floating point an unconstrained rigid mode rarely gives an exactly zero pivot (and
    # so no inf/nan): it leaves a pivot at round-off level, ~1e-16 of the largest, and a
    # solution of ~1e15. Well-posed stiffness blocks keep their pivots far above 1e-11.
    pivots = np.abs(lu.U.diagonal())
    if pivots.size and not pivots.min() > 1e-11 * pivots.max():
        raise np.linalg.LinAlgError(singular)
    u[free] = lu.solve(rhs)
    if not np.all(np.isfinite(u)):
        raise np.linalg.LinAlgError(singular)
    return u


@dataclass(frozen=True)
class Trajectory:
    """Sampled motion: U, V, A of shape (T, n_dofs) at ``times`` (T,)."""

    times: np.ndarray
    U: np.ndarray
    V: np.ndarray
    A: np.ndarray


def newmark_average_acceleration(
    M: sp.spmatrix,
    C: sp.spmatrix,
    K: sp.spmatrix,
    times: np.ndarray,
    *,
    substeps: int = 10,
    load: Callable[[float], np.ndarray] | None = None,
    prescribed: np.ndarray = (),
    prescribed_motion: Callable[[float], tuple[np.ndarray, np.ndarray, np.ndarray]] | None = None,
    u0: np.ndarray | None = None,
    v0: np.ndarray | None = None,
) -> Trajectory:
    """Integrate M a + C v + K u = R(t) with the Newmark average-acceleration scheme.

    (beta = 1/4, gamma = 1/2: the trapezoidal rule on the first-order form; unconditionally
    stable and, without damping, energy conserving.) The internal step is the frame
    interval divided by ``substeps``; the solution is returned at the frame ``times``.

    Parameters
    ----------
    M, C, K : sparse, (n, n)
    times : ndarray, shape (T,)
        Uniformly spaced frame times; the initial state is at ``times[0]``.
    load : callable, optional
        ``load(t)`` -> nodal forces (n,).
    prescribed : ndarray of int
        Prescribed dofs.
    prescribed_motion : callable, optional
        ``prescribed_motion(t)`` -> (u_p, v_p, a_p), each (len(prescribed),); zero if omitted.
    u0, v0 : ndarray, shape (n,), optional
        Initial state (zero if omitted); the prescribed entries are overwritten.
    """
    times = np.asarray(times, dtype=np.float64)
    if times.ndim != 1 or len(times) < 2:
        raise ValueError("times must be a 1-D array of at least two frame times")
    dt_frame = np.diff(times)
    if not np.allclose(dt_frame, dt_frame[0], rtol=1e-9):
        raise ValueError("frame times must be uniformly spaced")
    if substeps < 1:
        raise ValueError(f"substeps must be >= 1, got {substeps}")
    M, C, K = (sp.csr_matrix(X) for X in (M, C, K))
    n = M.shape[0]
    prescribed = np.asarray(prescribed, dtype=np.int64)
    free = free_dofs(n, prescribed)
    zero_p = np.zeros(len(prescribed))

    def motion(t):
        return prescribed_motion(t) if prescribed_motion is not None else (zero_p, zero_p, zero_p)

    def force(t):
        return np.zeros(n) if load is None else np.asarray(load(t), dtype=np.float64)

    Mff, Cff, Kff = (X[free][:, free] for X in (M, C, K))
    Mfp, Cfp, Kfp = (X[free][:, prescribed] for X in (M, C, K))
    h = dt_frame[0] / substeps
    S = symmetric_factor(Mff + 0.5 * h * Cff + 0.25 * h * h * Kff)
    mass_lu = symmetric_factor(Mff)

    u = np.zeros(n) if u0 is None else np.array(u0, dtype=np.float64)
    v = np.zeros(n) if v0 is None else np.array(v0, dtype=np.float64)
    t = times[0]
    up, vp, ap = motion(t)
    u[prescribed], v[prescribed] = up, vp

    def effective_force(t, up, vp, ap):
        return force(t)[free] - Mfp @ ap - Cfp @ vp - Kfp @ up

    a = np.zeros(n)
    a[prescribed] = ap
    a[free] = mass_lu.solve(effective_force(t, up, vp, ap) - Cff @ v[free] - Kff @ u[free])

    out_u, out_v, out_a = [u.copy()], [v.copy()], [a.copy()]
    uf, vf, af = u[free].copy(), v[free].copy(), a[free].copy()
    for k in range(len(times) - 1):
        for s in range(1, substeps + 1):
            t = times[k] + s * h
            up, vp, ap = motion(t)
            u_pred = uf + h * vf + 0.25 * h * h * af
            v_pred = vf + 0.5 * h * af
            af = S.solve(effective_force(t, up, vp, ap) - Cff @ v_pred - Kff @ u_pred)
            uf = u_pred + 0.25 * h * h * af
            vf = v_pred + 0.5 * h * af
        u = np.empty(n)
        v = np.empty(n)
        a = np.empty(n)
        u[free], v[free], a[free] = uf, vf, af
        u[prescribed], v[prescribed], a[prescribed] = up, vp, ap
        out_u.append(u)
        out_v.append(v)
        out_a.append(a)
    return Trajectory(times, np.array(out_u), np.array(out_v), np.array(out_a))
