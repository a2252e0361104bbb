"""The ``track`` stage: Lagrangian wall motion from phase-contrast velocity maps.

``velocity`` tracker: every pixel centre X of the reference (frame 0) wall is carried along
its trajectory by the measured tissue velocity, x(t + dt) = x(t) + int v(x(s), s) ds, with
Heun's rule between frames (the velocity linear in time between frames). The velocity is
smoothed within each frame's wall by first-order normalised convolution (a local plane fit
over wall pixels only, so the blood pool's velocity does not leak in and the edge is not
pulled towards the interior; it also continues the field just past the wall), then sampled
bilinearly. The plane's scale is chosen frame by frame where the estimated error is least
(``smoothing_scale``: Stein's unbiased risk with the phase-contrast noise read off the frame).

``flow`` tracker: image motion alone, for magnitude-only studies: OpenCV's DIS optical flow
from the reference frame to every frame (dense inverse search, variational refinement),
which gives the Lagrangian displacement of each reference pixel directly; the velocity is
its central difference in time. A uniform wall gives the flow only its edges (the aperture
problem: circumferential motion is invisible), so it is far less accurate than the velocity
tracker on phase-contrast input; tags restore texture.

``register`` tracker: see ``track_register`` (torch and kornia, the ``[torch]`` extra): the whole
sequence registered at once with the segmented contours as data and the priors of myocardium
(least elastic energy, near-incompressibility, smooth in time), for magnitude-only studies.

``fused`` tracker: see ``track_fused`` (torch and kornia, the ``[torch]`` extra).

Output, on the reference grid: displacement (T, 2, H, W) mm of the material point that sits at
each frame-0 wall pixel, relative to frame 0, and its velocity (T, 2, H, W) mm/s; component 0
along columns (x), 1 along rows (y); zero outside the frame-0 wall.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy import ndimage

from elastomap.stages.masked_fields import extend_beyond_mask, fit_with_leverage, local_linear_fit
from elastomap.stages.names import TRACKERS
from elastomap.stages.track_windows import tracking_velocity

# The plane fit's Gaussian scales (mm) among which each velocity frame's is chosen (``smoothing_scale``). Up to
# 4 mm, under half the wall's thickness (8-12 mm): a wider plane would reach across the whole wall and along it
# over the ring's curvature and an infarct's border, which the risk would have to catch alone.
SMOOTHING_CANDIDATES_MM = (0.5, 0.75, 1.0, 1.5, 2.0, 3.0, 4.0)


@dataclass(frozen=True)
class TrackSettings:
    tracker: str = "velocity"
    smoothing_mm: float | None = None  # the velocity maps' plane-fit scale; None: chosen per frame
    edge_erosion_px: int = 1

    def __post_init__(self):
        if self.tracker not in TRACKERS:
            raise ValueError(f"tracker must be one of {TRACKERS}, got {self.tracker!r}")
        if self.edge_erosion_px < 0:
            raise ValueError(f"edge_erosion_px must be >= 0, got {self.edge_erosion_px}")
        if self.smoothing_mm is not None and self.smoothing_mm < 0:
            raise ValueError(f"smoothing_mm must be >= 0, got {self.smoothing_mm}")


@dataclass(frozen=True)
class Tracking:
    displacement: np.ndarray  # (T, 2, H, W) mm
    velocity: np.ndarray  # (T, 2, H, W) mm/s
    smoothing_mm: tuple | None = None  # the velocity tracker's plane-fit scale of each frame (T,)


def masked_smooth(field: np.ndarray, mask: np.ndarray, sigma_px: float) -> np.ndarray:
    """Field (2, H, W) smoothed within the mask (bool, or float certainties) and continued linearly just beyond it.

    First-order normalised convolution (``masked_fields``): unbiased for linear fields at the
    wall's edge, where a plain masked average would pull the edge towards the interior.
    With ``sigma_px`` 0 the field is kept and only extended.
    """
    if sigma_px > 0:
        return local_linear_fit(field, mask, sigma_px)[0]
    return extend_beyond_mask(field, np.asarray(mask) > 0)


def velocity_noise_scale(field: np.ndarray, certainty: np.ndarray) -> float:
    """c (mm/s)^2 with the noise variance of pixel i c / certainty_i, for a field (2, H, W) known where
    ``certainty`` (H, W) > 0 (a phase-contrast velocity's variance is (VENC s / pi)^2 / |M|^2: certainty |M|^2).

    Read off the field itself, from pseudo-residuals (Gasser, Sroka and Jennen-Steinmetz 1986,
    doi:10.1093/biomet/73.3.625): each pixel less the mean of its four neighbours, where all five are known,
    cancels any linear field, and the tissue's motion is nearly linear over two pixels; its variance is
    c (1 / w_i + sum_j 1 / (16 w_j)). The median over pixels and components of e^2 over that factor, over
    the median of chi^2 with one degree of freedom, is robust to the few pixels where the motion bends.
    """
    w = np.asarray(certainty, dtype=np.float64)
    inverse = np.where(w > 0, 1.0 / np.where(w > 0, w, 1.0), 0.0)
    known = w > 0
    inner = known[1:-1, 1:-1] & known[:-2, 1:-1] & known[2:, 1:-1] & known[1:-1, :-2] & known[1:-1, 2:]
    if not inner.any():
        return 0.0
    neighbours = inverse[:-2, 1:-1] + inverse[2:, 1:-1] + inverse[1:-1, :-2] + inverse[1:-1, 2:]
    factor = (inverse[1:-1, 1:-1] + neighbours / 16.0)[inner]
    squares = []
    for f in np.asarray(field, dtype=np.float64):
        e = f[1:-1, 1:-1] - 0.25 * (f[:-2, 1:-1] + f[2:, 1:-1] + f[1:-1, :-2] + f[1:-1, 2:])
        squares.append(e[inner] ** 2 / factor)
    return float(np.median(np.concatenate(squares)) / 0.454936)  # the median of chi^2_1


def smoothing_scale(field: np.ndarray, certainty: np.ndarray, candidates_px) -> tuple[float, np.ndarray]:
    """(sigma px, the smoothed field (2, H, W)): of ``local_linear_fit``'s scales ``candidates_px``, the one of
    least Stein's unbiased risk (Stein 1981, doi:10.1214/aos/1176345632) of the certainty-weighted squared error
    over the known pixels, sum_i w_i |v_i - fit_i|^2 + 2 x 2 c sum_i S_ii (two components, S_ii the pixel's own
    weight in its fit, ``masked_fields.fit_with_leverage``; w_i var_i = c, ``velocity_noise_scale``). A small
    scale follows the field and keeps its noise, a large one averages the noise and bends the field: the risk
    weighs both with the frame's own noise, so a frame whose motion is a fraction of a millimetre against noisy
    velocity (the passive filling) is smoothed more than a systolic one."""
    w = np.asarray(certainty, dtype=np.float64)
    rows, cols = np.nonzero(w > 0)
    if rows.size == 0:
        return float(candidates_px[0]), np.zeros(np.shape(field))
    # The Gaussians are truncated at 4 sigma and see zeros beyond the frame: on the wall's bounding box grown
    # by that much every fit is the full frame's, at a fraction of the cost.
    margin = int(np.ceil(4 * max(candidates_px))) + 2
    box = (slice(max(rows.min() - margin, 0), rows.max() + margin + 1),
           slice(max(cols.min() - margin, 0), cols.max() + margin + 1))
    v, w = np.asarray(field, dtype=np.float64)[(slice(None),) + box], w[box]
    known = w > 0
    c = velocity_noise_scale(v, w)
    best = None
    for sigma in candidates_px:
        fitted, leverage = fit_with_leverage(v, w, sigma)
        risk = float(np.sum(w[known] * np.sum((v[:, known] - fitted[:, known]) ** 2, axis=0)))
        risk += 4.0 * c * float(np.sum(leverage[known]))
        if best is None or risk < best[0]:
            best = (risk, sigma, fitted)
    smoothed = np.zeros(np.shape(field))
    smoothed[(slice(None),) + box] = best[2]
    return best[1], smoothed


def trusted_interior(mask: np.ndarray, erosion_px: int) -> np.ndarray:
    """The mask eroded by ``erosion_px`` pixels, or the mask itself where that would leave too little."""
    if erosion_px <= 0:
        return mask
    eroded = ndimage.binary_erosion(mask, iterations=erosion_px)
    return eroded if eroded.sum() >= 0.3 * mask.sum() else mask


def sample_field(field: np.ndarray, rows: np.ndarray, cols: np.ndarray) -> np.ndarray:
    """Bilinear sample of a (2, H, W) field at (rows, cols): (n, 2)."""
    return np.stack([ndimage.map_coordinates(c, [rows, cols], order=1, mode="nearest") for c in field], axis=1)


def track_velocity(
    velocity: np.ndarray, masks: np.ndarray, frame_interval_s: float, spacing_mm=(1.0, 1.0), settings=TrackSettings(),
    *, magnitude: np.ndarray | None = None, progress=None,
) -> Tracking:
    """Integrate pixel trajectories of the frame-0 wall through the velocity maps.

    Each frame's velocity is smoothed within the wall by a normalised convolution weighted by the pixels'
    certainty: a phase-contrast velocity is the phase of a complex signal M exp(i pi v / VENC) plus noise of
    std s per channel, so its noise std is about VENC s / (pi |M|), and the inverse-variance weight |M|^2
    (given ``magnitude``) lets the dark pixels (tag lines, signal voids, coil-shading lows) speak as little
    as they know; without it every wall pixel counts alike.

    Parameters
    ----------
    velocity : (T, 2, H, W) mm/s, component 0 along columns (x), 1 along rows (y).
    masks : (T, H, W) bool wall mask of every frame (Eulerian).
    magnitude : (T, H, W), optional
        The magnitude frames of the same acquisition as the velocity (any scale; not a separate cine).
    progress : callable, optional
        ``progress(done, total)`` after each frame step.
    """
    velocity = np.asarray(velocity, dtype=np.float64)
    masks = np.asarray(masks, dtype=bool)
    T, _, H, W = velocity.shape
    if masks.shape != (T, H, W):
        raise ValueError(f"masks must have shape {(T, H, W)} to match the velocity, got {masks.shape}")
    if not masks[0].any():
        raise ValueError("the reference (frame 0) wall mask is empty: nothing to track")
    row_mm, col_mm = spacing_mm
    pixel_mm = min(row_mm, col_mm)
    # Edge pixels mix the wall's phase with the blood's or the background's (partial volume):
    # drop them and let the first-order fit continue the interior's field to the edge.
    trusted = [trusted_interior(masks[t], settings.edge_erosion_px) for t in range(T)]
    if magnitude is not None:
        magnitude = np.asarray(magnitude, dtype=np.float64)
        if magnitude.shape != (T, H, W):
            raise ValueError(f"magnitude must have shape {(T, H, W)} to match the velocity, got {magnitude.shape}")
        trusted = [trusted[t] * magnitude[t] ** 2 for t in range(T)]
    if settings.smoothing_mm is None:
        # Below half a pixel the Gaussian is a point: no smoothing scale is finer than the grid.
        candidates = sorted({max(mm / pixel_mm, 0.5) for mm in SMOOTHING_CANDIDATES_MM})
        chosen = [smoothing_scale(velocity[t], trusted[t], candidates) for t in range(T)]
        sigmas, smoothed = [sigma for sigma, _ in chosen], [fit for _, fit in chosen]
    else:
        sigmas = [settings.smoothing_mm / pixel_mm] * T
        smoothed = [masked_smooth(velocity[t], trusted[t], sigmas[t]) for t in range(T)]
    rows0, cols0 = np.nonzero(masks[0])
    r, c = rows0.astype(np.float64), cols0.astype(np.float64)
    dt = frame_interval_s
    positions = [(r.copy(), c.copy())]
    samples = [sample_field(smoothed[0], r, c)]
    for t in range(T - 1):
        v0 = samples[-1]
        # Heun: predict with v(t), correct with the mean of v(t) and v(t+1) at the predicted point.
        rp = r + dt * v0[:, 1] / row_mm
        cp = c + dt * v0[:, 0] / col_mm
        v1 = sample_field(smoothed[t + 1], rp, cp)
        r = r + dt * 0.5 * (v0[:, 1] + v1[:, 1]) / row_mm
        c = c + dt * 0.5 * (v0[:, 0] + v1[:, 0]) / col_mm
        positions.append((r.copy(), c.copy()))
        samples.append(sample_field(smoothed[t + 1], r, c))
        if progress is not None:
            progress(t + 1, T - 1)
    displacement = np.zeros((T, 2, H, W))
    out_velocity = np.zeros((T, 2, H, W))
    for t, ((rt, ct), vt) in enumerate(zip(positions, samples)):
        displacement[t, 0, rows0, cols0] = (ct - cols0) * col_mm
        displacement[t, 1, rows0, cols0] = (rt - rows0) * row_mm
        out_velocity[t, 0, rows0, cols0] = vt[:, 0]
        out_velocity[t, 1, rows0, cols0] = vt[:, 1]
    return Tracking(displacement.astype(np.float32), out_velocity.astype(np.float32),
                    tuple(float(sigma * pixel_mm) for sigma in sigmas))


def to_uint8(frames: np.ndarray) -> np.ndarray:
    lo, hi = np.percentile(frames, [0.5, 99.5])
    return np.clip((frames - lo) / max(hi - lo, 1e-12) * 255, 0, 255).astype(np.uint8)


def track_flow(
    magnitude: np.ndarray, masks: np.ndarray, frame_interval_s: float, spacing_mm=(1.0, 1.0), *, progress=None
) -> Tracking:
    """Lagrangian displacement by DIS optical flow from frame 0 to each frame (see module docstring);
    ``progress(done, total)`` after each frame."""
    import cv2

    magnitude = np.asarray(magnitude, dtype=np.float64)
    T, H, W = magnitude.shape
    wall = np.asarray(masks, dtype=bool)[0]
    if not wall.any():
        raise ValueError("the reference (frame 0) wall mask is empty: nothing to track")
    images = to_uint8(magnitude)
    dis = cv2.DISOpticalFlow_create(cv2.DISOPTICAL_FLOW_PRESET_MEDIUM)
    displacement = np.zeros((T, 2, H, W))
    for t in range(1, T):
        flow = dis.calc(images[0], images[t], None)  # (H, W, 2) as [dx, dy] in pixels
        displacement[t, 0] = flow[..., 0] * spacing_mm[1]
        displacement[t, 1] = flow[..., 1] * spacing_mm[0]
        if progress is not None:
            progress(t, T - 1)
    displacement[:, :, ~wall] = 0
    velocity = tracking_velocity(displacement, frame_interval_s, periodic=False)
    return Tracking(displacement.astype(np.float32), velocity.astype(np.float32))


def unwrap_velocity(velocity: np.ndarray, masks: np.ndarray, venc_mm_s: float) -> np.ndarray:
    """Undo phase wrapping (|v| > VENC) of phase-contrast velocity inside the wall.

    Per frame and component the phase pi v / VENC is unwrapped spatially over the wall
    (scikit-image's reliability-guided unwrapping on the masked map); the remaining global
    2 pi ambiguity is resolved in time, choosing the offset that keeps the wall's median
    velocity closest to the previous frame's (frame 0 closest to zero motion).

    Parameters
    ----------
    velocity : (T, 2, H, W) mm/s, wrapped into [-VENC, VENC).
    masks : (T, H, W) bool.
    """
    from skimage.restoration import unwrap_phase

    velocity = np.asarray(velocity, dtype=np.float64)
    if not venc_mm_s > 0:
        raise ValueError(f"VENC must be > 0 mm/s, got {venc_mm_s}")
    out = velocity.copy()
    previous = np.zeros(2)
    for t in range(len(velocity)):
        wall = np.asarray(masks[t], bool)
        if not wall.any():
            continue
        for c in range(2):
            phase = np.ma.masked_array(np.pi * velocity[t, c] / venc_mm_s, mask=~wall)
            unwrapped = np.asarray(unwrap_phase(phase).filled(0.0))
            v = unwrapped * venc_mm_s / np.pi
            k = np.round((previous[c] - np.median(v[wall])) / (2 * venc_mm_s))
            v = v + 2 * venc_mm_s * k
            out[t, c][wall] = v[wall]
            previous[c] = np.median(v[wall])
    return out

