"""What an image tracker sees of the wall's motion: across the wall, and along it only where the image varies.

An image-based tracker (optical flow, registration) measures a displacement component only along the image's
gradient: the aperture problem. In the Lucas-Kanade / Cramér-Rao form the displacement's error covariance is
s^2 J^-1, J = sum w grad(I) grad(I)^T the structure tensor over the tracker's support. An untagged wall is
nearly uniform inside, so its gradient lies at the contours and points across the wall: J's along-wall part is
noise and texture only, and the along-wall motion the tracker reports comes from its smoothness and priors,
not the image (peak systole on the cycle phantoms: flow 2.90 mm along the wall against 0.31 mm across it,
register 1.62 against 0.27; ``scripts/eval_tracking.py``). Tags, or real texture, fill in J along the wall.

``along_wall_std_ratio`` reads that from the reference frame: the wall's structure tensor in the local
across-wall / along-wall frame, sqrt(J_across / J_along), the ratio of the error stds the bound gives.
``wall_frame_weights`` turns it into the per-node whitening the identifiers apply (the velocity tracker's
phase-contrast noise is isotropic: ratio 1).
"""
from __future__ import annotations

import numpy as np
import scipy.sparse as sp
from scipy import ndimage

from elastomap.stages.fem.active import circumferential_directions
from elastomap.stages.noise import image_noise
from elastomap.stages.track_register import PARTIAL_VOLUME_MM, PRE_BLUR_PX, RegisterSettings

# As the register tracker sees the images: gradients after its blur (the interpolation's scale, so pixel noise does
# not pose as along-wall structure), over the wall and the partial volume its image term counts, the noise read
# beyond the margin where its field stops (background and pool).
NOISE_AWAY_MM = RegisterSettings().margin_mm
# An along-wall std more than this many times the across-wall one carries no information the prior lacks
# (contractility on the cycle phantoms: the same auc at 10 and 1000, ``docs/cycle.md``).
MAX_RATIO = 100.0


def along_wall_std_ratio(magnitude: np.ndarray, wall: np.ndarray, center_xy_mm, spacing_mm) -> float:
    """sqrt(J_across / J_along) >= 1 of the reference frame ``magnitude[0]`` over ``wall`` (H, W) bool and its
    edges, in the wall's frame about ``center_xy_mm`` (the ring's centre, mm; across = radial). J is the
    noise-free image's: the bound's structure tensor is the signal's, and pixel noise adds the same gradient
    variance in every direction (its std from consecutive frames away from the wall, ``noise.image_noise``;
    the gradient operator's gain on white noise from its impulse response), so it is taken off both parts.
    1 where the image holds no gradient beyond its noise (nothing to prefer).

    Parameters
    ----------
    magnitude : ndarray, shape (T, H, W) (T >= 2 for the noise; one frame: no noise taken off)
    """
    magnitude = np.asarray(magnitude, dtype=np.float64)
    wall = np.asarray(wall, dtype=bool)
    row_mm, col_mm = spacing_mm
    pixel_mm = min(row_mm, col_mm)
    region = ndimage.binary_dilation(wall, iterations=max(1, int(round(PARTIAL_VOLUME_MM / pixel_mm))))
    gy, gx = _gradient(magnitude[0], spacing_mm)
    rows, cols = np.nonzero(region)
    points = np.column_stack([cols * col_mm, rows * row_mm])
    along = circumferential_directions(points, center_xy_mm)
    across = np.column_stack([along[:, 1], -along[:, 0]])
    g = np.column_stack([gx[rows, cols], gy[rows, cols]])
    noise = 0.0
    if len(magnitude) > 1:
        away = ~ndimage.binary_dilation(wall, iterations=max(1, int(round(NOISE_AWAY_MM / pixel_mm))))
        impulse = np.zeros((9, 9))
        impulse[4, 4] = 1.0
        iy, ix = _gradient(impulse, spacing_mm)
        noise = image_noise(magnitude, away) ** 2 * 0.5 * float(np.sum(ix**2) + np.sum(iy**2))
    j_across = float(np.mean(np.sum(g * across, 1) ** 2)) - noise
    j_along = float(np.mean(np.sum(g * along, 1) ** 2)) - noise
    if not j_across > 0:
        return 1.0
    return float(np.clip(np.sqrt(j_across / max(j_along, j_across / MAX_RATIO**2)), 1.0, MAX_RATIO))


def _gradient(image: np.ndarray, spacing_mm) -> tuple[np.ndarray, np.ndarray]:
    """(d/dy, d/dx) per mm of ``image`` after the register tracker's blur (``PRE_BLUR_PX``)."""
    return np.gradient(ndimage.gaussian_filter(image, PRE_BLUR_PX), *spacing_mm)


def wall_frame_weights(nodes_mm: np.ndarray, center_xy_mm, ratio: float) -> sp.csr_matrix:
    """W (2N, 2N) block-diagonal: node n's displacement turned into (across, along / ratio), so that errors of
    the stds the aperture gives come out alike (interleaved dofs, ``stages.conventions``)."""
    nodes_mm = np.asarray(nodes_mm, dtype=np.float64)
    along = circumferential_directions(nodes_mm, center_xy_mm)
    across = np.column_stack([along[:, 1], -along[:, 0]])
    blocks = np.stack([across, along / ratio], axis=1)  # (N, 2 rows, 2 components)
    n = len(nodes_mm)
    rows = np.repeat(np.arange(2 * n), 2)
    cols = (2 * np.arange(n)[:, None, None] + np.arange(2)[None, None, :]).repeat(2, axis=1).ravel()
    return sp.csr_matrix((blocks.ravel(), (rows, cols)), shape=(2 * n, 2 * n))
