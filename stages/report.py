"""The ``report`` stage's science: the stiffness map on the image grid and its comparison with an infarct mask.

Pure functions on arrays (no file I/O). Conventions (``stages.conventions``): lengths in mm, Young's
modulus in kPa; image coordinates x = column index * column spacing, y = row index * row spacing, pixel
centres at integer indices; ``spacing_mm`` is ``(row spacing, column spacing)``.

The infarct metrics follow SPEC section 8:

- ``auc``: ROC area of the per-pixel stiffness inside the wall as a score for the infarct mask;
- ``dice``: Dice of {stiffness > Otsu threshold of the wall's values} against the infarct mask in the wall;
- ``ratio``: median stiffness in the infarct over the median in the remote wall (wall pixels farther than
  5 mm from the infarct).
"""
from __future__ import annotations

import numpy as np
from scipy import ndimage, stats
from skimage.filters import threshold_otsu

from elastomap.stages.conventions import pixel_spacing
from elastomap.stages.fem.mesh import barycentric, signed_areas

# Barycentric coordinates are dimensionless: a pixel centre on an element's edge is inside it.
_EDGE_TOLERANCE = 1e-9
# Relative posterior std (std / E) above which an element counts as poorly identified.
POORLY_IDENTIFIED = 0.5


def rasterize_elements(nodes, triangles, values, shape, spacing_mm) -> np.ndarray:
    """Paint one value per element on the image grid.

    A pixel takes the value of the element that contains its centre (row ``r``, column ``c`` sits at
    ``x = c * spacing_mm[1]``, ``y = r * spacing_mm[0]``). Elements are closed: a centre on an edge
    shared by two elements takes the value of the one with the lower index.

    Parameters
    ----------
    nodes : ndarray, shape (N, 2)
        Node positions (x, y), mm.
    triangles : ndarray of int, shape (Ne, 3) or (Ne, 6)
        Node indices per element; of 6-node elements only the vertices (first 3 columns) are used, so a
        curved edge is taken as straight.
    values : ndarray, shape (Ne,)
        One value per element (e.g. Young's modulus, kPa).
    shape : tuple of int
        ``(H, W)`` of the image grid.
    spacing_mm : float or (float, float)
        Pixel spacing ``(row, column)`` in mm.

    Returns
    -------
    image : ndarray of float32, shape (H, W)
        The element values, NaN where the pixel centre is in no element.
    """
    nodes = np.asarray(nodes, dtype=np.float64)
    triangles = np.asarray(triangles)
    values = np.asarray(values, dtype=np.float64)
    if nodes.ndim != 2 or nodes.shape[1] != 2:
        raise ValueError(f"nodes must have shape (N, 2), got {nodes.shape}")
    if triangles.ndim != 2 or triangles.shape[1] not in (3, 6) or not np.issubdtype(triangles.dtype, np.integer):
        raise ValueError(
            f"triangles must be integers of shape (Ne, 3) or (Ne, 6), got {triangles.dtype} {triangles.shape}"
        )
    if triangles.size and (triangles.min() < 0 or triangles.max() >= len(nodes)):
        raise ValueError("triangles refer to nodes that do not exist")
    if values.shape != (len(triangles),):
        raise ValueError(f"values must have shape (Ne,) = ({len(triangles)},), got {values.shape}")
    if len(shape) != 2 or min(shape) < 0:
        raise ValueError(f"shape must be (H, W), got {shape!r}")
    H, W = int(shape[0]), int(shape[1])
    sy, sx = pixel_spacing(spacing_mm)

    image = np.full((H, W), np.nan, dtype=np.float32)
    if len(triangles) == 0 or H == 0 or W == 0:
        return image
    p = nodes[triangles[:, :3]]  # (Ne, 3, 2)
    degenerate = signed_areas(nodes, triangles[:, :3]) == 0
    if np.any(degenerate):
        raise ValueError(f"triangles holds {int(np.sum(degenerate))} degenerate (zero-area) elements")

    # Candidate pixels: those whose centre lies in each element's bounding box.
    lo, hi = p.min(axis=1), p.max(axis=1)
    c0 = np.clip(np.ceil(lo[:, 0] / sx - _EDGE_TOLERANCE), 0, W).astype(np.int64)
    c1 = np.clip(np.floor(hi[:, 0] / sx + _EDGE_TOLERANCE), -1, W - 1).astype(np.int64)
    r0 = np.clip(np.ceil(lo[:, 1] / sy - _EDGE_TOLERANCE), 0, H).astype(np.int64)
    r1 = np.clip(np.floor(hi[:, 1] / sy + _EDGE_TOLERANCE), -1, H - 1).astype(np.int64)
    n_cols = np.maximum(c1 - c0 + 1, 0)
    count = n_cols * np.maximum(r1 - r0 + 1, 0)
    element = np.repeat(np.arange(len(triangles)), count)
    local = np.arange(count.sum()) - np.repeat(np.cumsum(count) - count, count)
    cols = c0[element] + local % n_cols[element]
    rows = r0[element] + local // n_cols[element]

    inside = np.all(barycentric(p[element], np.column_stack([cols * sx, rows * sy])) >= -_EDGE_TOLERANCE, axis=1)

    owner = np.full(H * W, len(triangles), dtype=np.int64)
    np.minimum.at(owner, rows[inside] * W + cols[inside], element[inside])
    covered = owner < len(triangles)
    image.ravel()[covered] = values[owner[covered]]
    return image


def _check_map_and_mask(stiffness_map, infarct_mask, map_name: str) -> tuple[np.ndarray, np.ndarray]:
    stiffness_map = np.asarray(stiffness_map, dtype=np.float64)
    infarct_mask = np.asarray(infarct_mask)
    if stiffness_map.ndim != 2:
        raise ValueError(f"{map_name} must be an image (H, W), got shape {stiffness_map.shape}")
    if infarct_mask.shape != stiffness_map.shape:
        raise ValueError(
            f"infarct_mask has shape {infarct_mask.shape} but {map_name} has shape {stiffness_map.shape}: "
            "the mask must be on the same image grid"
        )
    return stiffness_map, infarct_mask != 0


def infarct_in_wall(stiffness_map, infarct_mask) -> np.ndarray:
    """The infarct pixels that every score and picture counts: nonzero in the mask and inside the wall.

    Parameters
    ----------
    stiffness_map : ndarray, shape (H, W)
        The wall is its finite pixels (NaN outside).
    infarct_mask : ndarray, shape (H, W)
        Nonzero = infarct, on the same grid.

    Returns
    -------
    in_infarct : ndarray of bool, shape (H, W)
    """
    stiffness_map, infarct = _check_map_and_mask(stiffness_map, infarct_mask, "stiffness_map")
    return np.isfinite(stiffness_map) & infarct


def _remote_wall(wall, infarct, spacing_mm, remote_distance_mm) -> np.ndarray:
    """Wall pixels farther than ``remote_distance_mm`` from every infarct pixel: all of it without an infarct."""
    if not remote_distance_mm >= 0:
        raise ValueError(f"remote_distance_mm must be >= 0 mm, got {remote_distance_mm}")
    if not infarct.any():
        return wall.copy()
    # Distance (mm) from each pixel centre to the nearest infarct pixel centre, 0 inside the infarct.
    distance = ndimage.distance_transform_edt(~infarct, sampling=pixel_spacing(spacing_mm))
    return wall & (distance > remote_distance_mm)


def skipped_scores_reason(infarct_mask) -> str | None:
    """Why the infarct scores are not computed, or None when they are.

    A missing mask and an empty one (a healthy control: nothing to find) are no error; a mask that
    misses the wall still is one (:func:`infarct_metrics` raises).

    Parameters
    ----------
    infarct_mask : ndarray, shape (H, W), or None
        Nonzero = infarct.
    """
    if infarct_mask is None:
        return "no infarct mask"
    if not np.any(infarct_mask):
        return "infarct mask is empty (a healthy control)"
    return None


def _infarct_and_remote(stiffness_map, infarct, spacing_mm, remote_distance_mm, map_name):
    """Wall, infarct-in-wall and remote-wall pixel masks (H, W) bool; raises when a group is empty."""
    wall = np.isfinite(stiffness_map)
    in_infarct = wall & infarct
    remote = _remote_wall(wall, infarct, spacing_mm, remote_distance_mm)
    if not in_infarct.any():
        raise ValueError(f"the wall (finite pixels of {map_name}) holds no infarct pixel: cannot compare")
    if not remote.any():
        raise ValueError(
            f"the wall (finite pixels of {map_name}) holds no remote pixel "
            f"(farther than {remote_distance_mm:g} mm from the infarct): cannot compare"
        )
    return wall, in_infarct, remote


def _median_ratio(stiffness_map, in_infarct, remote) -> float:
    return float(np.median(stiffness_map[in_infarct]) / np.median(stiffness_map[remote]))


def dice(a: np.ndarray, b: np.ndarray) -> float:
    """Dice overlap 2 |a & b| / (|a| + |b|) of two boolean masks of one shape (0 when both are empty)."""
    return float(2 * (a & b).sum() / max(a.sum() + b.sum(), 1))


def roc_auc(scores, positive) -> float:
    """Area under the ROC curve of ``scores`` for the labels ``positive``, ties counted as 1/2.

    The Mann-Whitney form: the fraction of (positive, negative) pairs in which the positive scores
    higher, plus half the tied pairs, from average ranks (``scipy.stats.rankdata``).

    Parameters
    ----------
    scores : ndarray, shape (M,)
    positive : ndarray of bool, shape (M,)
        Needs at least one positive and one negative.
    """
    scores = np.asarray(scores, dtype=np.float64)
    positive = np.asarray(positive, dtype=bool)
    n_pos = int(positive.sum())
    n_neg = positive.size - n_pos
    if n_pos == 0 or n_neg == 0:
        raise ValueError(f"the ROC area needs positives and negatives, got {n_pos} and {n_neg}")
    ranks = stats.rankdata(scores)
    u = ranks[positive].sum() - n_pos * (n_pos + 1) / 2.0
    return float(u / (n_pos * n_neg))


def infarct_metrics(stiffness_map, infarct_mask, spacing_mm, *, remote_distance_mm: float = 5.0) -> dict:
    """Compare a stiffness map with an infarct mask (SPEC section 8).

    Parameters
    ----------
    stiffness_map : ndarray, shape (H, W)
        Young's modulus, kPa; the wall is its finite pixels (NaN outside).
    infarct_mask : ndarray, shape (H, W)
        Nonzero = infarct, on the same grid.
    spacing_mm : float or (float, float)
        Pixel spacing ``(row, column)`` in mm.
    remote_distance_mm : float
        Remote wall pixels are farther than this (Euclidean, mm) from every infarct pixel.

    Returns
    -------
    metrics : dict
        ``auc`` (ROC area of the stiffness as a score for infarct, over wall pixels, ties 1/2),
        ``dice`` (Dice of {stiffness > Otsu threshold of the wall's values} against infarct, in the wall),
        ``ratio`` (median stiffness in infarct-and-wall over the median in the remote wall),
        ``n_infarct_px`` and ``n_remote_px`` (pixel counts of those two groups).

    Raises
    ------
    ValueError
        When the mask is not on the map's grid, or the wall holds no infarct or no remote pixel.
    """
    stiffness_map, infarct = _check_map_and_mask(stiffness_map, infarct_mask, "stiffness_map")
    wall, in_infarct, remote = _infarct_and_remote(
        stiffness_map, infarct, spacing_mm, remote_distance_mm, "stiffness_map"
    )
    values = stiffness_map[wall]
    labels = infarct[wall]
    high = values > threshold_otsu(values)
    dice = 2.0 * np.sum(high & labels) / (np.sum(high) + np.sum(labels))
    return {
        "auc": roc_auc(values, labels),
        "dice": float(dice),
        "ratio": _median_ratio(stiffness_map, in_infarct, remote),
        "n_infarct_px": int(in_infarct.sum()),
        "n_remote_px": int(remote.sum()),
    }


def contractility_metrics(contractility_map, infarct_mask, spacing_mm, *, remote_distance_mm: float = 5.0) -> dict:
    """Compare a contractility map (H, W) (NaN outside the wall) with an infarct mask: an infarct does not
    contract, so *low* contractility is the score. ``auc`` and ``dice`` are those of
    :func:`infarct_metrics` on the negated map (Dice of the pixels below the wall's Otsu threshold);
    ``ratio`` is the median contractility of the infarct over the remote wall's (0 for an akinetic
    infarct); ``n_infarct_px``, ``n_remote_px`` as there.
    """
    contractility_map = np.asarray(contractility_map, dtype=np.float64)
    metrics = infarct_metrics(-contractility_map, infarct_mask, spacing_mm, remote_distance_mm=remote_distance_mm)
    value_map, infarct = _check_map_and_mask(contractility_map, infarct_mask, "contractility_map")
    _, in_infarct, remote = _infarct_and_remote(value_map, infarct, spacing_mm, remote_distance_mm, "contractility_map")
    metrics["ratio"] = _median_ratio(value_map, in_infarct, remote)
    return metrics


def true_ratio(true_modulus_map, infarct_mask, spacing_mm, *, remote_distance_mm: float = 5.0) -> float:
    """The ``ratio`` of :func:`infarct_metrics` on a ground-truth modulus map.

    Parameters
    ----------
    true_modulus_map : ndarray, shape (H, W)
        True Young's modulus, kPa, NaN outside its wall.
    infarct_mask : ndarray, shape (H, W)
        Nonzero = infarct.
    spacing_mm : float or (float, float)
        Pixel spacing ``(row, column)`` in mm.
    remote_distance_mm : float
        As in :func:`infarct_metrics`.

    Returns
    -------
    ratio : float
        Median true modulus in infarct-and-wall over the median in the remote wall.
    """
    true_map, infarct = _check_map_and_mask(true_modulus_map, infarct_mask, "true_modulus_map")
    _, in_infarct, remote = _infarct_and_remote(true_map, infarct, spacing_mm, remote_distance_mm, "true_modulus_map")
    return _median_ratio(true_map, in_infarct, remote)


def true_group_moduli(true_modulus_map, infarct_mask, spacing_mm, *, remote_distance_mm: float = 5.0) -> dict:
    """Median true modulus of the infarct and of the remote wall, the groups of :func:`infarct_metrics`.

    The parameters are those of :func:`true_ratio`; here ``infarct_mask`` may be empty (a healthy
    control: then the whole wall is remote).

    Returns
    -------
    moduli : dict
        ``{"infarct", "remote"}``, kPa, each None where its group holds no pixel.
    """
    true_map, infarct = _check_map_and_mask(true_modulus_map, infarct_mask, "true_modulus_map")
    wall = np.isfinite(true_map)
    groups = {"infarct": wall & infarct, "remote": _remote_wall(wall, infarct, spacing_mm, remote_distance_mm)}
    return {name: float(np.median(true_map[group])) if group.any() else None for name, group in groups.items()}


def relative_std_summary(E, std, *, poorly_identified: float = POORLY_IDENTIFIED) -> dict:
    """Median posterior relative std and the share of poorly identified elements.

    Parameters
    ----------
    E, std : ndarray, shape (Ne,)
        Young's modulus per element and its posterior std, kPa.
    poorly_identified : float
        Relative std (std / E) above which an element counts as poorly identified.

    Returns
    -------
    summary : dict
        ``median_relative_std`` (median of std / E over the elements, a fraction) and
        ``poorly_identified_fraction`` (fraction of the elements with std / E above ``poorly_identified``).
    """
    E = np.asarray(E, dtype=np.float64)
    std = np.asarray(std, dtype=np.float64)
    if std.shape != E.shape or E.ndim != 1 or E.size == 0:
        raise ValueError(f"E and std must both have shape (Ne,), got {E.shape} and {std.shape}")
    relative = std / E
    return {"median_relative_std": float(np.median(relative)),
            "poorly_identified_fraction": float(np.mean(relative > poorly_identified))}


def modulus_summary(E) -> dict:
    """Median and 5th / 95th percentiles of per-element Young's moduli.

    Parameters
    ----------
    E : ndarray, shape (Ne,)
        Young's modulus per element, kPa; all finite.

    Returns
    -------
    summary : dict
        ``{"median", "p05", "p95"}`` as floats, kPa.
    """
    E = np.asarray(E, dtype=np.float64).ravel()
    if E.size == 0:
        raise ValueError("E is empty: no element moduli to summarise")
    if not np.all(np.isfinite(E)):
        raise ValueError(f"E holds {int(np.sum(~np.isfinite(E)))} non-finite moduli")
    p05, median, p95 = np.percentile(E, [5.0, 50.0, 95.0])
    return {"median": float(median), "p05": float(p05), "p95": float(p95)}


def peak_frame(displacement: np.ndarray, wall: np.ndarray) -> int:
    """The frame whose mean displacement magnitude over the reference wall (H, W) is largest;
    ``displacement`` (T, 2, H, W) mm."""
    wall = np.asarray(wall).astype(bool)
    return int(np.argmax([np.hypot(d[0][wall], d[1][wall]).mean() for d in displacement]))
