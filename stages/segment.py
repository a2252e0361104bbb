"""The ``segment`` stage: the left-ventricular wall in short-axis magnitude images.

A ring prior in polar coordinates about the blood pool. Dark lines thinner than a few pixels (tags) are
filled by a grey closing, the image is smoothed and split into three intensity classes by multi-Otsu (background,
myocardium, bright blood). Along rays from the pool's centre, the endocardium is where the
profile first falls below the myocardium/blood threshold and the epicardium where it then
falls below the background/myocardium threshold; the two radii are smoothed around the ring
(circular median, then a truncated Fourier series) so that noise and trabecular spikes do
not make the contours jagged. Each frame is segmented with the centre of its own pool.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy import ndimage
from skimage.filters import threshold_multiotsu

N_ANGLES = 180
HARMONICS = 8


@dataclass(frozen=True)
class SegmentSettings:
    """smoothing_mm: Gaussian smoothing before thresholding; ray_step_px: radial sampling;
    line_removal_mm: radius of the grey closing that fills dark lines thinner than it (tags);
    min_thickness_mm: median wall thickness below which no wall is accepted (a smoothed edge
    between the pool and the background is about 2 px wide and must not pass for a wall)."""

    smoothing_mm: float = 1.5
    ray_step_px: float = 0.25
    line_removal_mm: float = 2.0
    min_thickness_mm: float = 3.0

    def __post_init__(self):
        if self.smoothing_mm < 0 or self.ray_step_px <= 0 or self.line_removal_mm < 0:
            raise ValueError("smoothing_mm and line_removal_mm must be >= 0 and ray_step_px > 0")


@dataclass(frozen=True)
class Segmentation:
    """myocardium (T, H, W) bool; endo, epi: (T, K, 2) contour polygons in pixels (x = col, y = row);
    centers (T, 2) blood-pool centres (x, y) in pixels."""

    myocardium: np.ndarray
    endo: np.ndarray
    epi: np.ndarray
    centers: np.ndarray


def smooth_circular(radii: np.ndarray, window: int = 15, harmonics: int = HARMONICS) -> np.ndarray:
    """Circular median then low-pass Fourier smoothing of radii sampled at equal angles."""
    med = ndimage.median_filter(radii, size=window, mode="wrap")
    spectrum = np.fft.rfft(med)
    spectrum[harmonics + 1 :] = 0
    return np.fft.irfft(spectrum, n=len(radii))


def blood_pool_center(image: np.ndarray, blood_threshold: float, frame: int) -> np.ndarray:
    """(x, y) centroid of the bright connected region nearest the image centre."""
    bright = ndimage.binary_opening(image > blood_threshold, iterations=2)
    labels, n = ndimage.label(bright)
    if n == 0:
        raise ValueError(f"frame {frame}: no bright blood pool found; is this a short-axis image of the LV?")
    H, W = image.shape
    centroids = np.array(ndimage.center_of_mass(bright, labels, range(1, n + 1)))  # (row, col)
    sizes = ndimage.sum(bright, labels, range(1, n + 1))
    dist = np.hypot(centroids[:, 0] - (H - 1) / 2, centroids[:, 1] - (W - 1) / 2)
    # Prefer big and central: the left-ventricular pool of a short-axis slice.
    score = sizes / (1 + dist / (0.1 * min(H, W))) ** 2
    best = int(np.argmax(score))
    if sizes[best] < 20:
        raise ValueError(f"frame {frame}: the bright region is too small to be a blood pool ({int(sizes[best])} px)")
    return np.array([centroids[best, 1], centroids[best, 0]])


def segment_frame(image: np.ndarray, settings: SegmentSettings, frame: int, spacing_mm: float = 1.0):
    """(mask (H, W) bool, endo radii (N_ANGLES,), epi radii (N_ANGLES,), center (x, y)) in pixels."""
    image = image.astype(np.float64)
    radius = int(round(settings.line_removal_mm / spacing_mm))
    if radius > 0:
        # Grey closing fills dark lines thinner than the disk (tag lines) and keeps the
        # edges of regions wider than it (pool, wall).
        yy, xx = np.mgrid[-radius : radius + 1, -radius : radius + 1]
        image = ndimage.grey_closing(image, footprint=xx**2 + yy**2 <= radius**2)
    sm = ndimage.gaussian_filter(image, settings.smoothing_mm / spacing_mm)
    if not np.isfinite(sm).all() or sm.max() - sm.min() <= 1e-12 * max(abs(sm.max()), 1.0):
        raise ValueError(f"frame {frame} is empty or constant: nothing to segment")
    t_wall, t_blood = threshold_multiotsu(sm, classes=3)
    center = blood_pool_center(sm, t_blood, frame)
    H, W = image.shape
    angles = np.linspace(0, 2 * np.pi, N_ANGLES, endpoint=False)
    radii = np.arange(0, 0.5 * min(H, W), settings.ray_step_px)
    xs = center[0] + radii[None, :] * np.cos(angles)[:, None]
    ys = center[1] + radii[None, :] * np.sin(angles)[:, None]
    profiles = ndimage.map_coordinates(sm, [ys.ravel(), xs.ravel()], order=1, mode="nearest").reshape(xs.shape)
    below_blood = profiles < t_blood
    endo_idx = np.argmax(below_blood, axis=1)
    if np.any(~below_blood.any(axis=1)):
        raise ValueError(f"frame {frame}: the blood pool reaches the image edge; no ring found")
    after = np.arange(len(radii))[None, :] > endo_idx[:, None]
    below_wall = (profiles < t_wall) & after
    if np.any(~below_wall.any(axis=1)):
        raise ValueError(f"frame {frame}: no epicardial edge along some rays; the wall is not a closed ring")
    epi_idx = np.argmax(below_wall, axis=1)
    # Sub-sample the crossing: interpolate where the profile meets the threshold.
    def crossing(idx, threshold):
        i1 = np.clip(idx, 1, len(radii) - 1)
        p0, p1 = profiles[np.arange(len(idx)), i1 - 1], profiles[np.arange(len(idx)), i1]
        frac = np.clip((p0 - threshold) / np.where(p0 != p1, p0 - p1, 1.0), 0, 1)
        return radii[i1 - 1] + frac * settings.ray_step_px

    r_endo = smooth_circular(crossing(endo_idx, t_blood))
    r_epi = smooth_circular(crossing(epi_idx, t_wall))
    thickness_mm = np.median(r_epi - r_endo) * spacing_mm
    if np.any(r_epi - r_endo < 1.0) or thickness_mm < settings.min_thickness_mm:
        raise ValueError(
            f"frame {frame}: no myocardial ring around the blood pool (median wall thickness "
            f"{thickness_mm:.1f} mm, at least {settings.min_thickness_mm:g} mm expected)"
        )
    yy, xx = np.mgrid[:H, :W]
    r = np.hypot(xx - center[0], yy - center[1])
    a = np.mod(np.arctan2(yy - center[1], xx - center[0]), 2 * np.pi)
    at = lambda radii_: np.interp(a, np.append(angles, 2 * np.pi), np.append(radii_, radii_[0]))  # noqa: E731
    mask = (r >= at(r_endo)) & (r <= at(r_epi))
    return mask, r_endo, r_epi, center


def segment(magnitude: np.ndarray, settings: SegmentSettings = SegmentSettings(), *, spacing_mm: float = 1.0) -> Segmentation:
    """Segment every frame of a magnitude sequence (T, H, W)."""
    magnitude = np.asarray(magnitude)
    if magnitude.ndim != 3 or magnitude.shape[0] < 1:
        raise ValueError(f"magnitude must have shape (T, H, W), got {magnitude.shape}")
    angles = np.linspace(0, 2 * np.pi, N_ANGLES, endpoint=False)
    direction = np.column_stack([np.cos(angles), np.sin(angles)])
    masks, endo, epi, centers = [], [], [], []
    for t, image in enumerate(magnitude):
        mask, r_endo, r_epi, center = segment_frame(image, settings, t, spacing_mm)
        masks.append(mask)
        endo.append(center + r_endo[:, None] * direction)
        epi.append(center + r_epi[:, None] * direction)
        centers.append(center)
    return Segmentation(np.array(masks), np.array(endo), np.array(epi), np.array(centers))
