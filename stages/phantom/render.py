"""Synthetic short-axis MR images of a deforming ventricle ring (SPEC sections 4, 7 and 8).

Given the FEM motion of the wall (nodal displacements and velocities on a 6-node mesh), this
module renders what a scanner would give: a magnitude sequence with a bright blood pool,
mid-grey myocardium, a textured darker background, partial-volume edges, optional SPAMM-like
tags and Rician noise; and phase-contrast velocity maps (wrapped at the VENC, with phase noise
that grows where the magnitude is low). It also returns the ground truth on the image grid.

Coordinates follow :mod:`stages.conventions`: points are (x, y) in mm with x = column *
spacing and y = row * spacing, pixel centres at integer indices (y grows downward). The
wall is drawn from the linear sub-triangles of each 6-node element (corner triangles plus
the middle one), so its outline passes through the midside nodes and matches the ordered
``endo`` / ``epi`` node polygons exactly.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from matplotlib.path import Path
from matplotlib.tri import Triangulation
from scipy import ndimage

from elastomap.stages.conventions import nodal_to_xy
from elastomap.stages.fem.mesh import barycentric, signed_areas

# Sub-triangles of a 6-node triangle [v0, v1, v2, m01, m12, m20]: the three corner triangles
# and the middle one, each counter-clockwise when the parent is.
_SUB_TRIANGLES = np.array([[0, 3, 5], [3, 1, 4], [5, 4, 2], [3, 4, 5]])

MIN_SIZE = 16


# --------------------------------------------------------------------------- mesh sampling


def split_quadratic(elements: np.ndarray) -> np.ndarray:
    """Linear sub-triangles of 6-node triangles.

    Parameters
    ----------
    elements : ndarray of int, shape (Ne, 6)
        ``[v0, v1, v2, m01, m12, m20]``, counter-clockwise.

    Returns
    -------
    triangles : ndarray of int, shape (4 Ne, 3)
        Rows ``4 e .. 4 e + 3`` belong to element ``e``: ``[v0, m01, m20]``,
        ``[m01, v1, m12]``, ``[m20, m12, v2]``, ``[m01, m12, m20]``; counter-clockwise.
    """
    elements = np.asarray(elements)
    if elements.ndim != 2 or elements.shape[1] != 6:
        raise ValueError(f"elements must have shape (Ne, 6), got {elements.shape}")
    if not np.issubdtype(elements.dtype, np.integer):
        raise ValueError(f"elements must be integer node indices, got dtype {elements.dtype}")
    return elements[:, _SUB_TRIANGLES].reshape(-1, 3).astype(np.int64)


def locate(points: np.ndarray, triangles: np.ndarray, query: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Containing triangle and barycentric coordinates of query points.

    Parameters
    ----------
    points : ndarray, shape (N, 2)
        Node positions (x, y), mm.
    triangles : ndarray of int, shape (Nt, 3)
        Linear triangles; points outside every triangle (e.g. in a hole) are not found.
    query : ndarray, shape (M, 2)
        Positions (x, y), mm.

    Returns
    -------
    triangle : ndarray of int, shape (M,)
        Index into ``triangles``, -1 where the point is in no triangle.
    weights : ndarray, shape (M, 3)
        Barycentric coordinates of each point in its triangle (0 where not found).
    """
    points = np.asarray(points, dtype=np.float64)
    triangles = np.asarray(triangles, dtype=np.int64)
    query = np.asarray(query, dtype=np.float64)
    if points.ndim != 2 or points.shape[1] != 2:
        raise ValueError(f"points must have shape (N, 2), got {points.shape}")
    if triangles.ndim != 2 or triangles.shape[1] != 3:
        raise ValueError(f"triangles must have shape (Nt, 3), got {triangles.shape}")
    if triangles.size and (triangles.min() < 0 or triangles.max() >= len(points)):
        raise ValueError("triangles refer to points that do not exist")
    if query.ndim != 2 or query.shape[1] != 2:
        raise ValueError(f"query must have shape (M, 2), got {query.shape}")
    found = np.full(len(query), -1, dtype=np.int64)
    weights = np.zeros((len(query), 3))
    if len(query) == 0 or len(triangles) == 0:
        return found, weights
    # The trapezoid-map finder works on the given triangles only, so holes (the cavity)
    # stay holes; a Delaunay triangulation of the nodes would fill them.
    tri = Triangulation(points[:, 0], points[:, 1], triangles)
    found = np.asarray(tri.get_trifinder()(query[:, 0], query[:, 1]), dtype=np.int64)
    inside = found >= 0
    weights[inside] = barycentric(points[triangles[found[inside]]], query[inside])
    return found, weights


def interpolate(triangles: np.ndarray, found: np.ndarray, weights: np.ndarray, values: np.ndarray) -> np.ndarray:
    """Barycentric interpolation of nodal values at located points.

    Parameters
    ----------
    triangles : ndarray of int, shape (Nt, 3)
    found, weights : from :func:`locate`, shapes (M,) and (M, 3)
    values : ndarray, shape (..., N, k)
        Nodal values; leading axes (e.g. frames) are carried through.

    Returns
    -------
    ndarray, shape (..., M, k)
        NaN where ``found`` is -1.
    """
    values = np.asarray(values, dtype=np.float64)
    inside = found >= 0
    out = np.full(values.shape[:-2] + (len(found), values.shape[-1]), np.nan)
    corner = triangles[found[inside]]  # (K, 3)
    gathered = values[..., corner, :]  # (..., K, 3, k)
    out[..., inside, :] = np.einsum("...kjc,kj->...kc", gathered, weights[inside])
    return out


def sample_mesh(
    points_current: np.ndarray, triangles: np.ndarray, values: np.ndarray, query: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Nodal values interpolated at query points in a linear triangulation with holes.

    Parameters
    ----------
    points_current : ndarray, shape (N, 2)
        Node positions (x, y) in the configuration to sample (e.g. deformed), mm.
    triangles : ndarray of int, shape (Nt, 3)
        Linear triangles (see :func:`split_quadratic`); the cavity is a hole.
    values : ndarray, shape (N, k) or (N,)
        Nodal values.
    query : ndarray, shape (M, 2)
        Positions (x, y), mm.

    Returns
    -------
    values_at_query : ndarray, shape (M, k)
        Barycentric interpolation, NaN outside the triangles (``(M, 1)`` for 1-D values).
    inside : ndarray of bool, shape (M,)
    """
    values = np.asarray(values, dtype=np.float64)
    if values.ndim == 1:
        values = values[:, None]
    if values.ndim != 2 or values.shape[0] != len(points_current):
        raise ValueError(
            f"values must have shape ({len(points_current)}, k), got {np.shape(values)}"
        )
    found, weights = locate(points_current, triangles, query)
    return interpolate(np.asarray(triangles, dtype=np.int64), found, weights, values), found >= 0


# --------------------------------------------------------------------------- settings


@dataclass(frozen=True)
class RenderSettings:
    """How a phantom study is imaged.

    Attributes
    ----------
    size : int
        Image height = width in pixels (at least 16).
    spacing_mm : float
        Pixel spacing (rows and columns), mm.
    supersample : int
        Sub-pixels per pixel side; the magnitude is the mean over ``supersample**2``
        sub-pixels, which gives partial-volume edges and anti-aliased tags.
    snr_db : float or None
        SNR of the magnitude (SPEC section 8); None renders without noise.
    venc_mm_s : float or None
        Velocity encoding, mm/s; None picks 1.25 max |v| of the nodal velocities rounded up
        to a multiple of 5 mm/s (so that nothing wraps).
    blood, myocardium, background : float
        Noise-free intensities of the blood pool, the wall and the mean background.
    background_texture : float
        Relative amplitude of the background's smooth random texture (max |.| of the
        modulation), constant over frames.
    texture_scale_mm : float
        Standard deviation of the Gaussian low-pass that makes the texture, mm.
    tags : bool
        SPAMM-like grid of dark lines that move with the tissue.
    tag_spacing_mm, tag_width_mm : float
        Distance between tag lines and their full width at half depth, mm.
    tag_depth_start, tag_depth_end : float
        Tag depth at the first and the last frame (linear fade in between): a tag line
        multiplies the intensity by ``1 - depth``.
    right_ventricle : bool
        A right ventricle like a real short-axis slice's: a crescent of blood against the
        septal side of the wall (on screen, left of the LV: 120 degrees of arc, 12 mm deep,
        filling to 15 mm over the sequence with the LV) behind a 3 mm free wall. Its blood is
        as bright as the LV's and, like it, static in the velocity maps.
    fat : float
        Intensity of a 2.5 mm band of epicardial fat along the inferior side of the wall
        (on screen, below the LV; 0 = none). Real SSFP fat is nearly as bright as blood.
    coil_shading : float
        Relative amplitude of a smooth receive-coil bias field multiplying the whole image
        (brighter towards the top right; 0 = uniform).
    """

    size: int = 112
    spacing_mm: float = 1.0
    supersample: int = 4
    snr_db: float | None = 25.0
    venc_mm_s: float | None = None
    blood: float = 1.0
    myocardium: float = 0.45
    background: float = 0.15
    background_texture: float = 0.3
    texture_scale_mm: float = 4.0
    tags: bool = False
    tag_spacing_mm: float = 7.0
    tag_width_mm: float = 2.0
    tag_depth_start: float = 0.8
    tag_depth_end: float = 0.3
    right_ventricle: bool = False
    fat: float = 0.0
    coil_shading: float = 0.0

    def __post_init__(self):
        if not isinstance(self.size, (int, np.integer)) or isinstance(self.size, bool) or self.size < MIN_SIZE:
            raise ValueError(f"size must be an integer >= {MIN_SIZE} pixels, got {self.size!r}")
        if not isinstance(self.supersample, (int, np.integer)) or isinstance(self.supersample, bool) or self.supersample < 1:
            raise ValueError(f"supersample must be an integer >= 1, got {self.supersample!r}")
        _positive("spacing_mm", self.spacing_mm)
        if self.snr_db is not None and not math.isfinite(self.snr_db):
            raise ValueError(f"snr_db must be finite (or None for no noise), got {self.snr_db!r}")
        if self.venc_mm_s is not None:
            _positive("venc_mm_s", self.venc_mm_s)
        for name in ("blood", "myocardium", "background", "background_texture"):
            _nonnegative(name, getattr(self, name))
        if self.background_texture >= 1:
            raise ValueError(f"background_texture must be < 1 (intensity stays positive), got {self.background_texture!r}")
        for name in ("texture_scale_mm", "tag_spacing_mm", "tag_width_mm"):
            _positive(name, getattr(self, name))
        _nonnegative("fat", self.fat)
        if not (isinstance(self.coil_shading, (int, float, np.number)) and 0 <= self.coil_shading < 1):
            raise ValueError(f"coil_shading must lie in [0, 1), got {self.coil_shading!r}")
        for name in ("tag_depth_start", "tag_depth_end"):
            value = getattr(self, name)
            if not (math.isfinite(value) and 0 <= value <= 1):
                raise ValueError(f"{name} must lie in [0, 1], got {value!r}")


def _positive(name: str, value) -> None:
    if not (isinstance(value, (int, float, np.number)) and math.isfinite(value) and value > 0):
        raise ValueError(f"{name} must be a finite positive number, got {value!r}")


def _nonnegative(name: str, value) -> None:
    if not (isinstance(value, (int, float, np.number)) and math.isfinite(value) and value >= 0):
        raise ValueError(f"{name} must be a finite number >= 0, got {value!r}")


@dataclass(frozen=True)
class RenderedStudy:
    """A rendered phantom sequence and its ground truth on the image grid.

    Attributes
    ----------
    magnitude : ndarray of float32, shape (T, H, W)
        Noisy (Rician) magnitude, about [0, 1.2].
    magnitude_clean : ndarray of float32, shape (T, H, W)
        The same without noise.
    velocity : ndarray of float32, shape (T, 2, H, W)
        Measured velocity, mm/s: the noisy wrapped phase times VENC / pi, in [-VENC, VENC);
        component 0 along columns (x), 1 along rows (y).
    phase : ndarray of float32, shape (T, 2, H, W)
        Noisy wrapped phase, rad, in [-pi, pi).
    venc_mm_s : float
    noise_sigma : float
        Standard deviation of each of the real and imaginary noise channels (0 without noise).
    myocardium_mask, blood_mask : ndarray of bool, shape (T, H, W)
        Pixel centre inside the deformed wall / inside the deformed endocardium (not wall).
    truth_velocity : ndarray of float32, shape (T, 2, H, W)
        Tissue velocity at pixel centres inside the deformed wall, mm/s; 0 elsewhere.
    truth_displacement : ndarray of float32, shape (T, 2, H, W)
        Lagrangian displacement on the reference grid, mm: at every pixel centre inside the
        frame-0 wall, the displacement of the material point that sits there at frame 0;
        0 elsewhere.
    modulus_map : ndarray of float32, shape (H, W), or None
        Young's modulus at frame 0, kPa, NaN outside the wall (None without ``E_element``).
    """

    magnitude: np.ndarray
    magnitude_clean: np.ndarray
    velocity: np.ndarray
    phase: np.ndarray
    venc_mm_s: float
    noise_sigma: float
    myocardium_mask: np.ndarray
    blood_mask: np.ndarray
    truth_velocity: np.ndarray
    truth_displacement: np.ndarray
    modulus_map: np.ndarray | None


# --------------------------------------------------------------------------- image pieces


def pixel_centres(size: int, spacing_mm: float) -> np.ndarray:
    """Pixel centres (x, y) in mm of a size x size grid, row-major; shape (size**2, 2)."""
    rows, cols = np.mgrid[0:size, 0:size]
    return np.column_stack([cols.ravel(), rows.ravel()]).astype(np.float64) * spacing_mm


def subpixel_centres(size: int, spacing_mm: float, supersample: int) -> np.ndarray:
    """Sub-pixel centres (x, y) in mm, row-major on the (size s) x (size s) grid.

    Pixel ``i`` spans [i - 1/2, i + 1/2] in index units; its sub-pixels sit at
    ``i - 1/2 + (k + 1/2) / s``, so their mean is the pixel centre.
    """
    s = int(supersample)
    offsets = (np.arange(size * s) + 0.5) / s - 0.5  # index units
    rows, cols = np.meshgrid(offsets, offsets, indexing="ij")
    return np.column_stack([cols.ravel(), rows.ravel()]) * spacing_mm


def block_mean(image: np.ndarray, supersample: int) -> np.ndarray:
    """Mean over supersample x supersample blocks: (H s, W s) -> (H, W)."""
    s = int(supersample)
    h, w = image.shape[0] // s, image.shape[1] // s
    return image.reshape(h, s, w, s).mean(axis=(1, 3))


def background_texture(size: int, *, spacing_mm: float, scale_mm: float, rng: np.random.Generator) -> np.ndarray:
    """Smooth random texture of max |.| = 1 on the pixel grid, shape (size, size).

    White noise low-pass filtered by a Gaussian of std ``scale_mm`` (periodic boundary, so
    no edge artefacts), zero mean.
    """
    noise = rng.standard_normal((size, size))
    smooth = ndimage.gaussian_filter(noise, sigma=scale_mm / spacing_mm, mode="wrap")
    smooth -= smooth.mean()
    peak = np.max(np.abs(smooth))
    return smooth / peak if peak > 0 else smooth


def tag_profile(points: np.ndarray, *, spacing_mm: float, width_mm: float) -> np.ndarray:
    """Grid of tag lines at x = k spacing and y = k spacing, value 1 on a line, ~0 between.

    Each family is a Gaussian of the distance to the nearest line with full width at half
    maximum ``width_mm``; the two families combine as a union, 1 - (1 - lx)(1 - ly), so a
    crossing is as dark as a line and never darker.

    Parameters
    ----------
    points : ndarray, shape (M, 2)
        Material (reference) positions (x, y), mm.

    Returns
    -------
    ndarray, shape (M,)
    """
    d = points - spacing_mm * np.round(points / spacing_mm)
    lines = np.exp(-4.0 * np.log(2.0) * (d / width_mm) ** 2)
    return 1.0 - (1.0 - lines[:, 0]) * (1.0 - lines[:, 1])


def default_venc(V: np.ndarray) -> float:
    """1.25 max |v| over every velocity component, rounded up to a multiple of 5 mm/s (>= 5)."""
    vmax = float(np.max(np.abs(V))) if np.size(V) else 0.0
    return max(5.0, 5.0 * math.ceil(1.25 * vmax / 5.0 - 1e-9))


def wrap_phase(phase: np.ndarray) -> np.ndarray:
    """Phase wrapped into [-pi, pi) as float32 (strictly below float32 pi)."""
    wrapped = (np.mod(np.asarray(phase, dtype=np.float64) + np.pi, 2 * np.pi) - np.pi).astype(np.float32)
    # mod can round up to 2 pi, and the cast to float32 can round up to float32(pi).
    pi32 = np.float32(np.pi)
    return np.where(wrapped >= pi32, wrapped - np.float32(2 * np.pi), wrapped).astype(np.float32)


# --------------------------------------------------------------------------- rendering


def _check_inputs(nodes, elements, endo, epi, U, V):
    nodes = np.asarray(nodes, dtype=np.float64)
    if nodes.ndim != 2 or nodes.shape[1] != 2 or not np.all(np.isfinite(nodes)):
        raise ValueError(f"nodes must be a finite array of shape (N, 2), got {nodes.shape}")
    n = len(nodes)
    elements = np.asarray(elements)
    if elements.ndim != 2 or elements.shape[1] not in (3, 6) or not np.issubdtype(elements.dtype, np.integer):
        raise ValueError(f"elements must be integers of shape (Ne, 6) or (Ne, 3), got {elements.shape}")
    if elements.size == 0 or elements.min() < 0 or elements.max() >= n:
        raise ValueError("elements must be non-empty and refer to existing nodes")
    polygons = []
    for name, ids in (("endo", endo), ("epi", epi)):
        ids = np.asarray(ids)
        if ids.ndim != 1 or len(ids) < 3 or not np.issubdtype(ids.dtype, np.integer):
            raise ValueError(f"{name} must be at least 3 ordered node indices, got shape {ids.shape}")
        if ids.min() < 0 or ids.max() >= n:
            raise ValueError(f"{name} refers to nodes that do not exist")
        polygons.append(ids.astype(np.int64))
    U = np.asarray(U, dtype=np.float64)
    V = np.asarray(V, dtype=np.float64)
    for name, a in (("U", U), ("V", V)):
        if a.ndim != 2 or a.shape[1] != 2 * n or len(a) < 1:
            raise ValueError(f"{name} must have shape (T, {2 * n}), got {a.shape}")
        if not np.all(np.isfinite(a)):
            raise ValueError(f"{name} must be finite")
    if U.shape != V.shape:
        raise ValueError(f"U and V must have the same shape, got {U.shape} and {V.shape}")
    return nodes, elements.astype(np.int64), polygons[0], polygons[1], U, V


def _inside_polygon(vertices: np.ndarray, query: np.ndarray) -> np.ndarray:
    """Points inside a closed polygon, testing only those in its bounding box (speed)."""
    lo, hi = vertices.min(axis=0), vertices.max(axis=0)
    box = np.all((query >= lo) & (query <= hi), axis=1)
    inside = np.zeros(len(query), dtype=bool)
    inside[box] = Path(vertices, closed=False).contains_points(query[box])
    return inside


def _locate_in_box(points: np.ndarray, triangles: np.ndarray, query: np.ndarray):
    """:func:`locate` restricted to the mesh's bounding box (most sub-pixels are outside)."""
    lo, hi = points.min(axis=0), points.max(axis=0)
    box = np.flatnonzero(np.all((query >= lo) & (query <= hi), axis=1))
    found = np.full(len(query), -1, dtype=np.int64)
    weights = np.zeros((len(query), 3))
    found[box], weights[box] = locate(points, triangles, query[box])
    return found, weights


def element_map(nodes: np.ndarray, elements: np.ndarray, values: np.ndarray, size: int, spacing_mm: float) -> np.ndarray:
    """Per-element values (Ne,) on the reference pixel grid, (size, size) float32, NaN outside the wall.

    Parameters
    ----------
    nodes : (N, 2) reference node positions (x, y) mm; elements : (Ne, 6) or (Ne, 3).
    """
    triangles = split_quadratic(elements) if elements.shape[1] == 6 else elements
    per_element = 4 if elements.shape[1] == 6 else 1
    found, _ = _locate_in_box(nodes, triangles, pixel_centres(size, spacing_mm))
    out = np.full(size * size, np.nan)
    out[found >= 0] = np.asarray(values, dtype=np.float64)[found[found >= 0] // per_element]
    return out.reshape(size, size).astype(np.float32)


def coil_bias_field(points: np.ndarray, extent_mm: float, amplitude: float) -> np.ndarray:
    """Smooth multiplicative bias (n,) at points (n, 2) mm: 1 + amplitude * a tilted ramp."""
    if amplitude == 0:
        return np.ones(len(points))
    u = points / extent_mm - 0.5
    return 1.0 + amplitude * np.clip(u[:, 0] - u[:, 1], -1.0, 1.0)


def surroundings(epi_polygon: np.ndarray, points: np.ndarray, fill: float):
    """Masks (n,) of right-ventricular blood, its free wall and epicardial fat at points (n, 2) mm
    outside the wall, for the current epicardial polygon (K, 2) and filling fraction 0..1."""
    center = epi_polygon.mean(axis=0)
    d = points - center
    radius = np.hypot(d[:, 0], d[:, 1])
    angle = np.arctan2(d[:, 1], d[:, 0])
    e = epi_polygon - center
    e_angle = np.arctan2(e[:, 1], e[:, 0])
    order = np.argsort(e_angle)
    r_epi = np.interp(angle, e_angle[order], np.hypot(e[order, 0], e[order, 1]), period=2 * np.pi)
    depth = radius - r_epi
    # RV: on screen left of the LV (angle pi), 120 degrees, tapering to the ends of the crescent.
    off = np.abs(np.angle(np.exp(1j * (angle - np.pi))))
    taper = np.clip(1 - (off / np.deg2rad(60)) ** 2, 0, None)
    rv_depth = (12.0 + 3.0 * fill) * np.sqrt(taper)
    rv_blood = (depth > 0) & (depth < rv_depth)
    rv_wall = (depth >= rv_depth) & (depth < rv_depth + 3.0) & (taper > 0)
    # Fat: below the LV on screen (angle +pi/2 with y downward), 100 degrees, 2.5 mm thick.
    below = np.abs(np.angle(np.exp(1j * (angle - np.pi / 2)))) < np.deg2rad(50)
    fat = below & (depth > 0) & (depth < 2.5)
    return rv_blood, rv_wall, fat


def render_frames(
    nodes: np.ndarray,
    elements: np.ndarray,
    endo: np.ndarray,
    epi: np.ndarray,
    U: np.ndarray,
    V: np.ndarray,
    settings: RenderSettings = RenderSettings(),
    *,
    rng: np.random.Generator,
    E_element: np.ndarray | None = None,
) -> RenderedStudy:
    """Render magnitude and phase-contrast velocity frames of a moving wall mesh.

    Parameters
    ----------
    nodes : ndarray, shape (N, 2)
        Reference (frame-0) node positions (x, y), mm.
    elements : ndarray of int, shape (Ne, 6) or (Ne, 3)
        Wall elements, counter-clockwise; the cavity is a hole.
    endo, epi : ndarray of int, shape (Ne_endo,), (Ne_epi,)
        Boundary nodes ordered around the ring (closed, first not repeated), midside nodes
        included. ``endo`` bounds the blood pool; ``epi`` is checked but the wall itself
        comes from the mesh.
    U, V : ndarray, shape (T, 2N)
        Nodal displacement from the reference, mm, and velocity, mm/s; interleaved.
    settings : RenderSettings
    rng : numpy.random.Generator
        The only source of randomness: background texture, magnitude noise, phase noise
        (drawn in that order).
    E_element : ndarray, shape (Ne,), optional
        Young's modulus per element, kPa, for ``modulus_map``.

    Returns
    -------
    RenderedStudy

    Notes
    -----
    Magnitude: each sub-pixel is blood (inside the deformed endocardial polygon), wall
    (inside the deformed mesh) or background (textured); pixels average their sub-pixels.
    Tags (optional) multiply every class by ``1 - depth(t) * profile(X)`` where ``X`` is the
    material reference position for wall sub-pixels (so tags move with the wall) and the
    sub-pixel position itself for blood and the static background.
    Noise: ``sigma = rms(clean magnitude over the sequence) 10^(-SNR/20)`` (SPEC section 8);
    magnitude ``|m + sigma (n1 + i n2)|`` (Rician).
    Velocity: tissue velocity at pixel centres inside the wall, 0 in blood and background
    (a static pool is enough for a phantom). Phase of each component is the angle of
    ``m exp(i pi v / VENC) + sigma (n1 + i n2)`` with fresh noise: its noise std is about
    ``sigma / m`` where ``m >> sigma`` and it is uniform on [-pi, pi) where there is no
    signal, as in a real phase-contrast acquisition. It is wrapped to [-pi, pi), and
    velocity = phase VENC / pi.
    """
    if not isinstance(settings, RenderSettings):
        raise ValueError(f"settings must be a RenderSettings, got {type(settings).__name__}")
    if not isinstance(rng, np.random.Generator):
        raise ValueError(f"rng must be a numpy.random.Generator, got {type(rng).__name__}")
    nodes, elements, endo, epi, U, V = _check_inputs(nodes, elements, endo, epi, U, V)
    if E_element is not None:
        E_element = np.asarray(E_element, dtype=np.float64)
        if E_element.shape != (len(elements),):
            raise ValueError(f"E_element must have shape ({len(elements)},), got {E_element.shape}")
    triangles = split_quadratic(elements) if elements.shape[1] == 6 else elements
    if np.any(signed_areas(nodes, triangles) <= 0):
        raise ValueError("elements must be counter-clockwise with positive area at the reference nodes")

    size, h, s = int(settings.size), float(settings.spacing_mm), int(settings.supersample)
    n_frames = len(U)
    disp = nodal_to_xy(U)  # (T, N, 2)
    vel = nodal_to_xy(V)
    centres = pixel_centres(size, h)
    subs = subpixel_centres(size, h, s)
    venc = float(settings.venc_mm_s) if settings.venc_mm_s is not None else default_venc(V)

    # Texture on the pixel grid, interpolated to sub-pixels: the same seed gives the same
    # background whatever the supersampling.
    texture = background_texture(size, spacing_mm=h, scale_mm=settings.texture_scale_mm, rng=rng)
    sub_index = subs[:, ::-1].T / h  # (row, col) in index units
    texture_sub = ndimage.map_coordinates(texture, sub_index, order=1, mode="nearest")
    background = settings.background * (1.0 + settings.background_texture * texture_sub)
    if settings.tags:
        static_tags = tag_profile(subs, spacing_mm=settings.tag_spacing_mm, width_mm=settings.tag_width_mm)
        fade = np.linspace(0.0, 1.0, n_frames) if n_frames > 1 else np.zeros(1)
        depths = settings.tag_depth_start + (settings.tag_depth_end - settings.tag_depth_start) * fade

    shading = coil_bias_field(subs, size * h, settings.coil_shading)
    clean = np.empty((n_frames, size, size))
    wall_mask = np.empty((n_frames, size, size), dtype=bool)
    blood_mask = np.empty((n_frames, size, size), dtype=bool)
    truth_velocity = np.zeros((n_frames, 2, size, size))
    # Checked for every frame before any work: the point finder needs a valid triangulation.
    corners = (nodes + disp)[:, triangles]  # (T, Nt, 3, 2)
    d1, d2 = corners[:, :, 1] - corners[:, :, 0], corners[:, :, 2] - corners[:, :, 0]
    inverted = np.flatnonzero(np.any(d1[..., 0] * d2[..., 1] - d1[..., 1] * d2[..., 0] <= 0, axis=1))
    if inverted.size:
        raise ValueError(f"U inverts or collapses an element at frame {int(inverted[0])}")
    for t in range(n_frames):
        current = nodes + disp[t]
        # Sub-pixel classes for the partial-volume magnitude.
        found, weights = _locate_in_box(current, triangles, subs)
        wall = found >= 0
        blood = _inside_polygon(current[endo], subs) & ~wall
        intensity = background.copy()
        outside = ~wall & ~blood
        if settings.right_ventricle or settings.fat > 0:
            fill = t / max(n_frames - 1, 1)
            rv_blood, rv_wall, fat = surroundings(current[epi], subs[outside], fill)
            values = intensity[outside]
            if settings.fat > 0:
                values[fat] = settings.fat
            if settings.right_ventricle:
                values[rv_wall] = settings.myocardium
                values[rv_blood] = settings.blood
            intensity[outside] = values
        intensity[blood] = settings.blood
        intensity[wall] = settings.myocardium
        if settings.tags:
            profile = static_tags.copy()
            reference = interpolate(triangles, found[wall], weights[wall], nodes)
            profile[wall] = tag_profile(reference, spacing_mm=settings.tag_spacing_mm, width_mm=settings.tag_width_mm)
            intensity *= 1.0 - depths[t] * profile
        intensity = intensity * shading
        clean[t] = block_mean(intensity.reshape(size * s, size * s), s)
        # Masks and tissue velocity at pixel centres.
        found_c, weights_c = _locate_in_box(current, triangles, centres)
        wall_c = found_c >= 0
        wall_mask[t] = wall_c.reshape(size, size)
        blood_mask[t] = (_inside_polygon(current[endo], centres) & ~wall_c).reshape(size, size)
        v = interpolate(triangles, found_c[wall_c], weights_c[wall_c], vel[t])  # (K, 2)
        truth_velocity[t].reshape(2, -1)[:, wall_c] = v.T

    # Lagrangian displacement: located once in the reference mesh, evaluated for all frames.
    found0, weights0 = _locate_in_box(nodes, triangles, centres)
    wall0 = found0 >= 0
    truth_displacement = np.zeros((n_frames, 2, size * size))
    u0 = interpolate(triangles, found0[wall0], weights0[wall0], disp)  # (T, K, 2)
    truth_displacement[:, :, wall0] = np.swapaxes(u0, 1, 2)
    truth_displacement = truth_displacement.reshape(n_frames, 2, size, size)
    modulus_map = None if E_element is None else element_map(nodes, elements, E_element, size, h)

    # Noise (SPEC section 8): sigma per real / imaginary channel.
    sigma = 0.0
    if settings.snr_db is not None:
        sigma = float(np.sqrt(np.mean(clean**2)) * 10 ** (-settings.snr_db / 20))
    noise = sigma * rng.standard_normal((2,) + clean.shape)
    magnitude = np.hypot(clean + noise[0], noise[1])
    true_phase = np.pi * truth_velocity / venc
    phase_noise = sigma * rng.standard_normal((2,) + truth_velocity.shape)
    signal = clean[:, None] * np.exp(1j * true_phase) + (phase_noise[0] + 1j * phase_noise[1])
    phase = wrap_phase(np.angle(signal))
    velocity = (phase.astype(np.float64) * (venc / np.pi)).astype(np.float32)

    return RenderedStudy(
        magnitude=magnitude.astype(np.float32),
        magnitude_clean=clean.astype(np.float32),
        velocity=velocity,
        phase=phase,
        venc_mm_s=venc,
        noise_sigma=sigma,
        myocardium_mask=wall_mask,
        blood_mask=blood_mask,
        truth_velocity=truth_velocity.astype(np.float32),
        truth_displacement=truth_displacement.astype(np.float32),
        modulus_map=modulus_map,
    )
