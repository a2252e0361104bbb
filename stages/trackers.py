"""Which tracker runs on a sequence: the velocity, optical-flow, register or fused tracker of ``TrackSettings``."""
from __future__ import annotations

import numpy as np

from elastomap.stages.track import TrackSettings, track_flow, track_velocity, unwrap_velocity


def track_sequence(magnitude: np.ndarray, velocity: np.ndarray | None, venc_mm_s: float | None, times: np.ndarray,
                   spacing_mm, masks: np.ndarray, settings: TrackSettings, *, periodic: bool = False, progress=None):
    """The tracker of ``settings`` on a sequence, after unwrapping phase-encoded velocity.

    Parameters
    ----------
    magnitude : ndarray, shape (T, H, W)
    velocity : ndarray, shape (T, 2, H, W), mm/s, or None (magnitude-only: the ``flow`` tracker only)
    venc_mm_s : float or None
        The encoding velocity where ``velocity`` is phase-encoded (then it may be wrapped).
    times : ndarray, shape (T,), s (uniform)
    spacing_mm : (float, float)
    masks : ndarray of bool, shape (T, H, W)
        The wall in each frame.
    periodic : bool
        The sequence is one ED-triggered beat (the register tracker closes the cycle).
    """
    dt = float(times[1] - times[0])
    unwrapped = velocity
    if velocity is not None and venc_mm_s is not None:
        unwrapped = unwrap_velocity(velocity, masks, venc_mm_s)
    if settings.tracker == "flow":
        return track_flow(magnitude, masks, dt, spacing_mm, progress=progress)
    if settings.tracker == "register":
        from elastomap.stages.track_register import track_register  # kornia and torch: only for this tracker

        return track_register(magnitude, masks, dt, spacing_mm, periodic=periodic, progress=progress)
    if velocity is None:
        raise ValueError(f"the {settings.tracker} tracker needs phase-contrast velocity frames "
                         "(velocity_x/, velocity_y/); use --tracker register or flow for magnitude-only studies")
    if settings.tracker == "velocity":
        return track_velocity(unwrapped, masks, dt, spacing_mm, settings, progress=progress)
    from elastomap.stages.track_fused import track_fused  # kornia and torch: only for this tracker

    return track_fused(magnitude, unwrapped, masks, dt, spacing_mm)
