"""The ``mesh`` stage: a quality triangle mesh of the ventricular wall between two contours.

The wall of a short-axis slice is a ring: the endocardial and epicardial contours are both
star-shaped about the cavity centre. The mesh is structured in that frame: both contours are
resampled at the same polar angles (points on the contour polylines themselves), layers are
interpolated between them, and each quadrilateral cell is cut along alternating diagonals
(a checkerboard, no preferred shear direction). Cells are close to square for the chosen
element size, so every angle stays far above 20 degrees.
"""
from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np
from skimage import measure

from elastomap.stages.fem.mesh import Mesh, to_quadratic


@dataclass(frozen=True)
class MeshSettings:
    """element_size_mm: target edge length (default 3 mm gives about 300-600 elements on an
    adult left-ventricular wall); order: 1 (3-node) or 2 (6-node) triangles."""

    element_size_mm: float = 3.0
    order: int = 1

    def __post_init__(self):
        if not self.element_size_mm > 0:
            raise ValueError(f"element size must be > 0 mm, got {self.element_size_mm}")
        if self.order not in (1, 2):
            raise ValueError(f"element order must be 1 or 2, got {self.order}")


@dataclass(frozen=True)
class WallContours:
    """Closed polygons (K, 2) as (x, y) mm, counter-clockwise, first point not repeated."""

    endo: np.ndarray
    epi: np.ndarray


def polygon_area(points: np.ndarray) -> float:
    """Signed area (positive counter-clockwise) of a closed polygon (K, 2)."""
    x, y = points[:, 0], points[:, 1]
    return 0.5 * float(np.dot(x, np.roll(y, -1)) - np.dot(y, np.roll(x, -1)))


def contours_from_mask(mask: np.ndarray, spacing_mm=(1.0, 1.0)) -> WallContours:
    """Endocardial and epicardial contours of a ring-shaped wall mask (H, W) bool, in mm.

    Raises ValueError when the mask is not one ring (one wall around one cavity).
    """
    mask = np.asarray(mask, dtype=bool)
    if mask.ndim != 2 or not mask.any():
        raise ValueError("the wall mask must be a non-empty 2-D image")
    labels = measure.label(mask, connectivity=2)
    if labels.max() != 1:
        raise ValueError(f"the wall mask must be one connected ring, it has {labels.max()} pieces")
    padded = np.pad(mask.astype(float), 1)
    found = [c - 1 for c in measure.find_contours(padded, 0.5) if len(c) > 8 and np.allclose(c[0], c[-1])]
    if len(found) != 2:
        raise ValueError(f"the wall mask must be a ring (one hole), found {len(found)} closed boundaries")
    row_mm, col_mm = spacing_mm
    polygons = []
    for c in found:
        xy = np.column_stack([c[:-1, 1] * col_mm, c[:-1, 0] * row_mm])
        polygons.append(xy if polygon_area(xy) > 0 else xy[::-1])
    polygons.sort(key=polygon_area)
    return WallContours(endo=polygons[0], epi=polygons[1])


def resample_by_angle(polygon: np.ndarray, center: np.ndarray, angles: np.ndarray) -> np.ndarray:
    """Points of a star-shaped closed polygon at the given polar angles about ``center``.

    Each returned point lies on the polygon's edges (linear interpolation along them).
    """
    d = polygon - center
    a = np.unwrap(np.arctan2(d[:, 1], d[:, 0]))
    # Star-shaped and counter-clockwise: the polar angle grows along the contour, one turn.
    if not (np.all(np.diff(a) > 0) and a[-1] - a[0] < 2 * np.pi):
        raise ValueError("a wall contour is not star-shaped about the cavity centre; cannot mesh it as a ring")
    closed = np.vstack([polygon, polygon[:1]])
    a_closed = np.concatenate([a, [a[0] + 2 * np.pi]])
    target = a[0] + np.mod(angles - a[0], 2 * np.pi)
    seg = np.searchsorted(a_closed, target, side="right") - 1
    seg = np.clip(seg, 0, len(polygon) - 1)
    p0, p1 = closed[seg], closed[seg + 1]
    direction = np.column_stack([np.cos(target), np.sin(target)])
    edge = p1 - p0
    # The ray from the centre at that angle meets the edge between the two bracketing
    # vertices: center + s * direction = p0 + t * edge (the edge cannot be parallel to the
    # ray, since the angle grows strictly along it).
    denom = direction[:, 0] * edge[:, 1] - direction[:, 1] * edge[:, 0]
    rel = p0 - center
    s = (rel[:, 0] * edge[:, 1] - rel[:, 1] * edge[:, 0]) / denom
    return center + s[:, None] * direction


def mesh_wall(contours: WallContours, settings: MeshSettings = MeshSettings()) -> Mesh:
    """Triangle mesh of the ring between the contours, boundary sets ``endo`` and ``epi``.

    Raises ValueError when the element size leaves fewer than a dozen elements.
    """
    h = settings.element_size_mm
    center = contours.endo.mean(axis=0)
    r_endo = np.sqrt(polygon_area(contours.endo) / np.pi)
    r_epi = np.sqrt(polygon_area(contours.epi) / np.pi)
    thickness = r_epi - r_endo
    if thickness <= 0:
        raise ValueError("the epicardial contour must enclose the endocardial one")
    n_radial = max(1, int(round(thickness / h)))
    n_circ = int(round(np.pi * (r_endo + r_epi) / h))
    n_circ += n_circ % 2  # the checkerboard of diagonals closes around the ring
    if 2 * n_radial * n_circ < 12:
        raise ValueError(
            f"element size {h} mm leaves {2 * n_radial * n_circ} elements (fewer than a dozen): choose a smaller size"
        )
    angles = np.linspace(0.0, 2 * np.pi, n_circ, endpoint=False)
    inner = resample_by_angle(contours.endo, center, angles)
    outer = resample_by_angle(contours.epi, center, angles)
    frac = np.linspace(0.0, 1.0, n_radial + 1)
    nodes = (inner[None] * (1 - frac)[:, None, None] + outer[None] * frac[:, None, None]).reshape(-1, 2)
    j, i = np.meshgrid(np.arange(n_radial), np.arange(n_circ), indexing="ij")
    i, j = i.ravel(), j.ravel()
    ip = (i + 1) % n_circ
    n00, n10 = j * n_circ + i, j * n_circ + ip
    n01, n11 = (j + 1) * n_circ + i, (j + 1) * n_circ + ip
    even = (i + j) % 2 == 0
    tri_a = np.where(even[:, None], np.column_stack([n00, n01, n11]), np.column_stack([n00, n01, n10]))
    tri_b = np.where(even[:, None], np.column_stack([n00, n11, n10]), np.column_stack([n01, n11, n10]))
    elements = np.stack([tri_a, tri_b], axis=1).reshape(-1, 3)
    # (radius, angle) cells map to (x, y) keeping orientation when angle grows counter-clockwise.
    boundary = {"endo": np.arange(n_circ), "epi": n_radial * n_circ + np.arange(n_circ)}
    mesh = Mesh(nodes, elements, boundary)
    if settings.order == 2:
        mesh = to_quadratic(mesh, project=lambda p, on_b: _project_to_contours(p, on_b, contours))
        # Boundary sets in angular order, midsides included.
        ordered = {}
        for name, ids in mesh.boundary.items():
            d = mesh.nodes[ids] - center
            ordered[name] = ids[np.argsort(np.arctan2(d[:, 1], d[:, 0]))]
        mesh = replace(mesh, boundary=ordered)
    return mesh


def _project_to_contours(points: np.ndarray, on_boundary: np.ndarray, contours: WallContours) -> np.ndarray:
    """Boundary midside points onto the nearer of the two contours."""
    out = points.copy()
    ids = np.flatnonzero(on_boundary)
    on_endo = closest_on_polygon(points[ids], contours.endo)
    on_epi = closest_on_polygon(points[ids], contours.epi)
    nearer_endo = np.linalg.norm(points[ids] - on_endo, axis=1) < np.linalg.norm(points[ids] - on_epi, axis=1)
    out[ids] = np.where(nearer_endo[:, None], on_endo, on_epi)
    return out


def closest_on_polygon(points: np.ndarray, polygon: np.ndarray) -> np.ndarray:
    """Nearest point on a closed polygon's edges for each point (M, 2)."""
    a = polygon
    b = np.roll(polygon, -1, axis=0)
    ab = b - a
    t = np.clip(np.einsum("mkd,kd->mk", points[:, None, :] - a[None], ab) / np.einsum("kd,kd->k", ab, ab), 0, 1)
    proj = a[None] + t[..., None] * ab[None]
    dist = np.linalg.norm(points[:, None, :] - proj, axis=2)
    return proj[np.arange(len(points)), np.argmin(dist, axis=1)]


def distance_to_polygon(points: np.ndarray, polygon: np.ndarray) -> np.ndarray:
    """Distance (M,) from each point to a closed polygon's edges."""
    return np.linalg.norm(points - closest_on_polygon(points, polygon), axis=1)


def element_angles(mesh: Mesh) -> np.ndarray:
    """Interior angles (Ne, 3) in degrees of the vertex triangles."""
    p = mesh.nodes[mesh.elements[:, :3]]
    out = np.empty((len(p), 3))
    for k in range(3):
        u = p[:, (k + 1) % 3] - p[:, k]
        v = p[:, (k + 2) % 3] - p[:, k]
        cos = np.einsum("ed,ed->e", u, v) / (np.linalg.norm(u, axis=1) * np.linalg.norm(v, axis=1))
        out[:, k] = np.degrees(np.arccos(np.clip(cos, -1, 1)))
    return out


def label_regions(mesh: Mesh, region_mask: np.ndarray, spacing_mm=(1.0, 1.0), names=("remote", "infarct")) -> Mesh:
    """Region 1 for elements whose centroid falls in ``region_mask`` (H, W), else 0."""
    c = mesh.centroids()
    rows = np.clip(np.rint(c[:, 1] / spacing_mm[0]).astype(int), 0, region_mask.shape[0] - 1)
    cols = np.clip(np.rint(c[:, 0] / spacing_mm[1]).astype(int), 0, region_mask.shape[1] - 1)
    return replace(mesh, regions=np.asarray(region_mask, bool)[rows, cols].astype(np.int64), region_names=tuple(names))
