"""The layout of every array that crosses a stage boundary, stated once.

- images: (T, H, W) float32; row index grows downward (y), column index rightward (x).
- points: (N, 2) float64 as (x, y) in mm (the ``rect`` benchmark is dimensionless).
- triangles: (Ne, 3) for linear, (Ne, 6) for quadratic elements, counter-clockwise,
  quadratic ordering [v0, v1, v2, m01, m12, m20] (midside nodes after the vertices).
- nodal vector fields: (..., 2N) interleaved [u0, v0, u1, v1, ...]; degree of freedom
  ``2 i`` is x of node ``i`` and ``2 i + 1`` its y.
- Young's modulus: (Ne,) in kPa, one value per element.

Converters between this layout and others live here, at the edges.
"""
from __future__ import annotations

import numpy as np

DOFS_PER_NODE = 2


def pixel_spacing(spacing_mm) -> tuple[float, float]:
    """(row, column) pixel spacing in mm from one number or two; ValueError unless both are positive."""
    spacing = np.broadcast_to(np.asarray(spacing_mm, dtype=np.float64), (2,))
    if not np.all(np.isfinite(spacing)) or np.any(spacing <= 0):
        raise ValueError(f"spacing_mm must be two positive lengths (row, column) in mm, got {spacing_mm!r}")
    return float(spacing[0]), float(spacing[1])


def node_dofs(nodes: np.ndarray) -> np.ndarray:
    """Interleaved degrees of freedom of the given nodes.

    Parameters
    ----------
    nodes : ndarray of int, shape (K,)

    Returns
    -------
    dofs : ndarray of int, shape (2K,)
        ``[2 n0, 2 n0 + 1, 2 n1, 2 n1 + 1, ...]``.
    """
    nodes = np.asarray(nodes, dtype=np.int64)
    return (DOFS_PER_NODE * nodes[:, None] + np.arange(DOFS_PER_NODE)).ravel()


def element_dofs(elements: np.ndarray) -> np.ndarray:
    """Degrees of freedom of each element, shape (Ne, 2 * nodes_per_element)."""
    elements = np.asarray(elements, dtype=np.int64)
    return (DOFS_PER_NODE * elements[:, :, None] + np.arange(DOFS_PER_NODE)).reshape(
        len(elements), -1
    )


def nodal_to_xy(field: np.ndarray) -> np.ndarray:
    """Interleaved nodal field (..., 2N) to (..., N, 2) as (x, y)."""
    field = np.asarray(field)
    return field.reshape(*field.shape[:-1], -1, DOFS_PER_NODE)


def xy_to_nodal(field: np.ndarray) -> np.ndarray:
    """Field (..., N, 2) as (x, y) to the interleaved layout (..., 2N)."""
    field = np.asarray(field)
    return field.reshape(*field.shape[:-2], -1)
