"""Plane-strain linear elasticity: constitutive law and element matrices, vectorised.

The element stiffness is linear in the element's Young's modulus, K_e = E_e K'_e
(paper eq. (7)); everything here is computed for unit modulus.
"""
from __future__ import annotations

import numpy as np

from elastomap.stages.fem.elements import physical_gradients, shape_functions, triangle_quadrature


def lame_parameters(E, nu):
    """Lamé parameters (lambda, mu) of Young's modulus E and Poisson ratio nu."""
    return E * nu / ((1 + nu) * (1 - 2 * nu)), E / (2 * (1 + nu))


def plane_strain_matrix(E: float, nu: float) -> np.ndarray:
    """Material matrix D (3, 3) mapping [exx, eyy, gxy] to [sxx, syy, sxy] (paper eq. (2))."""
    if not 0 <= nu < 0.5:
        raise ValueError(f"Poisson ratio must lie in [0, 0.5), got {nu}")
    lam, mu = lame_parameters(E, nu)
    return np.array([[lam + 2 * mu, lam, 0.0], [lam, lam + 2 * mu, 0.0], [0.0, 0.0, mu]])


def strain_displacement(dNdx: np.ndarray) -> np.ndarray:
    """Strain-displacement matrices B, shape (..., 3, 2 nn), interleaved dofs.

    Parameters
    ----------
    dNdx : ndarray, shape (..., nn, 2)
    """
    nn = dNdx.shape[-2]
    B = np.zeros(dNdx.shape[:-2] + (3, 2 * nn))
    B[..., 0, 0::2] = dNdx[..., 0]
    B[..., 1, 1::2] = dNdx[..., 1]
    B[..., 2, 0::2] = dNdx[..., 1]
    B[..., 2, 1::2] = dNdx[..., 0]
    return B


def unit_element_stiffness(
    nodes: np.ndarray, elements: np.ndarray, nu: float, *, thickness: float = 1.0
) -> np.ndarray:
    """K'_e = t * integral of B^T D' B over the element, for E = 1; shape (Ne, 2nn, 2nn)."""
    order = 1 if elements.shape[1] == 3 else 2
    # Degree 2 would be exact on straight 6-node triangles; degree 4 also serves curved ones.
    quad = triangle_quadrature(1 if order == 1 else 4)
    dNdx, w = physical_gradients(nodes, elements, quad)
    B = strain_displacement(dNdx)
    D = plane_strain_matrix(1.0, nu)
    return thickness * np.einsum("eq,eqki,kl,eqlj->eij", w, B, D, B, optimize=True)


def element_mass(
    nodes: np.ndarray, elements: np.ndarray, density: float, *, thickness: float = 1.0, lumped: bool = False
) -> np.ndarray:
    """Element mass matrices, shape (Ne, 2nn, 2nn).

    Consistent: rho t integral N^T N. Lumped: HRZ (the consistent diagonal scaled to the
    element mass), which keeps the corner masses of 6-node triangles positive where
    row-sum lumping makes them zero; for 3-node triangles it equals row-sum lumping.
    """
    order = 1 if elements.shape[1] == 3 else 2
    quad = triangle_quadrature(2 * order)
    N, _ = shape_functions(order, quad.points)
    _, w = physical_gradients(nodes, elements, quad)
    scalar = density * thickness * np.einsum("eq,qi,qj->eij", w, N, N)  # (Ne, nn, nn)
    if lumped:
        diag = np.einsum("eii->ei", scalar)
        total = scalar.sum(axis=(1, 2))
        diag = diag * (total / diag.sum(axis=1))[:, None]
        scalar = np.einsum("ei,ij->eij", diag, np.eye(N.shape[1]))
    nn = N.shape[1]
    out = np.zeros((len(elements), 2 * nn, 2 * nn))
    out[:, 0::2, 0::2] = scalar
    out[:, 1::2, 1::2] = scalar
    return out
