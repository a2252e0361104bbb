"""A sparse spatial prior for the moduli at scale: the Matérn field of the SPDE approach (Lindgren, Rue and
Lindström, JRSS B 2011) on the element graph.

The dense prior of ``static.spatial_prior_precision`` inverts a Gaussian-kernel covariance: (Ne, Ne) in
memory and Ne^3 to form, out of reach beyond a few thousand elements. Here the modulus field x (one value
per element, piecewise constant) solves (kappa^2 - Laplacian) (tau x) = white noise, discretised by finite
volumes on the elements: with C = diag(element areas, mm^2) and G the two-point-flux Laplacian of the
element graph (weight l_ij / d_ij for neighbours sharing an edge of length l_ij whose centroids are d_ij
apart, mm), K = kappa^2 C + G and the precision Q = tau^2 K C^-1 K, sparse (each element couples to the
neighbours of its neighbours). For alpha = 2 in two dimensions (Matérn smoothness nu = 1) the correlation
at distance d is (kappa d) K_1(kappa d), the marginal variance 1 / (4 pi kappa^2 tau^2), and the
correlation falls to 0.13 at the range rho = sqrt(8) / kappa. ``length_mm`` is matched to the Gaussian
kernel exp(-d^2 / (2 length^2)) of the dense prior, which falls to exp(-2) = 0.135 at 2 length: rho = 2
length. The field is left free at the wall's boundary (zero flux), where its variance rises above the
interior's (up to about twice at an edge): a wall 10 mm thick against a 12 mm range is all near a boundary,
so ``matern_precision`` rescales Q to the requested variance on average (``variance_scale``).
"""
from __future__ import annotations

import numpy as np
import scipy.sparse as sp

from elastomap.stages.fem.mesh import Mesh
from elastomap.stages.identify.linalg import factor_positive_definite
from elastomap.stages.identify.priors import neighbour_pairs

PROBES = 32  # Hutchinson probes of the prior's mean variance (a 1/sqrt(32) = 18 % std on a single element,
# but the mean over Ne elements is far tighter)


def shared_edge_lengths(mesh: Mesh, pairs: np.ndarray) -> np.ndarray:
    """Length (mesh units) of the edge shared by each neighbour pair (n_pairs, 2) of triangles."""
    a, b = mesh.elements[pairs[:, 0], :3], mesh.elements[pairs[:, 1], :3]
    common = (a[:, :, None] == b[:, None, :]).any(axis=2)  # (n_pairs, 3): a's vertices that b also has
    vertices = np.where(common, a, -1)
    order = np.argsort(~common, axis=1, kind="stable")[:, :2]  # the two shared vertices first
    shared = np.take_along_axis(vertices, order, axis=1)
    return np.linalg.norm(mesh.nodes[shared[:, 0]] - mesh.nodes[shared[:, 1]], axis=1)


def element_laplacian(mesh: Mesh) -> tuple[sp.csr_matrix, np.ndarray]:
    """(G (Ne, Ne) the two-point-flux finite-volume Laplacian of the element graph, areas (Ne,))."""
    pairs = neighbour_pairs(mesh)
    centroids = mesh.centroids()
    weights = shared_edge_lengths(mesh, pairs) / np.linalg.norm(centroids[pairs[:, 0]] - centroids[pairs[:, 1]], axis=1)
    ne = mesh.n_elements
    rows = np.concatenate([pairs[:, 0], pairs[:, 1], pairs[:, 0], pairs[:, 1]])
    cols = np.concatenate([pairs[:, 1], pairs[:, 0], pairs[:, 0], pairs[:, 1]])
    values = np.concatenate([-weights, -weights, weights, weights])
    return sp.csr_matrix((values, (rows, cols)), shape=(ne, ne)), mesh.areas()


def matern_precision(mesh: Mesh, length_mm: float, std: float, *, rng=None, normalise: bool = True) -> sp.csr_matrix:
    """The sparse Matérn precision Q (Ne, Ne) of element moduli with marginal std ``std`` (the moduli's
    unit) and the range of a Gaussian kernel of ``length_mm`` (module docstring); with ``normalise``, scaled
    so that the mean of the elements' variances is std^2 (a Hutchinson estimate of the trace of Q^-1)."""
    if not length_mm > 0 or not std > 0:
        raise ValueError(f"length_mm and std must be > 0, got {length_mm} and {std}")
    G, areas = element_laplacian(mesh)
    kappa = np.sqrt(8.0) / (2.0 * length_mm)
    K = (kappa**2 * sp.diags(areas) + G).tocsr()
    tau2 = 1.0 / (4.0 * np.pi * kappa**2 * std**2)
    Q = (tau2 * (K @ sp.diags(1.0 / areas) @ K)).tocsr()
    if normalise:
        Q = Q * variance_scale(Q, std, rng=rng)
    return Q


def variance_scale(Q: sp.csr_matrix, std: float, *, rng=None) -> float:
    """The factor c for which c Q has a mean marginal variance std^2: c = mean(diag(Q^-1)) / std^2, the
    trace of Q^-1 estimated with ``PROBES`` Rademacher probes (z^T Q^-1 z), one sparse factorisation."""
    rng = np.random.default_rng(0) if rng is None else rng
    probes = rng.choice([-1.0, 1.0], size=(Q.shape[0], PROBES))
    solved = factor_positive_definite(Q).solve(probes)
    mean_variance = float(np.mean(np.sum(probes * solved, axis=0))) / Q.shape[0]
    return mean_variance / std**2
