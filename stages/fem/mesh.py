"""The triangle mesh type, builders for the benchmark rectangle and the ring, and edges.

Elements are counter-clockwise in the (x, y) frame (positive signed area).
Quadratic elements list their midside nodes after the vertices: [v0, v1, v2, m01, m12, m20].
"""
from __future__ import annotations

from dataclasses import dataclass, field, replace
from typing import Callable

import numpy as np


@dataclass(frozen=True)
class Mesh:
    """A triangle mesh.

    Attributes
    ----------
    nodes : ndarray, shape (N, 2)
        Node coordinates (x, y).
    elements : ndarray of int, shape (Ne, 3) or (Ne, 6)
        Node indices per element, counter-clockwise.
    boundary : dict of str to ndarray of int
        Named node sets (e.g. ``"bottom"``, ``"endo"``).
    regions : ndarray of int, shape (Ne,)
        Region label per element (0 where there is only one region).
    region_names : tuple of str
        Name of each region label.
    """

    nodes: np.ndarray
    elements: np.ndarray
    boundary: dict = field(default_factory=dict)
    regions: np.ndarray | None = None
    region_names: tuple = ("all",)

    def __post_init__(self):
        nodes = np.ascontiguousarray(self.nodes, dtype=np.float64)
        elements = np.ascontiguousarray(self.elements, dtype=np.int64)
        if nodes.ndim != 2 or nodes.shape[1] != 2:
            raise ValueError(f"nodes must have shape (N, 2), got {nodes.shape}")
        if elements.ndim != 2 or elements.shape[1] not in (3, 6):
            raise ValueError(f"elements must have shape (Ne, 3) or (Ne, 6), got {elements.shape}")
        if elements.size and (elements.min() < 0 or elements.max() >= len(nodes)):
            raise ValueError("elements refer to nodes that do not exist")
        regions = (
            np.zeros(len(elements), dtype=np.int64)
            if self.regions is None
            else np.asarray(self.regions, dtype=np.int64)
        )
        if regions.shape != (len(elements),):
            raise ValueError(f"regions must have shape ({len(elements)},), got {regions.shape}")
        object.__setattr__(self, "nodes", nodes)
        object.__setattr__(self, "elements", elements)
        object.__setattr__(self, "regions", regions)
        object.__setattr__(
            self, "boundary", {k: np.asarray(v, dtype=np.int64) for k, v in self.boundary.items()}
        )
        if np.any(signed_areas(nodes, elements[:, :3]) <= 0):
            raise ValueError("every element must be counter-clockwise with positive area")

    @property
    def n_nodes(self) -> int:
        return len(self.nodes)

    @property
    def n_elements(self) -> int:
        return len(self.elements)

    @property
    def n_dofs(self) -> int:
        return 2 * len(self.nodes)

    @property
    def order(self) -> int:
        """Polynomial order of the elements: 1 (3-node) or 2 (6-node)."""
        return 1 if self.elements.shape[1] == 3 else 2

    def centroids(self) -> np.ndarray:
        """Element centroids from the vertices, shape (Ne, 2)."""
        return self.nodes[self.elements[:, :3]].mean(axis=1)

    def areas(self) -> np.ndarray:
        """Element areas from the vertices (straight sides), shape (Ne,)."""
        return signed_areas(self.nodes, self.elements[:, :3])


def signed_areas(nodes: np.ndarray, triangles: np.ndarray) -> np.ndarray:
    """Signed area of each triangle, positive when counter-clockwise; shape (Ne,)."""
    p = nodes[triangles]
    d1 = p[:, 1] - p[:, 0]
    d2 = p[:, 2] - p[:, 0]
    return 0.5 * (d1[:, 0] * d2[:, 1] - d1[:, 1] * d2[:, 0])


def barycentric(corners: np.ndarray, points: np.ndarray) -> np.ndarray:
    """Barycentric coordinates (K, 3) of points (K, 2) in the triangles with corners (K, 3, 2), one
    triangle per point (none degenerate); a point is inside where all three are >= 0."""
    d1 = corners[:, 1] - corners[:, 0]
    d2 = corners[:, 2] - corners[:, 0]
    q = points - corners[:, 0]
    det = d1[:, 0] * d2[:, 1] - d1[:, 1] * d2[:, 0]
    l1 = (q[:, 0] * d2[:, 1] - q[:, 1] * d2[:, 0]) / det
    l2 = (d1[:, 0] * q[:, 1] - d1[:, 1] * q[:, 0]) / det
    return np.column_stack([1.0 - l1 - l2, l1, l2])


def rectangle_mesh(width: float, height: float, h: float) -> Mesh:
    """Structured mesh of [0, width] x [0, height] with nodes every ``h``.

    Each square is split into two triangles along a diagonal whose direction alternates
    between neighbouring squares (a checkerboard), so the mesh has no preferred shear
    direction. Boundary node sets: ``bottom`` (y = 0), ``top``, ``left`` (x = 0), ``right``.
    """
    nx = int(round(width / h))
    ny = int(round(height / h))
    if nx < 1 or ny < 1 or not np.isclose(nx * h, width) or not np.isclose(ny * h, height):
        raise ValueError(f"h = {h} must divide width {width} and height {height}")
    xs = np.linspace(0.0, width, nx + 1)
    ys = np.linspace(0.0, height, ny + 1)
    X, Y = np.meshgrid(xs, ys)  # (ny+1, nx+1), row j is y index
    nodes = np.column_stack([X.ravel(), Y.ravel()])
    j, i = np.meshgrid(np.arange(ny), np.arange(nx), indexing="ij")
    i, j = i.ravel(), j.ravel()
    n00 = j * (nx + 1) + i
    n10 = n00 + 1
    n01 = n00 + nx + 1
    n11 = n01 + 1
    even = (i + j) % 2 == 0
    tri_a = np.where(even[:, None], np.column_stack([n00, n10, n11]), np.column_stack([n00, n10, n01]))
    tri_b = np.where(even[:, None], np.column_stack([n00, n11, n01]), np.column_stack([n10, n11, n01]))
    elements = np.stack([tri_a, tri_b], axis=1).reshape(-1, 3)
    ids = np.arange(len(nodes))
    boundary = {
        "bottom": ids[np.isclose(nodes[:, 1], 0.0)],
        "top": ids[np.isclose(nodes[:, 1], height)],
        "left": ids[np.isclose(nodes[:, 0], 0.0)],
        "right": ids[np.isclose(nodes[:, 0], width)],
    }
    return Mesh(nodes, elements, boundary)


def annulus_mesh(
    r_inner: float, r_outer: float, n_radial: int, n_circumferential: int, *, center=(0.0, 0.0)
) -> Mesh:
    """Structured mesh of the ring r_inner <= r <= r_outer.

    Boundary node sets ``inner`` and ``outer``. Quadrilateral cells alternate their diagonal
    in a checkerboard, as in :func:`rectangle_mesh`.
    """
    if n_circumferential % 2:
        raise ValueError("n_circumferential must be even for the checkerboard of diagonals")
    radii = np.linspace(r_inner, r_outer, n_radial + 1)
    angles = np.linspace(0.0, 2 * np.pi, n_circumferential, endpoint=False)
    R, A = np.meshgrid(radii, angles, indexing="ij")  # (nr+1, nc)
    nodes = np.column_stack([center[0] + (R * np.cos(A)).ravel(), center[1] + (R * np.sin(A)).ravel()])
    j, i = np.meshgrid(np.arange(n_radial), np.arange(n_circumferential), indexing="ij")
    i, j = i.ravel(), j.ravel()
    ip = (i + 1) % n_circumferential
    n00 = j * n_circumferential + i
    n10 = j * n_circumferential + ip
    n01 = (j + 1) * n_circumferential + i
    n11 = (j + 1) * n_circumferential + ip
    # (radius, angle) -> (x, y) keeps orientation: increasing angle is counter-clockwise.
    even = (i + j) % 2 == 0
    tri_a = np.where(even[:, None], np.column_stack([n00, n01, n11]), np.column_stack([n00, n01, n10]))
    tri_b = np.where(even[:, None], np.column_stack([n00, n11, n10]), np.column_stack([n01, n11, n10]))
    elements = np.stack([tri_a, tri_b], axis=1).reshape(-1, 3)
    boundary = {
        "inner": np.arange(n_circumferential),
        "outer": np.arange(n_circumferential) + n_radial * n_circumferential,
    }
    return Mesh(nodes, elements, boundary)


def unique_edges(triangles: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Unique vertex edges of a triangle mesh.

    Returns
    -------
    edges : ndarray of int, shape (n_edges, 2)
        Sorted vertex pairs.
    element_edges : ndarray of int, shape (Ne, 3)
        Index into ``edges`` of the edges (v0 v1), (v1 v2), (v2 v0) of each element.
    """
    local = np.array([[0, 1], [1, 2], [2, 0]])
    all_edges = np.sort(triangles[:, local], axis=2).reshape(-1, 2)
    edges, inverse = np.unique(all_edges, axis=0, return_inverse=True)
    return edges, inverse.reshape(-1, 3)


def to_quadratic(mesh: Mesh, *, project: Callable[[np.ndarray, np.ndarray], np.ndarray] | None = None) -> Mesh:
    """The same mesh with 6-node triangles: a midside node on every edge.

    Parameters
    ----------
    mesh : Mesh
        A mesh of 3-node triangles.
    project : callable, optional
        ``project(points, on_boundary)`` returns moved midside points, shape (K, 2), for
        curved boundaries (``on_boundary`` is a bool mask of boundary edges). Without it the
        midside nodes sit at the edge midpoints (straight-sided elements).

    Returns
    -------
    Mesh
        Boundary sets gain the midside nodes of edges whose two ends are both in the set.
    """
    if mesh.order != 1:
        raise ValueError("to_quadratic expects a mesh of 3-node triangles")
    edges, element_edges = unique_edges(mesh.elements)
    mid = mesh.nodes[edges].mean(axis=1)
    counts = np.bincount(element_edges.ravel(), minlength=len(edges))
    on_boundary = counts == 1
    if project is not None:
        mid = np.asarray(project(mid, on_boundary), dtype=np.float64)
    nodes = np.vstack([mesh.nodes, mid])
    mid_ids = mesh.n_nodes + element_edges
    elements = np.column_stack([mesh.elements, mid_ids])
    boundary = {}
    for name, ids in mesh.boundary.items():
        member = np.zeros(mesh.n_nodes, dtype=bool)
        member[ids] = True
        both = member[edges[:, 0]] & member[edges[:, 1]] & on_boundary
        boundary[name] = np.concatenate([ids, mesh.n_nodes + np.flatnonzero(both)])
    return replace(mesh, nodes=nodes, elements=elements, boundary=boundary)


def boundary_edges(mesh: Mesh) -> np.ndarray:
    """Boundary edges oriented with the body on their left.

    Returns
    -------
    edges : ndarray of int, shape (n_boundary_edges, 2) or (n_boundary_edges, 3)
        ``[start, end]`` vertices, plus the midside node for quadratic meshes.
    """
    tri = mesh.elements
    local = np.array([[0, 1, 3], [1, 2, 4], [2, 0, 5]]) if mesh.order == 2 else np.array([[0, 1], [1, 2], [2, 0]])
    oriented = tri[:, local].reshape(-1, local.shape[1])
    key = np.sort(oriented[:, :2], axis=1)
    _, inverse, counts = np.unique(key, axis=0, return_inverse=True, return_counts=True)
    return oriented[counts[inverse.ravel()] == 1]


def edges_within(edges: np.ndarray, node_set: np.ndarray) -> np.ndarray:
    """The edges whose every node belongs to ``node_set``."""
    member = np.zeros(int(max(edges.max(), np.max(node_set))) + 1, dtype=bool)
    member[node_set] = True
    return edges[member[edges].all(axis=1)]


def circle_projection(radii, center=(0.0, 0.0)) -> Callable[[np.ndarray, np.ndarray], np.ndarray]:
    """A ``project`` for :func:`to_quadratic` that puts boundary midside nodes on circles.

    Each boundary midside point moves radially onto the nearest of ``radii`` around
    ``center`` (curved 6-node edges on a ring); interior points stay where they are.
    """
    radii = np.asarray(radii, dtype=np.float64)
    c = np.asarray(center, dtype=np.float64)

    def project(points: np.ndarray, on_boundary: np.ndarray) -> np.ndarray:
        out = points.copy()
        d = points[on_boundary] - c
        r = np.hypot(d[:, 0], d[:, 1])
        target = radii[np.argmin(np.abs(r[:, None] - radii[None, :]), axis=1)]
        out[on_boundary] = c + d * (target / r)[:, None]
        return out

    return project
