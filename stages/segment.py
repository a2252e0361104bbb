"""The ``segment`` stage: the left-ventricular wall in short-axis magnitude images.

Built for real cine images (a right ventricle beside the left, papillary muscles and
trabeculae in the pool, bright fat, coil shading), not only for phantoms:

1. The LV is located once per sequence (``locate_lv``): bright blobs at local maxima of the
   time-averaged image, each grown at a threshold of its own neighbourhood, are scored by
   roundness (axis ratio, solidity), a darker ring around them (the wall), motion at their
   edge (temporal std) and contraction over the cycle; the right ventricle is a crescent and
   fat does not contract. ``lv_center`` (the CLI's ``--lv-center``) overrides it.
2. Per frame the pool is grown from that centre at a local threshold (Otsu of a window about
   it), cut from neighbours by an opening, then re-grown at half-way between the pool's and
   the wall's intensities (the edge an observer draws); holes and the convex hull take in the
   papillary muscles and trabeculae, as expert endocardial contours do. Where the pools so grown
   have hardly anything above the dark floor around them over the cycle (``surround_contrast``),
   the threshold took a thick (hypertrophic) wall in with the pool, and the brighter class of
   that region is grown instead.
3. Along rays from the pool's centre the blood's level and the wall's are measured per ray and
   smoothed around the ring (coil shading). The endocardium is moved out from the pool's
   half-way edge to where the fall to the wall is complete (expert contours lie on the wall side
   of the blurred edge, trabeculae inside), less the share of the fall's width that a sharp edge
   would show after our own processing (measured on a sharp disc, ``sharp_edge_width``): on a
   sharp edge that is the edge itself, on a broad trabeculated one the end of the fall. Inward
   dents narrower than a papillary muscle are bridged. The epicardium is where the profile first
   leaves the wall's band: up towards the blood's level (right ventricle, fat), or down past
   half-way to the image's dark floor for a run (lung, air); a thin dark line is not yet outside,
   unless brighter tissue follows it (the chemical-shift line at a fat border is the border),
   searched between ``min_thickness_mm`` and ``max_thickness_mm``. The epicardium is the closed
   contour of least cost through those exits (``wall_thickness_search``, dynamic programming
   around the ring: ``ring_search``), which keeps the ring's thickness where no border shows
   (liver, the right ventricle's wall). The wall's level is first taken just outside the pool,
   then re-measured over the wall so found (trabeculae brighten the first guess, which lets the
   contours stop short), and both contours sought again. Both radii are smoothed around the ring
   (circular median, then a truncated Fourier series). Dark lines thinner than a few pixels (tags)
   are first filled by a grey closing; in the image where the edges are sought only when the
   sequence is tagged (``tag_peak``), since the closing would fill the chemical-shift line too.
4. Over the cycle (a cine is periodic) the endocardial radius and the wall thickness are running
   medians over three frames; frames where no ring is found, or whose epicardium met an edge along
   far fewer rays than the rest (``Segmentation.confidence``), take their neighbours' contours.
5. A stack (``segment_stack``) is located jointly: a slice whose LV candidate lies far from the
   other slices' centre is located again near it (``locate_lv_stack``).
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from scipy import ndimage
from scipy.special import ndtri
from skimage.feature import peak_local_max
from skimage.filters import threshold_otsu
from skimage.morphology import convex_hull_image, disk

from .ring_search import circular_path

N_ANGLES = 180
HARMONICS = 8
LEVEL_WINDOW = 31  # rays (62 degrees) over which the blood and wall levels are taken as constant


@dataclass(frozen=True)
class SegmentSettings:
    """smoothing_mm: Gaussian smoothing before thresholding; ray_step_px: radial sampling;
    line_removal_mm: radius of the grey closing that fills dark lines thinner than it (tags);
    min_thickness_mm, max_thickness_mm: range of wall thickness searched for the epicardium (a
    smoothed edge between the pool and the background is about 2 px wide and must not pass for
    a wall); window_mm: half-size of the window whose intensities set the pool threshold;
    opening_mm: radius of the opening that cuts the pool from touching bright neighbours;
    dark_fraction: the epicardium lies where the profile falls this fraction of the way from the
    wall's intensity down to the dark floor (towards lung or air; the floor is the 5th percentile of
    the samples along all rays: zero in air, the noise floor in a noisy image; 0.5 is the edge's
    half-way point); bright_fraction: or where it rises this fraction of the way
    from the wall's intensity to the blood's (right ventricle, fat: a thin fat layer blurred by
    the point spread and the smoothing peaks well below the blood's brightness);
    edge_smoothing_mm: the lighter smoothing of the image in which the epicardium is sought;
    endo_outer_fraction, endo_shift_mm, endo_wall_percentile: the endocardium is moved out from
    the pool's half-way edge to where the profile has come down to within endo_outer_fraction of
    the blood-wall contrast above the wall's endo_wall_percentile (the brighter part of a wall
    textured by tags or noise, so that it does not pass for pool), less the distance that blur of
    known origin (our smoothing and sampling, a pixel's partial volume) adds to that point, at most
    endo_shift_mm: expert contours lie on the wall side of the blurred edge with the trabeculae
    inside (endo_shift_mm 0 disables it); papillary_width_mm: inward dents of the endocardium
    narrower than this arc (a papillary muscle, about 1-1.5 cm across, with its margins) are
    bridged, as expert contours include the papillary muscles in the pool (0 disables it);
    dark_run_mm: the length of dark beyond the wall that means lung or air rather than a thin dark
    line; leak_roundness, leak_margin_mm: a pool less round than this fraction of the cycle's
    roundest is taken to leak and is bounded by that roundest pool dilated by leak_margin_mm (see
    ``pool_bounds``; leak_roundness 0 disables the test); tag_peak_ratio: a sequence whose first
    frame's spectrum peaks this many times above its median at a tag-like period (``tag_peak``)
    is taken as tagged, and only then is the image in which the edges are sought line-removed;
    max_failed_fraction: up to this fraction of the frames may fail to show a ring of their own
    and take their neighbours' contours, interpolated in time (``Segmentation.filled``);
    thick_wall_contrast, thick_wall_area_ratio: a pool whose surroundings stand above the dark
    floor by less than thick_wall_contrast of the pool (``surround_contrast``), and whose brighter
    class is smaller than it by at least thick_wall_area_ratio (medians over the cycle), is a pool
    and a thick wall together, and that brighter class is the pool. Measured: contrast 0.40-0.82
    on the real patient's slices, on their altered copies and on normal phantoms, 0.16-0.30 on
    phantoms with a 15-22 mm wall, 0.33 on the real slices with their contrast raised (intensity
    to the power 1.5); area ratio 1.1-2.2 on the real slices (either contrast), 3.4-10.8 on the
    thick walls.

    epicardium: "search" takes the closed contour of least cost through the rays' exits from the
    wall (``wall_thickness_search``), "threshold" each ray's exit smoothed around the ring
    (``wall_thickness``); thickness_prior_mm, thickness_spread: the search's pull towards the ring's
    median thickness (mm of border evidence that a deviation of thickness_spread times that median
    is worth; normal walls vary by about a third around the ring); stack_offset_mm: how far (mm)
    the LV centre of one slice of a stack may lie from the slices' median (``locate_lv_stack``; less
    than a pool's radius); unsure_fraction: a frame whose epicardium met an edge along less than
    this fraction of the cycle's median share of rays takes its neighbours' contours; level_passes:
    how often the wall's level is re-measured over the wall found and both contours sought again;
    wall_percentile: the percentile of the samples over the wall found that is taken as its level
    when re-measured (50, the median; lower, the compact wall rather than trabeculae against it).

    Locating the LV (``locate_lv``): candidates are the local maxima of the time-averaged image
    smoothed by candidate_smoothing_mm (a pool is 1-6 cm across), at least candidate_spacing_mm apart,
    brighter than candidate_brightness of the brightest (blood is among the brightest tissue in SSFP),
    at most max_candidates of them; a candidate's pool, grown from it, must cover min_pool_area_mm2 to
    max_pool_area_mm2 (an apical ES cavity of 1.4 cm across to a dilated basal ED one of 9 cm); the
    temporal standard deviation, smoothed by motion_smoothing_mm, is the motion at its edge; a pool
    whose area changes by typical_contraction over the cycle (a third, less in failing hearts) scores
    fully for contraction; the wall is sought in the wall_ring_mm around a pool (about a wall's
    thickness), and a pool's seed may lie up to seed_reach_mm (a papillary muscle's size) from its
    bright region. Per frame: a pool under min_frame_pool_mm2 (a 7 mm disc) is none; the blood's
    level is taken from blood_inner_fraction of the pool's radius out to its edge (the centre can be
    dark with inflow voids or a papillary tip), the wall's first level over the wall_band_mm beyond
    the edge (less than the thinnest wall), or, where the samples out to trabecular_reach_mm beyond the
    edge (a normal end-diastolic wall's thickness: a trabeculated layer and the compact wall behind it)
    split into a brighter class nearer the blood than the darker one, the darker class's mean
    (``compact_wall_level``); the wall must stand above the dark floor by
    min_wall_contrast of the blood's height; an epicardial exit must be found along
    min_ring_fraction of the rays, and with epicardium "threshold" a ray's exit counts when its
    thickness lies within plausible_thickness times the ring's median (normal walls vary by about a
    third around the ring).

    endo_shift_mm (12 mm, a papillary muscle's depth; 7 mm before), the epicardium's reading,
    papillary_width_mm, level_passes and wall_percentile were chosen
    leave-one-patient-out on the three shared Sunnybrook patients (``scripts/eval_real.py --lopo``,
    docs/real-data.md): among the candidates that keep every patient within 0.02 of the previous
    rules' median myocardium Dice and every phantom test case at a Dice of 0.91 or more, the best
    on average."""

    smoothing_mm: float = 1.5
    ray_step_px: float = 0.25
    line_removal_mm: float = 2.0
    min_thickness_mm: float = 3.0
    max_thickness_mm: float = 25.0
    window_mm: float = 60.0
    opening_mm: float = 1.5
    dark_fraction: float = 0.5
    bright_fraction: float = 0.3
    edge_smoothing_mm: float = 0.7
    endo_outer_fraction: float = 0.05
    endo_shift_mm: float = 12.0
    endo_wall_percentile: float = 75.0
    dark_run_mm: float = 3.0
    leak_roundness: float = 0.8
    leak_margin_mm: float = 3.0
    papillary_width_mm: float = 20.0
    tag_peak_ratio: float = 100.0
    max_failed_fraction: float = 0.25
    thick_wall_contrast: float = 0.35
    thick_wall_area_ratio: float = 3.0
    epicardium: str = "search"
    thickness_prior_mm: float = 1.0
    thickness_spread: float = 0.35
    stack_offset_mm: float = 20.0
    unsure_fraction: float = 0.6
    level_passes: int = 1
    wall_percentile: float = 50.0
    min_pool_area_mm2: float = 150.0
    max_pool_area_mm2: float = 6000.0
    min_frame_pool_mm2: float = 35.0
    candidate_smoothing_mm: float = 4.0
    candidate_spacing_mm: float = 8.0
    candidate_brightness: float = 0.2
    max_candidates: int = 40
    motion_smoothing_mm: float = 4.0
    typical_contraction: float = 0.3
    wall_ring_mm: float = 4.0
    seed_reach_mm: float = 8.0
    blood_inner_fraction: float = 0.3
    wall_band_mm: float = 3.0
    trabecular_reach_mm: float = 8.0
    min_wall_contrast: float = 0.1
    min_ring_fraction: float = 0.25
    plausible_thickness: tuple = (0.5, 1.6)

    def __post_init__(self):
        if self.smoothing_mm < 0 or self.ray_step_px <= 0 or self.line_removal_mm < 0 or self.opening_mm < 0:
            raise ValueError("smoothing_mm, line_removal_mm and opening_mm must be >= 0 and ray_step_px > 0")
        if not 0 < self.min_thickness_mm < self.max_thickness_mm:
            raise ValueError("wall thickness range must satisfy 0 < min_thickness_mm < max_thickness_mm")
        if not 0 < self.dark_fraction < 1:
            raise ValueError(f"dark_fraction must lie in (0, 1), got {self.dark_fraction}")
        if not 0 < self.endo_outer_fraction < 1:
            raise ValueError(f"endo_outer_fraction must lie in (0, 1), got {self.endo_outer_fraction}")
        if not 0 <= self.endo_wall_percentile <= 100:
            raise ValueError(f"endo_wall_percentile must lie in [0, 100], got {self.endo_wall_percentile}")
        if self.endo_shift_mm < 0 or self.dark_run_mm < 0:
            raise ValueError("endo_shift_mm and dark_run_mm must be >= 0")
        if not 0 <= self.thick_wall_contrast <= 1 or self.thick_wall_area_ratio < 1:
            raise ValueError("thick_wall_contrast must lie in [0, 1] and thick_wall_area_ratio be >= 1")
        if not 0 <= self.leak_roundness <= 1 or self.leak_margin_mm < 0:
            raise ValueError("leak_roundness must lie in [0, 1] and leak_margin_mm be >= 0")
        if self.papillary_width_mm < 0 or self.tag_peak_ratio < 0:
            raise ValueError("papillary_width_mm and tag_peak_ratio must be >= 0")
        if not 0 <= self.max_failed_fraction < 1:
            raise ValueError(f"max_failed_fraction must lie in [0, 1), got {self.max_failed_fraction}")
        if self.epicardium not in ("search", "threshold"):
            raise ValueError(f"epicardium must be 'search' or 'threshold', got {self.epicardium!r}")
        if self.thickness_prior_mm < 0 or self.thickness_spread <= 0 or self.stack_offset_mm <= 0:
            raise ValueError("thickness_prior_mm must be >= 0, thickness_spread and stack_offset_mm > 0")
        positive = ("min_pool_area_mm2", "min_frame_pool_mm2", "candidate_smoothing_mm", "candidate_spacing_mm",
                    "motion_smoothing_mm", "typical_contraction", "wall_ring_mm", "seed_reach_mm", "wall_band_mm",
                    "trabecular_reach_mm")
        if any(getattr(self, name) <= 0 for name in positive) or self.max_pool_area_mm2 <= self.min_pool_area_mm2:
            raise ValueError(f"{', '.join(positive)} must be > 0 and max_pool_area_mm2 > min_pool_area_mm2")
        fractions = ("candidate_brightness", "blood_inner_fraction", "min_wall_contrast", "min_ring_fraction")
        if not all(0 <= getattr(self, name) < 1 for name in fractions) or self.max_candidates < 1:
            raise ValueError(f"{', '.join(fractions)} must lie in [0, 1) and max_candidates be >= 1")
        if len(self.plausible_thickness) != 2 or not 0 < self.plausible_thickness[0] < 1 < self.plausible_thickness[1]:
            raise ValueError(f"plausible_thickness must be (low, high) with 0 < low < 1 < high, got {self.plausible_thickness}")
        if self.level_passes < 0 or not 0 <= self.wall_percentile <= 100:
            raise ValueError("level_passes must be >= 0 and wall_percentile lie in [0, 100]")
        if not 0 <= self.unsure_fraction <= 1:
            raise ValueError(f"unsure_fraction must lie in [0, 1], got {self.unsure_fraction}")


@dataclass(frozen=True)
class Segmentation:
    """myocardium (T, H, W) bool; endo, epi: (T, K, 2) contour polygons in pixels (x = col, y = row);
    centers (T, 2) blood-pool centres (x, y) in pixels; filled: {frame: why it was not found}
    for the frames whose contours were interpolated from their neighbours in time; thick_wall:
    whether the pool was read as the brighter class inside a thick wall (see ``surround_contrast``);
    confidence (T,): per frame, the fraction of rays along which the epicardium met an edge (0 for a
    frame that failed); frames far below the cycle's median are in ``filled``."""

    myocardium: np.ndarray
    endo: np.ndarray
    epi: np.ndarray
    centers: np.ndarray
    filled: dict = field(default_factory=dict)
    thick_wall: bool = False
    confidence: np.ndarray | None = None


def smooth_circular(radii: np.ndarray, window: int = 15, harmonics: int = HARMONICS) -> np.ndarray:
    """Circular median then low-pass Fourier smoothing of radii sampled at equal angles."""
    med = ndimage.median_filter(radii, size=window, mode="wrap")
    spectrum = np.fft.rfft(med)
    spectrum[harmonics + 1 :] = 0
    return np.fft.irfft(spectrum, n=len(radii))


def ray_level(profiles: np.ndarray, radii: np.ndarray, inner: np.ndarray, outer: np.ndarray,
              percentile: float = 50.0) -> np.ndarray:
    """Intensity level (N_ANGLES,) of each ray: a percentile of ``profiles`` (N_ANGLES, R), sampled at
    ``radii`` (R,) px, between ``inner`` and ``outer`` (N_ANGLES,) px; NaN where none lies between."""
    between = (radii[None] >= inner[:, None]) & (radii[None] <= outer[:, None])
    # np.nanpercentile's linear rule, vectorised over the rays (it loops over them in Python).
    ordered = np.sort(np.where(between, profiles, np.inf), axis=1)
    count = between.sum(axis=1)
    ordered[count == 0] = 0.0
    position = np.maximum(count - 1, 0) * percentile / 100.0
    low = np.floor(position).astype(int)
    high = np.minimum(low + 1, np.maximum(count - 1, 0))
    rows = np.arange(len(ordered))
    level = ordered[rows, low] + (position - low) * (ordered[rows, high] - ordered[rows, low])
    return np.where(count > 0, level, np.nan)


def two_class_levels(profiles: np.ndarray, radii: np.ndarray, inner: np.ndarray, outer: np.ndarray,
                     window: int = LEVEL_WINDOW) -> tuple[np.ndarray, np.ndarray]:
    """(darker, brighter) class means (N_ANGLES,) of the samples of ``profiles`` (N_ANGLES, R), sampled at
    ``radii`` (R,) px, between ``inner`` and ``outer`` (N_ANGLES,) px, over the ``window`` rays about each
    ray (around the ring): the split of the sorted samples with the largest between-class variance (Otsu's
    criterion, N. Otsu, IEEE Trans. SMC 9:62-66, 1979, doi:10.1109/TSMC.1979.4310076, taken exactly rather
    than on a histogram). NaN where a window holds fewer than two distinct samples."""
    n = len(profiles)
    between = (radii[None] >= inner[:, None]) & (radii[None] <= outer[:, None])
    columns = np.flatnonzero(between.any(axis=0))
    if len(columns) == 0:
        return np.full(n, np.nan), np.full(n, np.nan)
    span = slice(columns[0], columns[-1] + 1)
    values = np.where(between[:, span], profiles[:, span], np.nan)
    rows = (np.arange(n)[:, None] + np.arange(window)[None] - window // 2) % n
    # NaN sorts last: each window's count samples come first.
    ordered = np.sort(values[rows].reshape(n, -1), axis=1)
    count = np.count_nonzero(np.isfinite(ordered), axis=1)
    ordered = np.nan_to_num(ordered, nan=0.0)
    below = np.cumsum(ordered, axis=1)[:, :-1]  # sum of the s + 1 darkest samples, s = 0 .. M - 2
    size = np.arange(1, ordered.shape[1])[None]
    total = ordered.sum(axis=1)  # the NaNs are zeros now
    valid = size < count[:, None]
    mean_low = below / size
    mean_high = (total[:, None] - below) / np.maximum(count[:, None] - size, 1)
    # A split between equal samples is no split: the darker class ends where the next sample is brighter.
    distinct = ordered[:, 1:] > ordered[:, :-1]
    spread = np.where(valid & distinct, size * (count[:, None] - size) * (mean_high - mean_low) ** 2, -1.0)
    best = np.argmax(spread, axis=1)
    found = spread[np.arange(n), best] > 0
    pick = lambda means: np.where(found, means[np.arange(n), best], np.nan)  # noqa: E731
    return pick(mean_low), pick(mean_high)


def ring_level(level: np.ndarray) -> np.ndarray:
    """Per-ray levels (N_ANGLES,) smoothed around the ring, NaN rays filled from their neighbours:
    coil shading varies slowly in angle, while a papillary muscle or a trabecula spoils a ray or two."""
    known = np.flatnonzero(np.isfinite(level))
    if len(known) == 0:
        return level
    filled = np.interp(np.arange(len(level)), known, level[known], period=len(level))
    return smooth_circular(filled, window=LEVEL_WINDOW)


def compact_wall_level(band: np.ndarray, blood: np.ndarray, darker: np.ndarray, brighter: np.ndarray) -> np.ndarray:
    """The wall's level (N_ANGLES,) around the ring: the ``band`` level just outside the pool (N_ANGLES,,
    ring-smoothed), or the ``darker`` of the two classes beyond the pool's edge (``two_class_levels``,
    N_ANGLES,) where the ``brighter`` class is a trabeculated layer rather than muscle, smoothed around
    the ring (``ring_level``).

    A trabeculated (non-compacted) layer is blood and muscle within a voxel: its level is
    f * blood + (1 - f) * muscle for the blood's share f of the voxel. Where f > 1/2, that is where the
    brighter class lies above half-way between the blood (``blood``, N_ANGLES,) and the darker class,
    the layer is more blood than muscle, expert contours put it in the pool, and the wall beyond it is
    the darker class, the compact myocardium. A band just outside the pool read on such a layer is
    brighter than that wall, which lets both contours stop short: on a compact wall the two classes
    are its inner blur and its body, the brighter nearer the muscle, and the band level stands."""
    trabeculated = (brighter > 0.5 * (blood + darker)) & (darker < band)
    return ring_level(np.where(trabeculated, darker, band))


def run_starts(condition: np.ndarray, length: int) -> np.ndarray:
    """(N, R) bool: where ``condition`` (N, R) starts a run of at least ``length`` true samples along
    each row; a run that reaches the row's end counts as long enough."""
    padded = np.concatenate([condition, np.repeat(condition[:, -1:], length, axis=1)], axis=1).astype(int)
    counts = np.concatenate([np.zeros((len(condition), 1), dtype=int), np.cumsum(padded, axis=1)], axis=1)
    return (counts[:, length : length + condition.shape[1]] - counts[:, : condition.shape[1]]) == length


def _window(shape, center_rc, half: int):
    r0, c0 = center_rc
    return (slice(max(r0 - half, 0), min(r0 + half + 1, shape[0])), slice(max(c0 - half, 0), min(c0 + half + 1, shape[1])))


def _component_near(bright: np.ndarray, point_rc, max_distance_px: float) -> np.ndarray | None:
    """The connected component of ``bright`` at ``point_rc`` or nearest to it within reach."""
    labels, n = ndimage.label(bright)
    if n == 0:
        return None
    label = labels[point_rc]
    if label == 0:
        distance, (ri, ci) = ndimage.distance_transform_edt(labels == 0, return_indices=True)
        if distance[point_rc] > max_distance_px:
            return None
        label = labels[ri[point_rc], ci[point_rc]]
    return labels == label


def grow_pool(image: np.ndarray, center_rc, settings: SegmentSettings, spacing_mm: float, *, refine: bool = True,
              hull: bool = True, within: np.ndarray | None = None, inner: bool = False):
    """Blood-pool mask (H, W) bool grown from ``center_rc`` (row, col) px, or None (see module docstring).

    ``hull`` False keeps the pool's own shape (for judging whether it is round); ``within`` (H, W)
    bool, where given, bounds the pool before its holes are filled and its hull taken (a leak cut off);
    ``inner`` takes the brighter part of what the window's threshold finds (a thick wall in a dark
    surrounding can be brighter than that threshold: see ``surround_contrast``)."""
    half = max(8, int(round(settings.window_mm / spacing_mm)))
    window = _window(image.shape, center_rc, half)
    patch = image[window]
    if np.ptp(patch) <= 0:
        return None
    local = (center_rc[0] - window[0].start, center_rc[1] - window[1].start)
    radius = int(round(settings.opening_mm / spacing_mm))
    footprint = disk(radius) if radius > 0 else None

    def grow(threshold):
        bright = patch > threshold
        opened = ndimage.binary_opening(bright, structure=footprint) if footprint is not None else bright
        core = _component_near(opened, local, settings.seed_reach_mm / spacing_mm)
        if core is None or footprint is None:
            return core
        # Give back the edge the opening took, but not the bridges it cut.
        return bright & ndimage.binary_dilation(core, structure=footprint)

    pool = grow(threshold_otsu(patch))
    if pool is not None and inner:
        # The region above the window's threshold is a pool inside a thick wall: its own
        # brighter class is the pool.
        pool = grow(threshold_otsu(patch[pool]))
    if pool is None:
        return None
    if refine:
        wall_ring = (ndimage.binary_dilation(pool, iterations=max(1, int(round(settings.wall_ring_mm / spacing_mm))))
                     & ~ndimage.binary_dilation(pool))
        if wall_ring.any():
            halfway = 0.5 * (np.median(patch[pool]) + np.median(patch[wall_ring]))
            pool = grow(halfway) if grow(halfway) is not None else pool
    if within is not None:
        pool = pool & within[window]
    pool = ndimage.binary_fill_holes(pool)
    if hull:
        pool = convex_hull_image(pool)
    out = np.zeros(image.shape, dtype=bool)
    out[window] = pool
    return out


def _prepare(image: np.ndarray, settings: SegmentSettings, spacing_mm: float, smoothing_mm: float | None = None,
             line_removal_mm: float | None = None):
    image = np.asarray(image, dtype=np.float64)
    radius = int(round((settings.line_removal_mm if line_removal_mm is None else line_removal_mm) / spacing_mm))
    if radius > 0:
        # Grey closing fills dark lines thinner than the disk (tag lines) and keeps the
        # edges of regions wider than it (pool, wall).
        image = ndimage.grey_closing(image, footprint=disk(radius).astype(bool))
    sigma = settings.smoothing_mm if smoothing_mm is None else smoothing_mm
    return ndimage.gaussian_filter(image, sigma / spacing_mm)


def tag_peak(image: np.ndarray, spacing_mm: float, periods_mm=(3.0, 12.0)) -> float:
    """How strongly an image (H, W) is periodic at a tag-like spacing: the largest power in its
    spectrum at periods between ``periods_mm``, over the median power at the same spatial
    frequency (all directions). A SPAMM grid gives a sharp peak of hundreds or thousands;
    anatomy, noise and coil shading a smooth spectrum, a few tens at most."""
    image = np.asarray(image, dtype=np.float64)
    image = (image - image.mean()) * np.outer(np.hanning(image.shape[0]), np.hanning(image.shape[1]))
    power = np.abs(np.fft.fft2(image)) ** 2
    fy, fx = np.fft.fftfreq(image.shape[0], spacing_mm), np.fft.fftfreq(image.shape[1], spacing_mm)
    frequency = np.hypot(fy[:, None], fx[None, :])
    edges = np.linspace(1 / periods_mm[1], 1 / periods_mm[0], 21)
    shells = np.digitize(frequency, edges)
    ratio = 0.0
    for shell in range(1, len(edges)):
        values = power[shells == shell]
        if values.size:
            ratio = max(ratio, float(values.max() / max(np.median(values), 1e-300)))
    return ratio


def roundness(mask: np.ndarray) -> float:
    """Axis ratio times solidity of a mask (H, W) bool: 1 for a disc, less for a crescent (the right
    ventricle) or a pool leaking into a neighbour. The axis ratio rather than a perimeter-based
    circularity, since trabeculae make the edge ragged."""
    rows, cols = np.nonzero(mask)
    # The axis ratio from the pixels' second moments, as regionprops' axis lengths have it (4 sqrt of
    # the inertia tensor's eigenvalues), computed directly: it is called for every candidate and frame.
    low, high = np.linalg.eigvalsh(np.cov(np.vstack([rows, cols]).astype(np.float64), bias=True)) if len(rows) > 1 else (0.0, 0.0)
    if high <= 0:
        return 0.0
    crop = mask[rows.min():rows.max() + 1, cols.min():cols.max() + 1]
    return float(np.sqrt(max(low, 0.0) / high) * len(rows) / convex_hull_image(crop).sum())


def locate_lv(frames: np.ndarray, settings: SegmentSettings = SegmentSettings(), *, spacing_mm: float = 1.0,
              near=None) -> tuple[int, int]:
    """(row, col) px of the left-ventricular pool in a smoothed sequence (T, H, W): see module docstring.

    ``near`` (row, col) px, where given, admits only candidates within ``stack_offset_mm`` of it
    (the centre the other slices of the stack agree on, ``locate_lv_stack``)."""
    mean = frames.mean(axis=0)
    motion = ndimage.gaussian_filter(frames.std(axis=0), settings.motion_smoothing_mm / spacing_mm)
    peaks = peak_local_max(ndimage.gaussian_filter(mean, settings.candidate_smoothing_mm / spacing_mm),
                           min_distance=max(1, int(settings.candidate_spacing_mm / spacing_mm)),
                           threshold_rel=settings.candidate_brightness, num_peaks=settings.max_candidates)
    if near is not None:
        peaks = peaks[np.hypot(*(peaks - np.asarray(near)[None]).T) * spacing_mm <= settings.stack_offset_mm]
    area_mm2 = (settings.min_pool_area_mm2, settings.max_pool_area_mm2)
    best, best_score = None, 0.0
    for peak in map(tuple, peaks):
        pool = grow_pool(frames[0], peak, settings, spacing_mm, refine=False, hull=False)
        if pool is None or not area_mm2[0] < pool.sum() * spacing_mm**2 < area_mm2[1]:
            continue
        ring = ndimage.binary_dilation(pool, iterations=max(1, int(round(settings.wall_ring_mm / spacing_mm)))) & ~pool
        window = _window(frames[0].shape, peak, max(8, int(round(settings.window_mm / spacing_mm))))
        darker = np.mean(frames[0][ring] < threshold_otsu(frames[0][window])) if ring.any() else 0.0
        edge = ndimage.binary_dilation(pool, iterations=2) & ~ndimage.binary_erosion(pool, iterations=2)
        moving = motion[edge].mean() / max(motion.max(), 1e-12) if len(frames) > 1 else 1.0
        # Roundness and the contraction's factor are at most 1: a candidate whose contrast and edge motion
        # alone cannot beat the best so far is not grown in every frame (the same choice, a fraction of the work).
        if darker * np.sqrt(moving) <= best_score:
            continue
        areas, shapes = [], []
        for frame in frames:
            grown = grow_pool(frame, peak, settings, spacing_mm, refine=False, hull=False)
            areas.append(0 if grown is None else grown.sum())
            shapes.append(0.0 if grown is None else roundness(grown))
        # A single frame cannot show contraction; then roundness and contrast decide alone. A frame
        # where nothing grew is no contraction, but counts against the candidate.
        grew = [area for area in areas if area > 0]
        contraction = (1 - min(grew) / max(grew)) * len(grew) / len(areas) if len(frames) > 1 else settings.typical_contraction
        # The upper quartile over the cycle: the pool may leak into a bright neighbour in several
        # frames (a thin wall bridged at a coarse resolution), but it is round where it does not.
        score = np.percentile(shapes, 75) * darker * min(contraction / settings.typical_contraction, 1.0) * np.sqrt(moving)
        if score > best_score:
            best, best_score = peak, score
    if best is None:
        raise ValueError("no left-ventricular blood pool found (a bright, round, contracting region); "
                         "is this a short-axis cine? give its centre with --lv-center ROW,COL")
    return int(best[0]), int(best[1])


def locate_lv_stack(stack: list, settings: SegmentSettings = SegmentSettings(), *, spacing_mm: float = 1.0) -> list:
    """(row, col) px of the LV pool in each slice of a short-axis stack: a list of smoothed sequences
    (T, H, W) on one in-plane grid (one series). Short-axis slices are planned across the LV's long
    axis, so its centre moves little from slice to slice; a slice whose own best candidate lies more
    than ``stack_offset_mm`` from the median of the slices' centres took another bright, round,
    moving structure and is located again among the candidates near that median, or, if none of
    them passes, seeded at that median. Raises ``ValueError`` when no slice shows a pool."""
    own = []
    for frames in stack:
        try:
            own.append(locate_lv(frames, settings, spacing_mm=spacing_mm))
        except ValueError:
            own.append(None)
    found = np.array([c for c in own if c is not None], dtype=float)
    if len(found) == 0:
        raise ValueError("no left-ventricular blood pool found in any slice of the stack; give its centre with "
                         "--lv-center ROW,COL")
    consensus = np.median(found, axis=0)
    centres = []
    for index, (frames, centre) in enumerate(zip(stack, own)):
        if centre is not None and np.hypot(*(np.asarray(centre) - consensus)) * spacing_mm <= settings.stack_offset_mm:
            centres.append(centre)
            continue
        try:
            centres.append(locate_lv(frames, settings, spacing_mm=spacing_mm, near=consensus))
        except ValueError:
            # No candidate near it passes as a pool of its own (a frame where it did not contract,
            # a dim apical slice): the pool is grown from the stack's centre itself.
            centres.append((int(round(consensus[0])), int(round(consensus[1]))))
    return centres


def fall_width(profiles: np.ndarray, radii: np.ndarray, r_pool: np.ndarray, blood: np.ndarray, wall: np.ndarray,
               spacing_mm: float) -> float:
    """Median over the rays of the distance (px) over which the profile (N_ANGLES, R) falls from
    a quarter to three quarters of the way from ``blood`` to ``wall`` (N_ANGLES,) about the pool's
    edge ``r_pool`` (N_ANGLES,): 1.349 sigma for a Gaussian-blurred step; NaN if no ray has both."""
    quarter, three_quarters = blood - 0.25 * (blood - wall), blood - 0.75 * (blood - wall)
    start = radii[None] >= (r_pool - 3.0 / spacing_mm)[:, None]
    deep = start & (profiles <= three_quarters[:, None])
    i75 = np.argmax(deep, axis=1)
    index = np.arange(profiles.shape[1])[None]
    shallow = start & (index < i75[:, None]) & (profiles >= quarter[:, None])
    has = deep.any(axis=1) & shallow.any(axis=1)
    if not has.any():
        return float("nan")
    i25 = profiles.shape[1] - 1 - np.argmax(shallow[:, ::-1], axis=1)
    rows = np.flatnonzero(has)
    return float(np.median(crossing_radius(profiles[rows], radii, i75[rows], three_quarters[rows])
                           - crossing_radius(profiles[rows], radii, i25[rows] + 1, quarter[rows])))


def crossing_radius(profiles: np.ndarray, radii: np.ndarray, index: np.ndarray, level: np.ndarray) -> np.ndarray:
    """Radius (n,) px at which each profile (n, R) crosses ``level`` (n,) between samples
    ``index - 1`` and ``index`` (n,), interpolated linearly (finer than the ray step)."""
    index = np.clip(index, 1, profiles.shape[1] - 1)
    rows = np.arange(len(index))
    before, after = profiles[rows, index - 1], profiles[rows, index]
    step = np.where(before != after, (before - level) / np.where(before != after, before - after, 1.0), 0.5)
    return radii[index - 1] + np.clip(step, 0.0, 1.0) * (radii[index] - radii[index - 1])


def sharp_edge_width(shape, center_xy, r_pool: np.ndarray, radii: np.ndarray, settings: SegmentSettings,
                     spacing_mm: float) -> float:
    """The ``fall_width`` (px) that a sharp-edged disc of the pool's median radius, at the same
    centre and partial-volumed on the same pixel grid, shows after our edge smoothing and ray
    sampling: the width of blur we add ourselves, measured the same way as the image's."""
    radius = float(np.median(r_pool))
    sigma = settings.edge_smoothing_mm / spacing_mm
    # Only a window about the disc is drawn (zero beyond it, as far as the smoothing reaches).
    half = int(np.ceil(radius + 4 * sigma + 3))
    origin = np.floor(np.asarray(center_xy)).astype(int) - half
    size, sub = 2 * half + 1, 4
    yy, xx = np.mgrid[:size * sub, :size * sub]
    x = origin[0] + (xx + 0.5) / sub - 0.5 - center_xy[0]
    y = origin[1] + (yy + 0.5) / sub - 0.5 - center_xy[1]
    disc = (np.hypot(x, y) <= radius).reshape(size, sub, size, sub).mean(axis=(1, 3))
    disc = ndimage.gaussian_filter(disc, sigma, mode="constant")
    angles = np.linspace(0, 2 * np.pi, len(r_pool), endpoint=False)
    xs = center_xy[0] - origin[0] + radii[None, :] * np.cos(angles)[:, None]
    ys = center_xy[1] - origin[1] + radii[None, :] * np.sin(angles)[:, None]
    profiles = ndimage.map_coordinates(disc, [ys.ravel(), xs.ravel()], order=1, mode="constant").reshape(xs.shape)
    ones = np.ones(len(r_pool))
    return fall_width(profiles, radii, np.full(len(r_pool), radius), ones, 0 * ones, spacing_mm)


def known_blur_share(profiles, radii, r_pool, blood, wall, known_width: float, spacing_mm: float) -> float:
    """sigma_total - sigma_structure (px): how much of the edge's measured Gaussian width comes from
    blur we know of (``known_width``: our smoothing, a pixel's partial volume, the ray sampling;
    see ``sharp_edge_width``), the rest being the wall's own structure (trabeculae, the scanner's
    point spread), which expert contours leave in the pool."""
    scale = 2 * ndtri(0.75)
    total = fall_width(profiles, radii, r_pool, blood, wall, spacing_mm) / scale
    known = known_width / scale
    if not np.isfinite(total):
        return known
    structure = np.sqrt(max(total**2 - known**2, 0.0))
    return max(total - structure, 0.0)


def endocardial_radii(profiles: np.ndarray, radii: np.ndarray, r_pool: np.ndarray, blood: np.ndarray,
                      wall: np.ndarray, settings: SegmentSettings, spacing_mm: float, known_width: float) -> np.ndarray:
    """Endocardial radii (N_ANGLES,) px: the pool's half-way edge ``r_pool`` (N_ANGLES,) moved out
    along ``profiles`` (N_ANGLES, R) to where the fall from ``blood`` to ``wall`` (N_ANGLES,) is
    complete but for ``endo_outer_fraction`` of it (an observer's contour lies on the wall side of
    the blurred edge, trabeculae inside), less the share of the edge's width that is blur of known
    origin (``known_width``, px: see ``sharp_edge_width``), at most ``endo_shift_mm``; then dents
    narrower than ``papillary_width_mm`` are bridged."""
    if settings.endo_shift_mm <= 0:
        return r_pool
    reach = (radii[None] >= r_pool[:, None]) & (radii[None] <= r_pool[:, None] + settings.endo_shift_mm / spacing_mm)
    low = reach & (profiles <= (wall + settings.endo_outer_fraction * (blood - wall))[:, None])
    # The blur we add ourselves (smoothing, sampling) and a pixel's partial volume put that
    # point of a sharp step z sigma_known beyond the step; a wider fall (trabeculae, the
    # scanner's point spread) is the wall's structure and expert contours put it in the pool.
    # So take back sigma_total - sigma_structure: on a sharp edge all of it (the geometric edge),
    # on a broad one little (where the fall ends).
    z = ndtri(1 - settings.endo_outer_fraction)
    blur = z * known_blur_share(profiles, radii, r_pool, blood, wall, known_width, spacing_mm)
    crossing = np.where(low.any(axis=1), radii[np.argmax(low, axis=1)] - blur, r_pool)
    radius = np.maximum(crossing, r_pool)
    if settings.papillary_width_mm > 0:
        # Papillary muscles and trabeculae attached to the wall only dent the contour inward;
        # a closing in angle bridges dents narrower than a papillary muscle (its width as an
        # angle at this radius), after a median that keeps single-ray spikes from being spread.
        rays = settings.papillary_width_mm / spacing_mm / max(np.median(radius), 1.0) / (2 * np.pi / len(radius))
        radius = ndimage.grey_closing(ndimage.median_filter(radius, size=15, mode="wrap"), size=max(1, int(round(rays))),
                                      mode="wrap")
    return smooth_circular(radius)


def epicardial_exits(profiles: np.ndarray, radii: np.ndarray, r_endo: np.ndarray, blood: np.ndarray,
                     wall: np.ndarray, floor: float, settings: SegmentSettings, spacing_mm: float,
                     frame: int) -> tuple[np.ndarray, np.ndarray]:
    """(thickness (N_ANGLES,) px, found (N_ANGLES,) bool): along each ray, from the endocardium
    ``r_endo`` (N_ANGLES,) to where the profile (N_ANGLES, R) leaves the wall's level ``wall``
    (N_ANGLES,): up towards the ``blood`` level (right ventricle, fat) or down towards the dark
    ``floor`` for a run (lung, air); see the module docstring. Raises ``ValueError`` when too few
    rays leave the wall for a ring."""
    band = (radii[None] > r_endo[:, None] + settings.min_thickness_mm / spacing_mm) & (
        radii[None] < r_endo[:, None] + settings.max_thickness_mm / spacing_mm)
    brighter = profiles > (wall + settings.bright_fraction * (blood - wall))[:, None]
    dark = profiles < (floor + settings.dark_fraction * (wall - floor))[:, None]
    # Lung or air stays dark for a run; a dark line thinner than that inside the wall (noise,
    # texture) is not yet outside. But one before a brighter layer is the border itself: the
    # dark line of chemical shift between the wall and fat, where observers draw the epicardium.
    run = max(1, int(np.ceil(settings.dark_run_mm / spacing_mm / settings.ray_step_px)))
    leaves = band & (brighter | run_starts(dark, run))
    found = leaves.any(axis=1)
    first = np.argmax(leaves, axis=1)
    line = band & dark & (np.arange(profiles.shape[1])[None] <= first[:, None])
    at_fat = found & brighter[np.arange(len(first)), first] & line.any(axis=1)
    leaves = np.where(at_fat[:, None], line, leaves)
    if found.mean() < settings.min_ring_fraction:
        raise ValueError(
            f"frame {frame}: no myocardial ring around the blood pool (an epicardial edge along only "
            f"{100 * found.mean():.0f} % of the rays within {settings.max_thickness_mm:g} mm)")
    thickness = radii[np.argmax(leaves, axis=1)] - r_endo
    typical = np.median(thickness[found])
    if typical * spacing_mm < settings.min_thickness_mm:
        raise ValueError(f"frame {frame}: no myocardial ring around the blood pool (median wall thickness "
                         f"{typical * spacing_mm:.1f} mm, at least {settings.min_thickness_mm:g} mm expected)")
    return thickness, found


def wall_thickness(profiles: np.ndarray, radii: np.ndarray, r_endo: np.ndarray, blood: np.ndarray,
                   wall: np.ndarray, floor: float, settings: SegmentSettings, spacing_mm: float,
                   frame: int) -> tuple[np.ndarray, float]:
    """(wall thickness (N_ANGLES,) px, the fraction of rays with an exit): each ray's
    ``epicardial_exits``; the rays without one or with one far from the ring's median take the
    median, then a circular median and a truncated Fourier series smooth them."""
    thickness, found = epicardial_exits(profiles, radii, r_endo, blood, wall, floor, settings, spacing_mm, frame)
    typical = np.median(thickness[found])
    low, high = settings.plausible_thickness
    plausible = found & (thickness > low * typical) & (thickness < high * typical)
    return smooth_circular(np.where(plausible, thickness, typical), window=21), float(found.mean())


def wall_thickness_search(profiles: np.ndarray, radii: np.ndarray, r_endo: np.ndarray, blood: np.ndarray,
                          wall: np.ndarray, floor: float, settings: SegmentSettings, spacing_mm: float,
                          frame: int) -> tuple[np.ndarray, float]:
    """(wall thickness (N_ANGLES,) px, the fraction of rays with an exit): the closed epicardium of
    least cost (``ring_search.circular_path``) through the rays' ``epicardial_exits``. A ray's cost
    for a thickness is its distance from that ray's exit in mm, truncated at ``dark_run_mm`` (an exit
    further off is another border: the far side of fat, a vessel), and nothing for a ray without an
    exit; plus ``thickness_prior_mm`` times the squared deviation from the ring's median thickness in
    units of ``thickness_spread`` of it, so that where nothing borders the wall with contrast (liver,
    the right ventricle's wall) the ring keeps its thickness. Between neighbouring rays the thickness
    changes by at most the arc between them (the epicardium meets a ray at 45 degrees or more). The
    exits within reach of that contour keep their own radius, the other rays take the contour's."""
    exits, found = epicardial_exits(profiles, radii, r_endo, blood, wall, floor, settings, spacing_mm, frame)
    step = settings.ray_step_px
    reach = np.arange(settings.min_thickness_mm / spacing_mm, settings.max_thickness_mm / spacing_mm, step)
    typical = float(np.median(exits[found]))
    distance_mm = np.minimum(np.abs(reach[None] - exits[:, None]) * spacing_mm, settings.dark_run_mm)
    cost = np.where(found[:, None], distance_mm, 0.0)
    cost += settings.thickness_prior_mm * ((reach - typical) / (settings.thickness_spread * typical))[None] ** 2
    arc = 2 * np.pi / len(r_endo) * max(float(np.median(r_endo)) + typical, 1.0)
    path = reach[circular_path(cost, max_step=max(1, int(np.ceil(arc / step))))]
    # The programme chooses which exits belong to the ring; those keep their own position.
    kept = found & (np.abs(exits - path) * spacing_mm < settings.dark_run_mm)
    return smooth_circular(np.where(kept, exits, path)), float(found.mean())


def segment_frame(image: np.ndarray, center_rc, settings: SegmentSettings, frame: int, spacing_mm: float = 1.0,
                  profile_image: np.ndarray | None = None, within: np.ndarray | None = None, inner: bool = False):
    """(mask (H, W) bool, endo radii (N_ANGLES,), epi radii (N_ANGLES,), center (x, y)) in pixels,
    for a prepared (smoothed) frame and the LV centre (row, col).

    ``profile_image``, a less smoothed version of the frame, is where the epicardial edge is
    sought, so that thin bright layers (fat) keep their contrast; ``within`` (H, W) bool bounds the
    pool (see ``pool_bounds``); ``inner``: see ``grow_pool``."""
    if not np.isfinite(image).all() or np.ptp(image) <= 1e-12 * max(abs(image.max()), 1.0):
        raise ValueError(f"frame {frame} is empty or constant: nothing to segment")
    pool = grow_pool(image, center_rc, settings, spacing_mm, within=within, inner=inner)
    if pool is None or pool.sum() * spacing_mm**2 < settings.min_frame_pool_mm2:
        raise ValueError(f"frame {frame}: no blood pool near the LV centre (row, col) = {tuple(center_rc)}; "
                         "give it with --lv-center ROW,COL")
    H, W = image.shape
    cy, cx = ndimage.center_of_mass(pool)
    angles = np.linspace(0, 2 * np.pi, N_ANGLES, endpoint=False)
    radii = np.arange(0, 0.5 * min(H, W), settings.ray_step_px)
    xs = cx + radii[None, :] * np.cos(angles)[:, None]
    ys = cy + radii[None, :] * np.sin(angles)[:, None]
    inside = ndimage.map_coordinates(pool.astype(float), [ys, xs], order=1, mode="constant") > 0.5
    if np.any(inside[:, -1]):
        raise ValueError(f"frame {frame}: the blood pool reaches the image edge; no ring found")
    r_pool = smooth_circular(radii[np.argmax(~inside, axis=1)])
    source = image if profile_image is None else profile_image
    profiles = ndimage.map_coordinates(source, [ys.ravel(), xs.ravel()], order=1, mode="nearest").reshape(xs.shape)
    blood = ring_level(ray_level(profiles, radii, settings.blood_inner_fraction * r_pool, r_pool - 1.0))
    wall = ring_level(ray_level(profiles, radii, r_pool + 1.0, r_pool + 1.0 + settings.wall_band_mm / spacing_mm))
    darker, brighter = two_class_levels(profiles, radii, r_pool + 1.0, r_pool + settings.trabecular_reach_mm / spacing_mm)
    # The dark floor (lung, air, or a noise floor well above zero) is the image's, not a ray's.
    floor = float(np.percentile(profiles, 5))
    if not np.median(wall) < np.median(blood):
        raise ValueError(f"frame {frame}: no darker wall around the blood pool")
    if not np.median(wall) - floor > settings.min_wall_contrast * (np.median(blood) - floor):
        raise ValueError(f"frame {frame}: nothing but background around the blood pool (no wall above the dark floor)")

    known_width = sharp_edge_width(image.shape, (cx, cy), r_pool, radii, settings, spacing_mm)

    def contours(wall, wall_top):
        r_endo = endocardial_radii(profiles, radii, r_pool, blood, wall_top, settings, spacing_mm, known_width)
        search = wall_thickness_search if settings.epicardium == "search" else wall_thickness
        thickness, support = search(profiles, radii, r_endo, blood, wall, floor, settings, spacing_mm, frame)
        return r_endo, r_endo + thickness, support

    # The wall's level just outside the pool (or beyond a trabeculated layer, the compact wall's) is a
    # first guess (trabeculae brighten it, and the contours stop short); re-measured over the wall so
    # found, both contours are sought again.
    wall = compact_wall_level(wall, blood, darker, brighter)
    r_endo, r_epi, support = contours(wall, wall)
    for _ in range(settings.level_passes):
        inner, outer = r_endo + 1.0, np.maximum(r_epi - 1.0, r_endo + 1.0)
        r_endo, r_epi, support = contours(ring_level(ray_level(profiles, radii, inner, outer, settings.wall_percentile)),
                                          ring_level(ray_level(profiles, radii, inner, outer, settings.endo_wall_percentile)))
    return r_endo, r_epi, np.array([cx, cy]), support


def ring_mask(shape, center_xy, r_endo: np.ndarray, r_epi: np.ndarray) -> np.ndarray:
    """(H, W) bool: the pixels between the endo- and epicardial radii (N_ANGLES,) px about ``center_xy``."""
    angles = np.linspace(0, 2 * np.pi, len(r_endo), endpoint=False)
    yy, xx = np.mgrid[:shape[0], :shape[1]]
    r = np.hypot(xx - center_xy[0], yy - center_xy[1])
    a = np.mod(np.arctan2(yy - center_xy[1], xx - center_xy[0]), 2 * np.pi)
    at = lambda radii_: np.interp(a, np.append(angles, 2 * np.pi), np.append(radii_, radii_[0]))  # noqa: E731
    return (r >= at(r_endo)) & (r <= at(r_epi))


def fill_failed_frames(found: list, failures: dict) -> list:
    """``found`` (T,) with (r_endo, r_epi, center) per frame or None where ``failures`` (frame: message)
    says it failed: each failed frame's radii and centre interpolated linearly in time between the
    nearest frames found before and after it, around the cycle (a cine is periodic)."""
    known = [t for t, item in enumerate(found) if item is not None]
    T = len(found)
    out = list(found)
    for t in failures:
        before = max((k for k in known if k < t), default=known[-1])
        after = min((k for k in known if k > t), default=known[0])
        span = (after - before) % T or T
        w = ((t - before) % T) / span
        out[t] = tuple((1 - w) * a + w * b for a, b in zip(found[before], found[after]))
    return out


def surround_contrast(frames: np.ndarray, pools: list, spacing_mm: float) -> float:
    """How far the 1 to 4 mm around the pools (T,) of masks (H, W) bool or None stand above the dark
    floor (the 5th percentile of each frame (T, H, W)), as a fraction of the pool's own height above
    it; the median over the cycle. A myocardial wall is well above the floor (0.4 to 0.8); where the
    threshold took a thick wall in with the pool, only background or its edge lies around it."""
    near_px, far_px = max(1, int(round(1.0 / spacing_mm))), max(2, int(round(4.0 / spacing_mm)))
    values = []
    for frame, pool in zip(frames, pools):
        if pool is None or not pool.any():
            continue
        ring = ndimage.binary_dilation(pool, iterations=far_px) & ~ndimage.binary_dilation(pool, iterations=near_px)
        floor = np.percentile(frame, 5)
        values.append((np.median(frame[ring]) - floor) / max(np.median(frame[pool]) - floor, 1e-12))
    return float(np.median(values)) if values else 1.0


def cycle_pools(frames: np.ndarray, center_rc, settings: SegmentSettings, spacing_mm: float) -> tuple[list, bool]:
    """(pools (T,) masks (H, W) bool or None, grown without their hull, in every frame of a prepared
    sequence (T, H, W); whether they were read as cavities inside a thick wall): see the settings
    ``thick_wall_contrast`` and ``thick_wall_area_ratio``."""
    grow = lambda inner: [grow_pool(frame, center_rc, settings, spacing_mm, hull=False, inner=inner)  # noqa: E731
                          for frame in frames]
    pools = grow(False)
    # Judged over the cycle, not per frame, so that noise cannot flip single frames between readings.
    # A dark wall beside a bright pool (high contrast) also has little above the floor around it,
    # but its pool's brighter class is most of the pool, not a small cavity inside a wall.
    if surround_contrast(frames, pools, spacing_mm) >= settings.thick_wall_contrast:
        return pools, False
    inner = grow(True)
    ratios = [a.sum() / b.sum() for a, b in zip(pools, inner) if a is not None and b is not None and b.any()]
    if ratios and np.median(ratios) >= settings.thick_wall_area_ratio:
        return inner, True
    return pools, False


def pool_bounds(pools: list, settings: SegmentSettings, spacing_mm: float) -> list:
    """Per frame, None or a mask (H, W) bool that the pool must lie in, from the pools (T,) grown
    without their hull (masks (H, W) bool or None).

    A pool that leaks into a neighbour (the outflow tract or the atrium at the base, the right
    ventricle through a thin septum) in some frames is far less round there than the same
    ventricle's roundest pool over the cycle, which did not leak (as in ``locate_lv``). Those
    frames' pools are bounded by the roundest one's hull, dilated by ``leak_margin_mm`` (the
    heart's in-plane shift between phases)."""
    shapes = np.array([0.0 if pool is None or not pool.any() else roundness(pool) for pool in pools])
    if shapes.max() <= 0:
        return [None] * len(pools)
    reference = convex_hull_image(pools[int(np.argmax(shapes))])
    bound = ndimage.binary_dilation(reference, disk(max(1, int(round(settings.leak_margin_mm / spacing_mm)))))
    return [bound if shape < settings.leak_roundness * shapes.max() else None for shape in shapes]


def cycle_smoothed(r_endo: np.ndarray, r_epi: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Endocardial radii and wall thickness (T, N_ANGLES) px, each a running median over three
    consecutive frames around the cycle (a cine is periodic): at 20 or more frames per beat the
    wall moves a few tenths of a millimetre between frames, so a contour that jumps by more in one
    frame alone is the segmenter's error, not motion. Fewer than five frames are left alone."""
    if len(r_endo) < 5:
        return r_endo, r_epi
    thickness = ndimage.median_filter(r_epi - r_endo, size=(3, 1), mode="wrap")
    r_endo = ndimage.median_filter(r_endo, size=(3, 1), mode="wrap")
    return r_endo, r_endo + thickness


def segment(magnitude: np.ndarray, settings: SegmentSettings = SegmentSettings(), *, spacing_mm: float = 1.0,
            lv_center=None) -> Segmentation:
    """Segment every frame of a magnitude sequence (T, H, W).

    ``lv_center`` (row, col) in pixels skips the automatic LV location.
    """
    magnitude, frames = _checked_and_prepared(magnitude, settings, spacing_mm)
    if lv_center is None:
        center = locate_lv(frames, settings, spacing_mm=spacing_mm)
    else:
        center = (int(round(lv_center[0])), int(round(lv_center[1])))
        if not (0 <= center[0] < magnitude.shape[1] and 0 <= center[1] < magnitude.shape[2]):
            raise ValueError(f"--lv-center {center} lies outside the {magnitude.shape[1]} x {magnitude.shape[2]} image")
    return _segment_located(magnitude, frames, center, settings, spacing_mm)


def _checked_and_prepared(magnitude, settings: SegmentSettings, spacing_mm: float) -> tuple[np.ndarray, np.ndarray]:
    """(magnitude (T, H, W), its smoothed frames for pool growth and LV location); ``ValueError`` naming
    the frame that is empty or constant."""
    magnitude = np.asarray(magnitude)
    if magnitude.ndim != 3 or magnitude.shape[0] < 1:
        raise ValueError(f"magnitude must have shape (T, H, W), got {magnitude.shape}")
    for t, image in enumerate(magnitude):
        if not np.isfinite(image).all() or np.ptp(image) <= 1e-12 * max(abs(float(image.max())), 1.0):
            raise ValueError(f"frame {t} is empty or constant: nothing to segment")
    return magnitude, np.stack([_prepare(image, settings, spacing_mm) for image in magnitude])


def edge_images(magnitude: np.ndarray, settings: SegmentSettings, spacing_mm: float) -> np.ndarray:
    """(T, H, W): the frames of ``magnitude`` (T, H, W) smoothed lightly (``edge_smoothing_mm``), in which the
    wall's borders are sought."""
    # The grey closing that fills tag lines would also fill the thin dark line (chemical shift)
    # that marks the wall's border with fat: the edge image is closed only when tagged.
    tagged = tag_peak(magnitude[0], spacing_mm) > settings.tag_peak_ratio
    return np.stack([_prepare(image, settings, spacing_mm, settings.edge_smoothing_mm, None if tagged else 0.0)
                     for image in magnitude])


def _segment_located(magnitude: np.ndarray, frames: np.ndarray, center, settings: SegmentSettings,
                     spacing_mm: float) -> Segmentation:
    """``segment`` once the sequence is checked and prepared (``_checked_and_prepared``) and the LV
    centre (row, col) px is known."""
    sharp = edge_images(magnitude, settings, spacing_mm)
    pools, thick_wall = cycle_pools(frames, center, settings, spacing_mm)
    bounds = pool_bounds(pools, settings, spacing_mm)
    found, confidence, failures = [], np.zeros(len(frames)), {}
    for t, image in enumerate(frames):
        try:
            r_endo, r_epi, c, confidence[t] = segment_frame(image, center, settings, t, spacing_mm, sharp[t], bounds[t],
                                                            inner=thick_wall)
            found.append((r_endo, r_epi, c))
        except ValueError as error:
            found.append(None)
            failures[t] = str(error)
    # A frame or two without a ring of their own (a leak, a flow void) take their neighbours'
    # contours; more than that means the location or the images are wrong, and is an error.
    if len(failures) > settings.max_failed_fraction * len(frames):
        first = min(failures)
        more = f" (and {len(failures) - 1} more of the {len(frames)} frames)" if len(failures) > 1 else ""
        raise ValueError(failures[first] + more)
    # The frames the segmenter is least sure of (an epicardial edge along far fewer rays than in the
    # rest of the cycle) take their neighbours' contours too, as long as enough frames remain.
    typical = np.median(confidence[confidence > 0]) if np.any(confidence > 0) else 0.0
    for t in np.argsort(confidence):
        if len(failures) >= settings.max_failed_fraction * len(frames) or confidence[t] >= settings.unsure_fraction * typical:
            break
        if t not in failures:
            failures[int(t)] = (f"frame {t}: an epicardial edge along {100 * confidence[t]:.0f} % of the rays, "
                                f"against {100 * typical:.0f} % over the cycle")
            found[t] = None
    found = fill_failed_frames(found, failures)
    r_endo, r_epi = cycle_smoothed(np.array([f[0] for f in found]), np.array([f[1] for f in found]))
    centers = np.array([c for _, _, c in found])
    angles = np.linspace(0, 2 * np.pi, N_ANGLES, endpoint=False)
    direction = np.column_stack([np.cos(angles), np.sin(angles)])
    masks = np.array([ring_mask(magnitude.shape[1:], c, a, b) for c, a, b in zip(centers, r_endo, r_epi)])
    endo = centers[:, None] + r_endo[:, :, None] * direction[None]
    epi = centers[:, None] + r_epi[:, :, None] * direction[None]
    return Segmentation(masks, endo, epi, centers, failures, thick_wall, confidence)


def segment_stack(magnitudes: list, settings: SegmentSettings = SegmentSettings(), *, spacing_mm: float = 1.0) -> list:
    """Segment every slice of a short-axis stack: ``magnitudes`` a list of sequences (T, H, W) on one
    in-plane grid. The LV is located jointly (``locate_lv_stack``); returns per slice a
    ``Segmentation``, or the ``ValueError`` that says why that slice could not be segmented."""
    out, usable = [], []
    for index, magnitude in enumerate(magnitudes):
        try:
            out.append(_checked_and_prepared(magnitude, settings, spacing_mm))
            usable.append(index)
        except ValueError as error:
            out.append(ValueError(f"slice {index}: {error}"))
    centres = locate_lv_stack([out[index][1] for index in usable], settings, spacing_mm=spacing_mm)
    for index, centre in zip(usable, centres):
        try:
            out[index] = _segment_located(*out[index], centre, settings, spacing_mm)
        except ValueError as error:
            out[index] = ValueError(f"slice {index}: {error}")
    return out
