"""The ``sample`` stage: nodal kinematics of the mesh from the dense Lagrangian fields.

The tracked displacement and velocity live on the reference pixel grid, inside the
reference wall; nodes on the contours sit at the wall's edge, where plain bilinear
interpolation would mix in the zeros outside. Mask-normalised bilinear interpolation uses
only wall pixels (it reproduces fields linear across the wall exactly wherever the four
neighbours are in the wall, and extrapolates from the wall side at the edge).
"""
from __future__ import annotations

import numpy as np
from scipy import ndimage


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
    # Grow the wall by two pixels with nearest-wall values so edge nodes interpolate from inside.
    _, (ri, ci) = ndimage.distance_transform_edt(~wall, return_indices=True)
    grown = ndimage.binary_dilation(wall, iterations=2)

    def at_nodes(field):
        filled = np.where(grown, field[..., ri, ci], 0.0)
        return np.stack([ndimage.map_coordinates(f, [rows, cols], order=1, mode="nearest") for f in filled])

    T = len(displacement)
    U = np.empty((T, 2 * len(nodes_mm)))
    Udot = np.empty_like(U)
    for t in range(T):
        for comp in (0, 1):
            U[t, comp::2] = at_nodes(displacement[t, comp][None])[0]
            Udot[t, comp::2] = at_nodes(velocity[t, comp][None])[0]
    outside = ~ndimage.map_coordinates(grown.astype(float), [rows, cols], order=0, mode="constant").astype(bool)
    if np.any(outside):
        raise ValueError(f"{int(outside.sum())} mesh nodes lie outside the tracked wall; mesh and motion disagree")
    return U, Udot
