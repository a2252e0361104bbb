"""The ``fused`` tracker: one displacement sequence fitted to the images and the velocities.

A spatio-temporal registration on torch and kornia (CPU or GPU). Unknown: the Lagrangian
displacement u_t(X) (t = 1..T-1) of every reference pixel X. Minimised, over all frames:

    J(u) = sum_t mean_wall (I_t(X + u_t) - I_0(X))^2 / s_I^2                      (images)
         + sum_t mean_wall |(u_{t+1} - u_t) / dt - (v_t + v_{t+1})(X + u_.) / 2|^2 / s_v^2   (velocities)
         + lambda sum_t mean_wall |grad u_t|^2                                      (smoothness)

with I_t the (smoothed) magnitude, v_t the phase-contrast velocity (mask-normalised), both
sampled by bilinear warping (``torch.nn.functional.grid_sample``), spatial gradients by
``kornia.filters.spatial_gradient``, s_I^2 and s_v^2 the mean residuals of the two terms at
the start (the velocity tracker's solution), minimised by L-BFGS. The velocity term is the
trapezoidal rule of the velocity tracker, so the image term only corrects what the
velocities leave (drift, phase noise); the smoothness term is light.
"""
from __future__ import annotations

import numpy as np

from elastomap.stages.track import Tracking, TrackSettings, masked_smooth, track_velocity, trusted_interior


def track_fused(
    magnitude: np.ndarray,
    velocity: np.ndarray,
    masks: np.ndarray,
    frame_interval_s: float,
    spacing_mm=(1.0, 1.0),
    *,
    iterations: int = 30,
    smoothness: float = 0.05,
    device: str | None = None,
) -> Tracking:
    import torch
    import torch.nn.functional as F
    from kornia.filters import gaussian_blur2d, spatial_gradient

    start = track_velocity(velocity, masks, frame_interval_s, spacing_mm, TrackSettings(), magnitude=magnitude)
    device = device or ("cuda" if torch.cuda.is_available() else "cpu")
    T, _, H, W = velocity.shape
    dt = frame_interval_s
    row_mm, col_mm = spacing_mm
    wall = torch.as_tensor(np.asarray(masks[0], bool), device=device)
    dtype = torch.float64
    images = torch.as_tensor(np.asarray(magnitude, np.float64), device=device)[:, None]
    images = gaussian_blur2d(images, (7, 7), (1.0, 1.0))
    erosion = TrackSettings().edge_erosion_px
    smoothed = np.stack([masked_smooth(velocity[t], trusted_interior(masks[t], erosion), 1.0 / min(spacing_mm))
                         for t in range(T)])
    vel_field = torch.as_tensor(smoothed, dtype=dtype, device=device)  # (T, 2, H, W) mm/s

    ys, xs = torch.meshgrid(torch.arange(H, dtype=dtype, device=device), torch.arange(W, dtype=dtype, device=device), indexing="ij")

    def warp(field, u_px):
        """Sample field (N, C, H, W) at X + u (u_px (N, 2, H, W) in pixels, [dx, dy])."""
        gx = 2 * (xs + u_px[:, 0]) / (W - 1) - 1
        gy = 2 * (ys + u_px[:, 1]) / (H - 1) - 1
        return F.grid_sample(field, torch.stack([gx, gy], dim=-1), mode="bilinear", padding_mode="border", align_corners=True)

    scale = torch.tensor([col_mm, row_mm], dtype=dtype, device=device)[None, :, None, None]
    u0 = torch.as_tensor(np.asarray(start.displacement[1:], np.float64), device=device)
    u = (u0 / scale).clone().requires_grad_(True)  # pixels, frames 1..T-1
    optimizer = torch.optim.LBFGS([u], max_iter=iterations, line_search_fn="strong_wolfe")
    ref = images[0:1].expand(T - 1, -1, -1, -1)

    def residuals(u):
        warped = warp(images[1:].to(dtype), u)
        image = ((warped - ref) ** 2)[:, 0][:, wall].mean()
        full = torch.cat([torch.zeros_like(u[:1]), u], dim=0)  # (T, 2, H, W), frame 0 at rest
        v_at = warp(vel_field, full)  # (T, 2, H, W) mm/s
        rate = (full[1:] - full[:-1]) * scale / dt
        vel = ((rate - 0.5 * (v_at[1:] + v_at[:-1])) ** 2).sum(1)[:, wall].mean()
        grad = spatial_gradient(u, mode="diff")  # (T-1, 2, 2, H, W)
        return image, vel, (grad**2).sum((1, 2))[:, wall].mean()

    # Each term is scaled by its own residual at the start (the velocity tracker's solution):
    # what the data do not explain there, noise or model error (tag fading, partial volume),
    # sets how much that term may pull.
    with torch.no_grad():
        image0, vel0, _ = residuals(u)
    s_img2, s_vel2 = float(image0) + 1e-12, float(vel0) + 1e-12

    def objective():
        optimizer.zero_grad()
        image, vel, smooth = residuals(u)
        loss = image / s_img2 + vel / s_vel2 + smoothness * smooth
        loss.backward()
        return loss

    optimizer.step(objective)
    with torch.no_grad():
        full = torch.cat([torch.zeros_like(u[:1]), u], dim=0) * scale
        v_at = warp(vel_field, full / scale)
        displacement = full.cpu().numpy()
        out_velocity = v_at.cpu().numpy()
    outside = ~np.asarray(masks[0], bool)
    displacement[:, :, outside] = 0
    out_velocity[:, :, outside] = 0
    return Tracking(displacement.astype(np.float32), out_velocity.astype(np.float32))
