"""The ``register`` tracker: the whole sequence's wall motion registered to the images at once.

For magnitude-only (cine) studies. Unknown: the Lagrangian displacement u_t(X) of every reference
(frame 0) point X near the wall, for all frames t = 1..T-1 together. Minimised (torch, L-BFGS):

    J(u) = sum_t sum_X  r_t(X)^2 / (2 s_I^2)                          images, each frame back to frame 0
         + sum_t sum_X  |eps(u_t)|^2 a / (2 s_eps^2)                    strain: the least elastic energy
         + sum_t sum_wall (det F_t - J_t)^2 / (2 s_J^2)                 near-incompressibility
         + sum_t sum_X  |u_{t+1} - 2 u_t + u_{t-1}|^2 / (2 s_acc^2)     smooth in time (closed over a beat)
         + sum_t sum_edges d_t(X + u_t)^2 / (2 s_c^2)                   the segmented contours

* r_t is frame t sampled at X + u_t less frame 0: a cine's tissue keeps its intensity as it moves.
  Tags fade over the cycle (T1 recovery), so on a tagged sequence r_t is frame t less a local affine
  map of frame 0 fitted in a Gaussian window (``window_mm``), which reads no fading as motion, summed
  over the wall less its edge pixels (the pool's and surroundings' tags do not move with it); it is
  not used on cine, where it was measured to lose capture range on a systole (a 25-frame beat:
  endpoint error 0.61 mm plain, 0.69-1.1 mm locally normalised). s_I is the image noise (median
  absolute frame difference away from the wall).
* A uniform wall shows the images only its edges: the motion inside, and along the wall, is what the
  priors make of them. The strain prior (s_eps, per mm^2 of area a) chooses, of the motions that fit,
  the one of least elastic energy; with the near-incompressibility of myocardium it is, for a
  homogeneous wall under a cavity pressure, the elastic solution itself, tangential motion included.
  J_t is the wall's area in frame t over frame 0 from the segmented masks (1 in plane strain; through-
  plane shortening makes it larger in a real heart), so the constraint holds the wall's measured area.
* d_t is, for each of the reference wall's edge pixels carried to frame t, its signed distance (px)
  to frame t's endo- or epicardium less its distance to frame 0's (the segment stage's masks, the
  distances smoothed over 1 px so that sub-pixel shifts show): each edge pixel keeps its place
  relative to the boundary. Long-range, so a large systolic motion is caught.
* Coarse to fine: the correction is a bicubic field on a grid of ``levels_mm`` spacing, one level
  after the other, each from the last one's field (the first from rest). Starting from an optical
  flow was tried and is worse: its tangential errors in a uniform wall sit where the priors are weak.

Output as every tracker's (``stages.track.Tracking``): displacement (T, 2, H, W) mm on the reference
grid, zero outside the frame-0 wall, component 0 along columns (x); the velocity its central
difference in time (periodic over a beat).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy import ndimage

from elastomap.stages.noise import image_noise
from elastomap.stages.track import Tracking
from elastomap.stages.track_windows import tracking_velocity

TORCH_MISSING = ("the register tracker needs torch and kornia: install the [torch] extra "
                 "(pip install -e \".[torch]\"), or use --tracker flow")


PRE_BLUR_PX = 0.7
# The edges' partial volume (mm beyond the wall) that the image term counts: the wall's signal mixes into it.
PARTIAL_VOLUME_MM = 1.5


@dataclass(frozen=True)
class RegisterSettings:
    """The priors, in physical units, and the optimisation.

    strain_std : prior scale of the strain over 1 mm^2 (0.2: end-systolic circumferential strain)
    acceleration_mm_s2 : prior scale of the wall's acceleration (1000 mm/s^2: tissue Doppler peaks)
    jacobian_std : how far det F may stray from the wall's measured area change (0.01: myocardium's
        bulk modulus is ~100x its shear modulus, so a 1 % volume change costs more than any strain)
    contour_std_px : scatter of a segmented boundary between frames (0.5 px: the masks' pixel grid)
    window_mm : Gaussian window of the local intensity fit on tagged sequences (3 mm: half a tag period)
    margin_mm : the field is solved this far beyond the frame-0 wall: where the image term looks (the
        edges' partial volume, 1.5 mm) and a pixel beyond for the strain's differences. Wider, the strain
        prior also spans pool and surroundings, which do not move with the wall, and bends the wall's field
        (filling phantoms: mean endpoint error 0.101 mm at 4 mm, 0.091 mm at 2 mm, ``scripts/eval_tracking.py``)
    levels_mm : control-grid spacings, coarse to fine
    iterations : L-BFGS iterations per level
    """

    strain_std: float = 0.2
    acceleration_mm_s2: float = 1000.0
    jacobian_std: float = 0.01
    contour_std_px: float = 0.5
    window_mm: float = 3.0
    margin_mm: float = 2.0
    levels_mm: tuple = (4.0, 2.0)
    iterations: int = 150

    def __post_init__(self):
        for name in ("strain_std", "acceleration_mm_s2", "jacobian_std", "contour_std_px", "window_mm", "margin_mm"):
            value = getattr(self, name)
            if not (np.isfinite(value) and value > 0):
                raise ValueError(f"{name} must be a finite positive number, got {value!r}")
        if not self.levels_mm or any(not (np.isfinite(s) and s > 0) for s in self.levels_mm):
            raise ValueError(f"levels_mm must be positive spacings, coarse to fine, got {self.levels_mm!r}")
        if int(self.iterations) < 1:
            raise ValueError(f"iterations must be >= 1, got {self.iterations!r}")


def boundary_distances(mask: np.ndarray, smoothing_px: float = 1.0) -> np.ndarray:
    """(2, H, W) px: the signed distance to the endocardium (positive outside the cavity) and to the
    epicardium (positive outside the wall), each smoothed by a Gaussian of ``smoothing_px`` so that
    the mask's pixel steps average out and a sub-pixel shift of the boundary shows."""
    filled = ndimage.binary_fill_holes(mask)
    out = np.zeros((2,) + mask.shape)
    for k, region in enumerate((filled & ~mask, filled)):
        if region.any() and not region.all():
            signed = ndimage.distance_transform_edt(~region) - ndimage.distance_transform_edt(region)
            out[k] = ndimage.gaussian_filter(signed, smoothing_px)
    return out


def wall_boundaries(mask: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(inner, outer) (H, W) bool: the wall's pixels against the cavity and against the outside."""
    filled = ndimage.binary_fill_holes(mask)
    inner = mask & ndimage.binary_dilation(filled & ~mask)
    outer = mask & ~ndimage.binary_erosion(filled, border_value=0)
    return inner, outer


def measured_area_change(masks: np.ndarray) -> np.ndarray:
    """(T,) the wall's area in each frame over frame 0's, smoothed over three frames: the mean det F
    that mass conservation asks of the in-plane motion (the masks' pixel counts scatter by ~1 %)."""
    area = np.asarray(masks, bool).reshape(len(masks), -1).sum(axis=1).astype(np.float64)
    ratio = area / area[0]
    if len(ratio) >= 3:
        ratio = ndimage.uniform_filter1d(ndimage.median_filter(ratio, size=3, mode="nearest"), 3, mode="nearest")
        ratio = ratio / ratio[0]
    return ratio


def crop_box(mask: np.ndarray, margin_px: int) -> tuple[slice, slice]:
    rows, cols = np.nonzero(mask)
    H, W = mask.shape
    pad = margin_px + 2
    return (slice(max(rows.min() - pad, 0), min(rows.max() + pad + 1, H)),
            slice(max(cols.min() - pad, 0), min(cols.max() + pad + 1, W)))


def track_register(magnitude: np.ndarray, masks: np.ndarray, frame_interval_s: float, spacing_mm=(1.0, 1.0), *,
                   periodic: bool = False, tagged: bool | None = None, settings: RegisterSettings = RegisterSettings(),
                   progress=None, device: str | None = None) -> Tracking:
    """Register the sequence (see the module docstring).

    Parameters
    ----------
    magnitude : (T, H, W) images; masks : (T, H, W) bool, the segmented wall of every frame
    frame_interval_s : s; spacing_mm : (row, col) mm
    periodic : the sequence is one beat (an ED-triggered cine): the last frame runs on into the first
    tagged : compare intensities locally normalised (tags fade); default: detected from frame 0's spectrum
        as the segmenter does (``segment.tag_peak``)
    progress : ``progress(done, total)`` after each level
    device : torch device; default the GPU when torch sees one
    """
    try:
        import torch
        import torch.nn.functional as F
        from kornia.filters import gaussian_blur2d
    except ImportError as error:
        raise ImportError(TORCH_MISSING) from error

    magnitude = np.asarray(magnitude, np.float64)
    masks = np.asarray(masks, bool)
    T, H, W = magnitude.shape
    if masks.shape != (T, H, W):
        raise ValueError(f"masks must have shape {(T, H, W)} to match the images, got {masks.shape}")
    if T < 2:
        raise ValueError("the register tracker needs at least two frames")
    wall0 = masks[0]
    if not wall0.any():
        raise ValueError("the reference (frame 0) wall mask is empty: nothing to track")
    row_mm, col_mm = (float(s) for s in spacing_mm)
    pixel_mm = min(row_mm, col_mm)
    if tagged is None:
        from elastomap.stages.segment import SegmentSettings, tag_peak

        tagged = tag_peak(magnitude[0], pixel_mm) > SegmentSettings().tag_peak_ratio
    margin_px = int(np.ceil(settings.margin_mm / pixel_mm))
    rows, cols = crop_box(wall0, margin_px)
    h, w = rows.stop - rows.start, cols.stop - cols.start
    near = ndimage.binary_dilation(wall0, iterations=margin_px)
    # The image term counts the wall and its edges' partial volume (1.5 mm out): beyond that the
    # pool's blood and the surroundings do not move with the wall. On a tagged sequence their tags
    # stay where they were laid (blood flows through, the surroundings hold still), so there it
    # counts the wall less its edge pixels, whose motion the contours carry (the whole wall where
    # it is too thin to lose them).
    if tagged:
        core = ndimage.binary_erosion(wall0)
        edges = core if core.any() else wall0
    else:
        edges = ndimage.binary_dilation(wall0, iterations=max(1, int(round(PARTIAL_VOLUME_MM / pixel_mm))))
    scale = float(np.percentile(magnitude, 99.5)) or 1.0
    noise = image_noise(magnitude[:, rows, cols], ~near[rows, cols]) / scale
    noise = max(noise, 1e-3)  # a noise-free rendering: the priors still need a finite data weight

    device = device or ("cuda" if torch.cuda.is_available() else "cpu")
    dtype = torch.float64
    as_tensor = lambda a: torch.as_tensor(np.ascontiguousarray(a), dtype=dtype, device=device)  # noqa: E731
    # A light blur before bilinear sampling (0.7 px, the interpolation's own scale) keeps the cost smooth
    # between pixels; the noise left is correlated over ~4 pi 0.7^2 = 6 px, so the raw noise per pixel
    # is the right weight of each blurred pixel's residual.
    images = gaussian_blur2d(as_tensor(magnitude / scale)[:, None], (5, 5), (PRE_BLUR_PX, PRE_BLUR_PX))
    ys, xs = torch.meshgrid(torch.arange(rows.start, rows.stop, dtype=dtype, device=device),
                            torch.arange(cols.start, cols.stop, dtype=dtype, device=device), indexing="ij")
    reference = images[0, 0, rows, cols]
    distance = as_tensor(np.stack([boundary_distances(m) for m in masks]))
    reference_distance = distance[0, :, rows, cols]
    inner0, outer0 = (torch.as_tensor(b[rows, cols], device=device) for b in wall_boundaries(wall0))
    edges_t = torch.as_tensor(edges[rows, cols], device=device)
    near_t = torch.as_tensor(near[rows, cols], device=device)
    wall_t = torch.as_tensor(wall0[rows, cols], device=device)
    target_det = as_tensor(measured_area_change(masks)[1:])[:, None, None]

    def sample(field, u):
        """field (N, C, H, W) at the crop's points + u (N, 2, h, w) px ([dx, dy])."""
        grid = torch.stack([2 * (xs + u[:, 0]) / (W - 1) - 1, 2 * (ys + u[:, 1]) / (H - 1) - 1], dim=-1)
        return F.grid_sample(field, grid, mode="bilinear", padding_mode="border", align_corners=True)

    # Weights: each term's variance per pixel, in the crop's pixel units.
    w_image = 1.0 / (2 * noise**2)
    w_strain = row_mm * col_mm / settings.strain_std**2
    w_det = 1.0 / settings.jacobian_std**2
    acceleration_px = settings.acceleration_mm_s2 * frame_interval_s**2 / pixel_mm
    w_time = 1.0 / acceleration_px**2
    w_contour = 1.0 / settings.contour_std_px**2

    def local_fit(window_mm):
        """The Gaussian blur of the local intensity fit and frame 0's local mean, deviation and variance."""
        sigma = window_mm / pixel_mm
        kernel = 2 * int(np.ceil(3 * sigma)) + 1
        blur = lambda z: gaussian_blur2d(z[:, None], (kernel, kernel), (sigma, sigma))[:, 0]  # noqa: E731
        mean = blur(reference[None])
        return blur, mean, reference[None] - mean, blur(reference[None] ** 2) - mean**2

    def objective_terms(u, fit):
        warped = sample(images[1:], u)[:, 0]
        if fit is None:
            residual = warped - reference[None]
        else:
            blur, ref_mean, ref_dev, ref_var = fit
            warped_mean = blur(warped)
            gain = (blur(warped * reference[None]) - warped_mean * ref_mean) / (ref_var + 4 * noise**2)
            residual = warped - warped_mean - gain * ref_dev
        image = (residual**2)[:, edges_t].sum()
        dx = torch.zeros_like(u)
        dy = torch.zeros_like(u)
        dx[..., 1:-1] = 0.5 * (u[..., 2:] - u[..., :-2])
        dy[..., 1:-1, :] = 0.5 * (u[..., 2:, :] - u[..., :-2, :])
        # Displacement gradient in mm/mm: u_x = u[:, 0] col_mm, u_y = u[:, 1] row_mm.
        uxx, uyy = dx[:, 0], dy[:, 1]
        uxy, uyx = dy[:, 0] * (col_mm / row_mm), dx[:, 1] * (row_mm / col_mm)
        strain = (uxx**2 + uyy**2 + 0.5 * (uxy + uyx) ** 2)[:, near_t].sum()
        det = (1 + uxx) * (1 + uyy) - uxy * uyx
        incompressibility = ((det - target_det) ** 2)[:, wall_t].sum()
        full = torch.cat([torch.zeros_like(u[:1]), u], dim=0)
        if periodic:
            acceleration = torch.roll(full, -1, 0) - 2 * full + torch.roll(full, 1, 0)
        else:
            acceleration = full[2:] - 2 * full[1:-1] + full[:-2]
        temporal = (acceleration**2).sum(1)[:, near_t].sum()
        d_inner = sample(distance[1:, 0:1], u)[:, 0] - reference_distance[0]
        d_outer = sample(distance[1:, 1:2], u)[:, 0] - reference_distance[1]
        contour = (d_inner**2)[:, inner0].sum() + (d_outer**2)[:, outer0].sum()
        return (w_image * image + w_strain * strain + w_det * incompressibility + w_time * temporal
                + w_contour * contour)

    field = torch.zeros((T - 1, 2, h, w), dtype=dtype, device=device)
    for level, spacing in enumerate(settings.levels_mm):
        shape = (max(2, int(round(h * row_mm / spacing)) + 1), max(2, int(round(w * col_mm / spacing)) + 1))
        control = torch.zeros((T - 1, 2) + shape, dtype=dtype, device=device, requires_grad=True)
        # The whole heart's shift in each frame (breathing, bulk motion) as unknowns of their own: a
        # translation strains nothing, but reached through the control grid's many unknowns the stiff
        # incompressibility term slows L-BFGS down on it.
        shift = torch.zeros((T - 1, 2, 1, 1), dtype=dtype, device=device, requires_grad=True)
        optimizer = torch.optim.LBFGS([control, shift], max_iter=settings.iterations, history_size=20,
                                      line_search_fn="strong_wolfe", tolerance_grad=1e-7, tolerance_change=1e-10)
        base = field
        # On a coarse grid the local fit's window is at least two control spacings wide, so that a
        # gross misalignment is not absorbed by the local gain (capture range).
        fit = local_fit(max(settings.window_mm, 2.0 * spacing)) if tagged else None

        def closure():
            optimizer.zero_grad()
            loss = 0.5 * objective_terms(base + shift + F.interpolate(control, size=(h, w), mode="bicubic", align_corners=True), fit)
            loss.backward()
            return loss

        optimizer.step(closure)
        with torch.no_grad():
            field = base + shift + F.interpolate(control, size=(h, w), mode="bicubic", align_corners=True)
        if progress is not None:
            progress(level + 1, len(settings.levels_mm))

    displacement = np.zeros((T, 2, H, W))
    solved = field.detach().cpu().numpy().astype(np.float64)
    displacement[1:, 0, rows, cols] = solved[:, 0] * col_mm
    displacement[1:, 1, rows, cols] = solved[:, 1] * row_mm
    displacement[:, :, ~wall0] = 0
    velocity = tracking_velocity(displacement, frame_interval_s, periodic=periodic)
    return Tracking(displacement.astype(np.float32), velocity.astype(np.float32))
