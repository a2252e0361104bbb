"""The tracking error's course in time: white per frame, or accumulated along the path.

A tracker errs in one of two ways over a sequence, or a mix of them. Registering each frame to the
reference (the DIS flow) errs afresh at every frame: white noise in time. Integrating velocity along the
material path (the velocity tracker), or solving the sequence with temporal smoothness (the register
tracker), accumulates its errors: a random walk from the reference, whose later frames repeat the earlier
frames' error. Read as independent, such frames overstate the data's information by about the number of
frames, and the identifiers fit the drift with moduli.

The covariance over frames 1..T of a dof's error is modelled as Sigma = w I + d B, B_ij = min(i, j) (the
random walk from the reference frame 0). Both variances are estimated from what the load courses leave
(``static.load_shape_residual``): a linear wall moves at every dof as its loads do, so the residual R = P N
(P the projector off the courses) is the noise's, and E[R R^T] / m = w P P + d P B P is linear in (w, d).
The identifiers then see M U and M R (M = L^-1, L L^T = Sigma scaled to a mean variance of 1): time mixing
keeps a linear model, K (M U)_k = (M R)_k, and the whitened frames err independently.
"""
from __future__ import annotations

import numpy as np
import scipy.linalg as la

# With fewer residual dimensions per dof than this, (w, d) are not determined (two unknowns).
MIN_RESIDUAL_FRAMES = 2
EXACT_FIT = 1e-9  # a residual this small relative to the data is rounding, not tracking error


def random_walk_covariance(steps: np.ndarray) -> np.ndarray:
    """B (T, T), B_ij = min(t_i, t_j): the covariance of a unit random walk at frames ``steps`` (T,) after the
    reference frame 0 (frames equally spaced in time, as a cine's are)."""
    steps = np.asarray(steps, dtype=np.float64)
    return np.minimum.outer(steps, steps)


def error_variances(series: np.ndarray, courses: np.ndarray, steps: np.ndarray | None = None) -> tuple[float, float] | None:
    """(w, d): the white and random-walk variances (mm^2, d per frame) of the error in ``series`` (T, m)
    (at frames ``steps`` (T,) after the reference, default 1..T) whose true part is a combination of the
    load ``courses`` (T, r).
    None when the courses leave fewer than MIN_RESIDUAL_FRAMES dimensions or explain the data exactly."""
    series = np.asarray(series, dtype=np.float64)
    T = len(series)
    courses = np.asarray(courses, dtype=np.float64).reshape(T, -1)
    P = np.eye(T) - courses @ np.linalg.pinv(courses)
    if T - np.linalg.matrix_rank(courses) < MIN_RESIDUAL_FRAMES:
        return None
    residual = P @ series
    if not np.sqrt(np.mean(residual**2)) > EXACT_FIT * np.sqrt(np.mean(series**2)):
        return None  # the courses explain the data to rounding: no error to model
    sample = residual @ residual.T / series.shape[1]
    walk = random_walk_covariance(np.arange(1, T + 1) if steps is None else steps)
    design = np.column_stack([P.ravel(), (P @ walk @ P).ravel()])
    white, drift = _nonnegative_fit(design, sample.ravel())
    return (white, drift) if white + drift > 0 else None


def _nonnegative_fit(design: np.ndarray, target: np.ndarray) -> tuple[float, float]:
    """Least squares of target on design's two columns with both coefficients >= 0 (variances)."""
    coefficients, *_ = np.linalg.lstsq(design, target, rcond=None)
    if np.all(coefficients >= 0):
        return float(coefficients[0]), float(coefficients[1])
    # The optimum is on a bound: the better of the two single-column fits.
    fits = []
    for column in range(2):
        x = design[:, column]
        c = max(float(x @ target) / float(x @ x), 0.0)
        fits.append((np.sum((target - c * x) ** 2), column, c))
    _, column, c = min(fits)
    return (c, 0.0) if column == 0 else (0.0, c)


def whitening_in_time(series: np.ndarray, courses: np.ndarray, steps: np.ndarray | None = None) -> tuple[np.ndarray, dict]:
    """M (T, T) lower-triangular: M Sigma M^T = I for the error model of the module docstring, Sigma scaled to
    a mean variance of 1 (so M keeps the data's size and the identifiers' noise estimate sees the whitened
    error), and a record of the error's make-up for the diagnostics (``walk_share``: the random walk's
    share of the error variance over the frames). The identity when the variances cannot be estimated.

    Parameters
    ----------
    series : ndarray, shape (T, m), mm: frames 1..T after the reference
    courses : ndarray, shape (T, r): the loads' time courses on those frames
    steps : ndarray, shape (T,): the frames' indices after the reference (default 1..T)
    """
    T = len(series)
    steps = np.arange(1, T + 1) if steps is None else np.asarray(steps)
    variances = error_variances(series, courses, steps)
    if variances is None:
        return np.eye(T), {"temporal_error": "white (not estimable)"}
    white, drift = variances
    walk = random_walk_covariance(steps)
    sigma = white * np.eye(T) + drift * walk
    sigma *= T / np.trace(sigma)
    M = la.solve_triangular(np.linalg.cholesky(sigma), np.eye(T), lower=True)
    share = drift * np.trace(walk) / (white * T + drift * np.trace(walk))
    return M, {"temporal_error": "white + random walk", "walk_share": round(float(share), 4)}

