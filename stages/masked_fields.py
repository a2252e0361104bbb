"""Fields known only inside a mask (the wall): smoothing and extrapolation that stay unbiased at its edge.

A Gaussian average restricted to the mask (zeroth-order normalised convolution) is one-sided
at the edge, so it pulls edge values towards the interior: across a 10 mm wall whose radial
displacement falls by 20 %, that bias reaches several hundredths of a millimetre at the
contours, enough to make the epicardial layer look soft and the endocardial one stiff. The
first-order form fits a plane to the masked neighbourhood of every pixel (Knutsson and
Westin, "Normalized and differential convolution", CVPR 1993, doi:10.1109/CVPR.1993.341081):
it reproduces linear fields exactly up to and beyond the edge, which also makes it the right
way to extend a field past the mask for interpolation at contour points.
"""
from __future__ import annotations

import numpy as np
from scipy import ndimage

MIN_SUPPORT = 1e-3  # Gaussian weight of the mask below which a pixel has no fit
SLOPE_RIDGE = 1e-6  # relative ridge on the slopes: keeps thin supports (a line of pixels) solvable


def local_linear_fit(field: np.ndarray, mask: np.ndarray, sigma_px: float) -> tuple[np.ndarray, np.ndarray]:
    """First-order normalised convolution of a masked field.

    Parameters
    ----------
    field : ndarray, shape (C, H, W)
        Channels of the field; values outside ``mask`` are ignored.
    mask : ndarray of bool, shape (H, W), or of float >= 0: the certainty of each pixel's value (Knutsson and
        Westin's weights, e.g. inverse noise variances); only its relative size matters.
    sigma_px : float
        Gaussian scale in pixels (> 0).

    Returns
    -------
    values : ndarray, shape (C, H, W)
        The fitted plane's value at every pixel centre; 0 where there is no support.
    support : ndarray of bool, shape (H, W)
        Pixels with a fit (the mask grown by about 3 sigma).
    """
    values, support, _ = _fit(field, mask, sigma_px, leverage=False)
    return values, support


def fit_with_leverage(field: np.ndarray, mask: np.ndarray, sigma_px: float) -> tuple[np.ndarray, np.ndarray]:
    """(``local_linear_fit``'s values (C, H, W), the leverage (H, W)): the weight of each pixel's own value in
    its fitted value (the hat matrix's diagonal, the smoother's degrees of freedom pixel by pixel), [A^-1]_00
    times the kernel's centre weight times the pixel's certainty; 0 off the support. What Stein's unbiased
    risk needs (``track.smoothing_scale``)."""
    values, _, leverage = _fit(field, mask, sigma_px, leverage=True)
    return values, leverage


def _fit(field: np.ndarray, mask: np.ndarray, sigma_px: float, *, leverage: bool):
    """(values (C, H, W), support (H, W), the leverage (H, W) or None): the plane fitted about every pixel."""
    if sigma_px <= 0:
        raise ValueError(f"sigma_px must be > 0, got {sigma_px}")
    field = np.asarray(field, dtype=np.float64)
    m = np.asarray(mask, dtype=np.float64)
    if np.any(m < 0):
        raise ValueError("the mask's certainties must be >= 0")
    if np.any(m > 0):
        m = m / m[m > 0].mean()  # a certainty's scale drops out (a bool mask's is 1); MIN_SUPPORT keeps its meaning
    H, W = m.shape
    rows, cols = np.mgrid[:H, :W].astype(np.float64)
    blur = lambda a: ndimage.gaussian_filter(a, sigma_px, mode="constant")  # noqa: E731
    s0 = blur(m)
    # Moments of the weights about each output pixel: sum w (r_j - r_i)^p (c_j - c_i)^q.
    mr, mc = blur(m * rows), blur(m * cols)
    mrr, mcc, mrc = blur(m * rows**2), blur(m * cols**2), blur(m * rows * cols)
    sr, sc = mr - rows * s0, mc - cols * s0
    srr = mrr - 2 * rows * mr + rows**2 * s0
    scc = mcc - 2 * cols * mc + cols**2 * s0
    src = mrc - rows * mc - cols * mr + rows * cols * s0
    ridge = SLOPE_RIDGE * s0 * sigma_px**2
    A = np.stack([np.stack([s0, sr, sc], -1), np.stack([sr, srr + ridge, src], -1),
                  np.stack([sc, src, scc + ridge], -1)], -2)  # (H, W, 3, 3)
    support = s0 > MIN_SUPPORT
    values, weights = np.zeros(field.shape), np.zeros((H, W)) if leverage else None
    if not support.any():
        return values, support, weights
    rhs = []
    for f in field:
        f0 = blur(m * f)
        rhs.append(np.stack([f0, blur(m * f * rows) - rows * f0, blur(m * f * cols) - cols * f0], -1))
    rhs = np.stack(rhs, -1)[support]  # (n, 3, C)
    if not leverage:
        values[:, support] = np.linalg.solve(A[support], rhs)[:, 0, :].T
        return values, support, None
    first_row = np.linalg.inv(A[support])[:, 0, :]  # (n, 3): the plane's value is its product with the moments
    values[:, support] = np.einsum("nk,nkc->cn", first_row, rhs)
    impulse = np.zeros((2 * int(4 * sigma_px + 0.5) + 1,) * 2)
    middle = impulse.shape[0] // 2
    impulse[middle, middle] = 1.0
    centre = float(ndimage.gaussian_filter(impulse, sigma_px, mode="constant")[middle, middle])
    weights[support] = first_row[:, 0] * centre * m[support]
    return values, support, weights


def extend_beyond_mask(field: np.ndarray, mask: np.ndarray, sigma_px: float = 1.0) -> np.ndarray:
    """The field unchanged inside ``mask`` and continued linearly outside it (where supported).

    Parameters
    ----------
    field : ndarray, shape (C, H, W)
    mask : ndarray of bool, shape (H, W)

    Returns
    -------
    ndarray, shape (C, H, W): bilinear interpolation of it reproduces a linear field exactly
    at points up to about a pixel outside the mask.
    """
    fitted, support = local_linear_fit(field, mask, sigma_px)
    inside = np.asarray(mask, dtype=bool)
    return np.where(inside, field, np.where(support, fitted, 0.0))
