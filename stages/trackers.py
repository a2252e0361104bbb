"""Which tracker runs on a sequence: the velocity, optical-flow, register or fused tracker of ``TrackSettings``."""
from __future__ import annotations

import numpy as np

from elastomap.stages.track import Tracking, TrackSettings, track_flow, track_velocity, unwrap_velocity
from elastomap.stages.track_windows import compose_window, tracking_velocity

MAGNITUDE_TRACKERS = ("flow", "register")
# The trackers whose filling window is tracked again from its own first frame (``track_magnitude``). Not
# ``flow``: its filling-window error fell on 5 of 6 cycle phantoms too (0.243 -> 0.192 mm, ...), but its
# stiffness auc did not follow (median 0.66 -> 0.67) and the shared real patient's stiffness spread rose
# (median 9.2 -> 11.8 over its nine slices, the default command's slice 11.5 -> 19.6); register's stiffness
# auc rose with it (0.374 -> 0.690 on the inferolateral cycle phantom).
FILLING_RETRACKED = ("register",)


def track_sequence(magnitude: np.ndarray, velocity: np.ndarray | None, venc_mm_s: float | None, times: np.ndarray,
                   spacing_mm, masks: np.ndarray, settings: TrackSettings, *, periodic: bool = False, filling: tuple[int, int] | None = None,
                   progress=None):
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
    filling : (first, last) frames of a beat's passive filling, or None
        The trackers of ``FILLING_RETRACKED`` track that window once more from its own first frame
        (``stages.track_windows``): its fraction of a millimetre of motion is then not the difference of
        two systolic estimates' errors.
    """
    dt = float(times[1] - times[0])
    unwrapped = velocity
    if velocity is not None and venc_mm_s is not None:
        unwrapped = unwrap_velocity(velocity, masks, venc_mm_s)
    if settings.tracker in MAGNITUDE_TRACKERS:
        return track_magnitude(settings.tracker, magnitude, masks, dt, spacing_mm, periodic=periodic,
                               filling=filling if settings.tracker in FILLING_RETRACKED else None, progress=progress)
    if velocity is None:
        raise ValueError(f"the {settings.tracker} tracker needs phase-contrast velocity frames "
                         "(velocity_x/, velocity_y/); use --tracker register or flow for magnitude-only studies")
    if settings.tracker == "velocity":
        return track_velocity(unwrapped, masks, dt, spacing_mm, settings, magnitude=magnitude, progress=progress)
    from elastomap.stages.track_fused import track_fused  # kornia and torch: only for this tracker

    return track_fused(magnitude, unwrapped, masks, dt, spacing_mm)


def track_magnitude(tracker: str, magnitude: np.ndarray, masks: np.ndarray, dt: float, spacing_mm, *, periodic: bool,
                    filling: tuple[int, int] | None, progress=None) -> Tracking:
    """A magnitude-only tracker (``flow`` or ``register``) on the sequence and, given a filling window of
    at least two frames, once more on that window from its first frame (``track_sequence`` gives one to the
    trackers of ``FILLING_RETRACKED``)."""
    def run(frames: slice, closed: bool, report):
        if tracker == "flow":
            return track_flow(magnitude[frames], masks[frames], dt, spacing_mm, progress=report)
        from elastomap.stages.track_register import track_register  # kornia and torch: only for this tracker

        return track_register(magnitude[frames], masks[frames], dt, spacing_mm, periodic=closed, progress=report)

    tracked = run(slice(None), periodic, progress)
    if filling is None or filling[1] - filling[0] < 1:
        return tracked
    first, last = (int(f) for f in filling)
    window = run(slice(first, last + 1), False, None)
    displacement = compose_window(tracked.displacement, window.displacement, first, spacing_mm, masks[first])
    displacement[:, :, ~np.asarray(masks[0], bool)] = 0
    # Each tracker's own rule: register closes a beat, flow differences one-sided at the ends.
    velocity = tracking_velocity(displacement, dt, periodic=periodic and tracker == "register")
    return Tracking(displacement.astype(np.float32), velocity.astype(np.float32))
