"""Lagrange shape functions on the reference triangle and quadrature rules.

Reference triangle: (0, 0), (1, 0), (0, 1); barycentric L0 = 1 - xi - eta, L1 = xi, L2 = eta.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class Quadrature:
    """Points (nq, 2) on the reference triangle and weights (nq,) summing to its area 1/2."""

    points: np.ndarray
    weights: np.ndarray


def triangle_quadrature(degree: int) -> Quadrature:
    """A symmetric rule exact for polynomials up to ``degree`` (1, 2 or 4; Dunavant 1985)."""
    if degree <= 1:
        return Quadrature(np.array([[1 / 3, 1 / 3]]), np.array([0.5]))
    if degree == 2:
        p = np.array([[1 / 6, 1 / 6], [2 / 3, 1 / 6], [1 / 6, 2 / 3]])
        return Quadrature(p, np.full(3, 1 / 6))
    if degree <= 4:
        a, b = 0.445948490915965, 0.091576213509771
        wa, wb = 0.223381589678011, 0.109951743655322
        p = np.array([[a, a], [1 - 2 * a, a], [a, 1 - 2 * a], [b, b], [1 - 2 * b, b], [b, 1 - 2 * b]])
        return Quadrature(p, 0.5 * np.array([wa, wa, wa, wb, wb, wb]))
    raise ValueError(f"no triangle quadrature of degree {degree}; use 1, 2 or 4")


def shape_functions(order: int, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Shape functions and their reference gradients at reference points.

    Parameters
    ----------
    order : {1, 2}
    points : ndarray, shape (nq, 2)

    Returns
    -------
    N : ndarray, shape (nq, nn)
    dN : ndarray, shape (nq, nn, 2)
        Derivatives with respect to (xi, eta).
    """
    xi, eta = points[:, 0], points[:, 1]
    L = np.stack([1 - xi - eta, xi, eta], axis=1)  # (nq, 3)
    dL = np.array([[-1.0, -1.0], [1.0, 0.0], [0.0, 1.0]])  # (3, 2)
    if order == 1:
        return L, np.broadcast_to(dL, (len(points), 3, 2)).copy()
    if order != 2:
        raise ValueError(f"element order must be 1 or 2, got {order}")
    pairs = np.array([[0, 1], [1, 2], [2, 0]])
    corner = L * (2 * L - 1)
    mid = 4 * L[:, pairs[:, 0]] * L[:, pairs[:, 1]]
    d_corner = (4 * L - 1)[:, :, None] * dL[None]
    d_mid = 4 * (L[:, pairs[:, 0], None] * dL[pairs[:, 1]][None] + L[:, pairs[:, 1], None] * dL[pairs[:, 0]][None])
    return np.hstack([corner, mid]), np.concatenate([d_corner, d_mid], axis=1)


def physical_gradients(
    nodes: np.ndarray, elements: np.ndarray, quadrature: Quadrature
) -> tuple[np.ndarray, np.ndarray]:
    """Shape-function gradients in (x, y) and integration weights, isoparametric.

    Returns
    -------
    dNdx : ndarray, shape (Ne, nq, nn, 2)
    weights : ndarray, shape (Ne, nq)
        Quadrature weight times det J at each point.
    """
    order = 1 if elements.shape[1] == 3 else 2
    _, dN = shape_functions(order, quadrature.points)  # (nq, nn, 2)
    X = nodes[elements]  # (Ne, nn, 2)
    J = np.einsum("eni,qnj->eqij", X, dN)  # J[i, j] = d x_i / d xi_j
    det = J[..., 0, 0] * J[..., 1, 1] - J[..., 0, 1] * J[..., 1, 0]
    if np.any(det <= 0):
        raise ValueError("an element is inverted or degenerate (det J <= 0)")
    inv = np.empty_like(J)
    inv[..., 0, 0] = J[..., 1, 1] / det
    inv[..., 1, 1] = J[..., 0, 0] / det
    inv[..., 0, 1] = -J[..., 0, 1] / det
    inv[..., 1, 0] = -J[..., 1, 0] / det
    dNdx = np.einsum("qnj,eqji->eqni", dN, inv)
    return dNdx, det * quadrature.weights[None, :]
