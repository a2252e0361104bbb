"""Sparse global matrices, the G-matrix of the identification form, and boundary loads.

All assembly is one vectorised scatter into a COO matrix; no per-element Python loop.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp

from elastomap.stages.conventions import element_dofs
from elastomap.stages.fem.elasticity import element_mass, unit_element_stiffness
from elastomap.stages.fem.mesh import Mesh


def assemble(element_matrices: np.ndarray, dofs: np.ndarray, n_dofs: int, weights=None) -> sp.csr_matrix:
    """Sum of element matrices scattered into a global sparse matrix.

    Parameters
    ----------
    element_matrices : ndarray, shape (Ne, nd, nd)
    dofs : ndarray of int, shape (Ne, nd)
    n_dofs : int
    weights : ndarray, shape (Ne,), optional
        Per-element factor (e.g. Young's modulus).
    """
    values = element_matrices if weights is None else element_matrices * np.asarray(weights)[:, None, None]
    nd = dofs.shape[1]
    rows = np.repeat(dofs, nd, axis=1).ravel()
    cols = np.tile(dofs, (1, nd)).ravel()
    return sp.coo_matrix((values.ravel(), (rows, cols)), shape=(n_dofs, n_dofs)).tocsr()


@dataclass(frozen=True)
class ElasticModel:
    """Element matrices of a plane-strain linear elastic body, ready to assemble.

    Attributes
    ----------
    mesh : Mesh
    nu : float
        Poisson ratio.
    density : float
        Mass per unit volume (kg/mm^3 with kPa and mm gives forces in mN; any consistent units).
    thickness : float
    unit_stiffness : ndarray, shape (Ne, nd, nd)
        K'_e for E = 1 (paper eq. (7)).
    mass_consistent, mass_lumped : ndarray, shape (Ne, nd, nd)
    dofs : ndarray of int, shape (Ne, nd)
    """

    mesh: Mesh
    nu: float
    density: float
    thickness: float
    unit_stiffness: np.ndarray
    mass_consistent: np.ndarray
    mass_lumped: np.ndarray
    dofs: np.ndarray

    @classmethod
    def build(cls, mesh: Mesh, *, nu: float, density: float, thickness: float = 1.0) -> "ElasticModel":
        if density <= 0:
            raise ValueError(f"density must be positive, got {density}")
        return cls(
            mesh=mesh,
            nu=nu,
            density=density,
            thickness=thickness,
            unit_stiffness=unit_element_stiffness(mesh.nodes, mesh.elements, nu, thickness=thickness),
            mass_consistent=element_mass(mesh.nodes, mesh.elements, density, thickness=thickness),
            mass_lumped=element_mass(mesh.nodes, mesh.elements, density, thickness=thickness, lumped=True),
            dofs=element_dofs(mesh.elements),
        )

    @property
    def n_dofs(self) -> int:
        return self.mesh.n_dofs

    def stiffness(self, E: np.ndarray) -> sp.csr_matrix:
        """Global stiffness K(E), (n_dofs, n_dofs), for Young's modulus per element (Ne,)."""
        E = np.asarray(E, dtype=np.float64)
        if E.shape != (self.mesh.n_elements,):
            raise ValueError(f"E must have shape ({self.mesh.n_elements},), got {E.shape}")
        return assemble(self.unit_stiffness, self.dofs, self.n_dofs, E)

    def mass(self, *, lumped: bool = True) -> sp.csr_matrix:
        """Global mass matrix, (n_dofs, n_dofs)."""
        return assemble(self.mass_lumped if lumped else self.mass_consistent, self.dofs, self.n_dofs)

    def g_matrix(self, U: np.ndarray) -> sp.csr_matrix:
        """G(U), (n_dofs, Ne), with G(U) E = K(E) U (paper section 2.2, G1 and G2).

        Column e holds K'_e U_e scattered to element e's dofs: one vectorised scatter
        in place of the paper's element-by-element loop.
        """
        U = np.asarray(U, dtype=np.float64)
        if U.shape != (self.n_dofs,):
            raise ValueError(f"U must have shape ({self.n_dofs},), got {U.shape}")
        values = np.einsum("eij,ej->ei", self.unit_stiffness, U[self.dofs])
        ne, nd = self.dofs.shape
        cols = np.repeat(np.arange(ne), nd)
        return sp.coo_matrix((values.ravel(), (self.dofs.ravel(), cols)), shape=(self.n_dofs, ne)).tocsr()

    def element_forces(self, U: np.ndarray) -> np.ndarray:
        """K'_e U_e for every element and every row of U.

        Parameters
        ----------
        U : ndarray, shape (..., n_dofs)

        Returns
        -------
        ndarray, shape (..., Ne, nd)
        """
        return np.einsum("eij,...ej->...ei", self.unit_stiffness, np.asarray(U)[..., self.dofs])


def rayleigh_damping(M: sp.spmatrix, K: sp.spmatrix, alpha: float, beta: float) -> sp.csr_matrix:
    """C = alpha M + beta K."""
    return (alpha * M + beta * K).tocsr()


def pressure_load(mesh: Mesh, edges: np.ndarray, pressure: float) -> np.ndarray:
    """Nodal forces of a uniform pressure on boundary edges, shape (n_dofs,).

    Parameters
    ----------
    edges : ndarray of int, shape (n, 2) or (n, 3)
        Edges oriented with the body on their left (see ``mesh.boundary_edges``); the
        midside node third for quadratic meshes.
    pressure : float
        Positive pressure pushes on the body (traction -p n, n the outward normal).
    """
    edges = np.asarray(edges, dtype=np.int64)
    gauss_s, gauss_w = np.polynomial.legendre.leggauss(3)
    if edges.shape[1] == 2:
        N = np.stack([(1 - gauss_s) / 2, (1 + gauss_s) / 2], axis=1)
        dN = np.tile([-0.5, 0.5], (3, 1))
    else:
        N = np.stack([gauss_s * (gauss_s - 1) / 2, gauss_s * (gauss_s + 1) / 2, 1 - gauss_s**2], axis=1)
        dN = np.stack([gauss_s - 0.5, gauss_s + 0.5, -2 * gauss_s], axis=1)
    X = mesh.nodes[edges]  # (n, k, 2)
    tangent = np.einsum("qk,nkd->nqd", dN, X)  # dX/ds
    normal_ds = np.stack([tangent[..., 1], -tangent[..., 0]], axis=-1)  # outward n |dX/ds|
    traction = -pressure * normal_ds  # (n, q, 2)
    nodal = np.einsum("q,qk,nqd->nkd", gauss_w, N, traction)  # (n, k, 2)
    f = np.zeros(mesh.n_dofs)
    np.add.at(f, 2 * edges.ravel(), nodal[..., 0].ravel())
    np.add.at(f, 2 * edges.ravel() + 1, nodal[..., 1].ravel())
    return f
