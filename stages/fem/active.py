"""Active tension: the nodal forces of a contracting muscle, vectorised like the G-matrix.

Cardiac muscle contracts along its fibres, which at mid-wall run circumferentially in a short-axis
slice. The active-stress model of cardiac mechanics adds to the passive stress an active tension
T_e along the local circumferential direction c: sigma = D eps + T_e c (x) c. Equilibrium,
integral B^T sigma dA = f_ext, then reads

    K(E) U = f_ext + sum_e T_e F_e,   F_e = -t integral_e B^T [c_x^2, c_y^2, c_x c_y] dA,

so the active load is linear in the tensions (Ne,) and, unlike an eigenstrain, independent of the
moduli: a column per element, assembled as one sparse (n_dofs, Ne) matrix. A positive tension
shortens the fibres: on a ring it pulls the wall inwards (tested against Lamé's solution with a
uniform tension).
"""
from __future__ import annotations

import numpy as np
import scipy.sparse as sp

from elastomap.stages.conventions import element_dofs
from elastomap.stages.fem.elasticity import strain_displacement
from elastomap.stages.fem.elements import physical_gradients, shape_functions, triangle_quadrature
from elastomap.stages.fem.mesh import Mesh


def ring_center(mesh: Mesh) -> np.ndarray:
    """The cavity's centre (x, y) mm: the mean of the ``endo`` boundary nodes, else of all nodes."""
    ids = mesh.boundary.get("endo")
    return mesh.nodes[ids].mean(axis=0) if ids is not None and len(ids) else mesh.nodes.mean(axis=0)


def circumferential_directions(points: np.ndarray, center: np.ndarray) -> np.ndarray:
    """Unit circumferential direction c at points (..., 2) about ``center`` (x, y) mm, shape (..., 2).

    The sign of c is immaterial: the tension enters as c (x) c.
    """
    radial = np.asarray(points, dtype=np.float64) - np.asarray(center, dtype=np.float64)
    length = np.hypot(radial[..., 0], radial[..., 1])
    if np.any(length <= 0):
        raise ValueError("a point of the wall lies on the ring's centre: no circumferential direction there")
    return np.stack([-radial[..., 1], radial[..., 0]], axis=-1) / length[..., None]


def active_tension_matrix(mesh: Mesh, center: np.ndarray | None = None, *, thickness: float = 1.0) -> sp.csr_matrix:
    """F (n_dofs, Ne): column e holds the nodal forces (mN) of a unit tension (1 kPa) in element e
    along the circumferential direction about ``center`` (default ``ring_center``), so that
    sum_e T_e F_e = F @ T.

    The direction is taken at each quadrature point, not once per element, so that the fibres follow
    the ring inside curved elements (the load then converges at the elements' own order).

    Parameters
    ----------
    mesh : Mesh, 3- or 6-node triangles (mm)
    center : (2,) array, optional
    """
    center = ring_center(mesh) if center is None else np.asarray(center, dtype=np.float64)
    order = 1 if mesh.elements.shape[1] == 3 else 2
    # Degree 4 integrates the curved 6-node elements as their stiffness does; 2 serves the 3-node ones.
    quadrature = triangle_quadrature(2 if order == 1 else 4)
    dNdx, w = physical_gradients(mesh.nodes, mesh.elements, quadrature)
    N, _ = shape_functions(order, quadrature.points)
    points = np.einsum("qn,end->eqd", N, mesh.nodes[mesh.elements])  # (Ne, nq, 2)
    c = circumferential_directions(points, center)
    stress = np.stack([c[..., 0] ** 2, c[..., 1] ** 2, c[..., 0] * c[..., 1]], axis=-1)  # Voigt c (x) c, (Ne, nq, 3)
    values = -thickness * np.einsum("eq,eqki,eqk->ei", w, strain_displacement(dNdx), stress)  # (Ne, nd)
    dofs = element_dofs(mesh.elements)
    cols = np.repeat(np.arange(mesh.n_elements), dofs.shape[1])
    return sp.coo_matrix((values.ravel(), (dofs.ravel(), cols)), shape=(mesh.n_dofs, mesh.n_elements)).tocsr()
