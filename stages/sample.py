"""The ``sample`` stage: nodal kinematics of the mesh from the dense Lagrangian fields.

The tracked displacement and velocity live on the reference pixel grid, inside the
reference wall; nodes on the contours sit at the wall's edge, up to a pixel beyond the last
wall pixel centre, where plain bilinear interpolation would mix in the zeros outside and a
nearest-value fill would hold the edge value constant (biased wherever the field has a
gradient across the wall, as the radial displacement of a pressurised ring does). The field
is kept inside the wall and continued linearly beyond it (``masked_fields.extend_beyond_mask``),
then interpolated bilinearly: exact for fields linear across the edge.
"""
from __future__ import annotations

import numpy as np
from scipy import ndimage

from elastomap.stages.masked_fields import extend_beyond_mask


def sample_kinematics(
    nodes_mm: np.ndarray, displacement: np.ndarray, velocity: np.ndarray, wall: np.ndarray, spacing_mm=(1.0, 1.0)
) -> tuple[np.ndarray, np.ndarray]:
    """U, Udot (T, 2N) interleaved, mm and mm/s, at node positions (N, 2) as (x, y) mm.

    Parameters
    ----------
    displacement, velocity : (T, 2, H, W), component 0 along x (columns).
    wall : (H, W) bool, the reference wall.
    """
    nodes_mm = np.asarray(nodes_mm, dtype=np.float64)
    wall = np.asarray(wall, dtype=bool)
    if displacement.shape != velocity.shape or displacement.shape[2:] != wall.shape:
        raise ValueError("displacement, velocity (T, 2, H, W) and the wall mask (H, W) must share one grid")
    rows = nodes_mm[:, 1] / spacing_mm[0]
    cols = nodes_mm[:, 0] / spacing_mm[1]
    grown = ndimage.binary_dilation(wall, iterations=2)
    outside = ~ndimage.map_coordinates(grown.astype(float), [rows, cols], order=0, mode="constant").astype(bool)
    if np.any(outside):
        raise ValueError(f"{int(outside.sum())} mesh nodes lie outside the tracked wall; mesh and motion disagree")

    def at_nodes(field):
        """(2, H, W) -> (2N,) interleaved."""
        extended = extend_beyond_mask(np.asarray(field, dtype=np.float64), wall)
        out = np.empty(2 * len(nodes_mm))
        for comp in (0, 1):
            out[comp::2] = ndimage.map_coordinates(extended[comp], [rows, cols], order=1, mode="nearest")
        return out

    U = np.stack([at_nodes(frame) for frame in displacement])
    Udot = np.stack([at_nodes(frame) for frame in velocity])
    return U, Udot
