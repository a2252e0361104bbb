"""A window of frames tracked from its own first frame, and put back on the sequence's reference.

A beat's passive filling moves the wall by a few tenths of a millimetre (0.4 mm at the healthy
endocardium of the cycle phantom), after a systole of 5-8 mm. Read as the difference of two
displacements tracked from end-diastole, that small motion carries both frames' errors of the large
one (a magnitude-only tracker's systolic error is ~1 mm, mostly along the wall, where a uniform wall
shows the images nothing). Tracked from the window's own first frame, the window's motion is small
and its error scales with it. Measured on a 25 dB cycle phantom (register tracker): the filling
window's endpoint error 0.139 mm from end-diastole, 0.071 mm from its own first frame, of a true
motion of 0.41 mm.
"""
from __future__ import annotations

import numpy as np
from scipy import ndimage


def extend_nearest(field: np.ndarray, inside: np.ndarray) -> np.ndarray:
    """(..., H, W) field continued outside ``inside`` (H, W) bool by its nearest inside value, so that a
    sample just beyond the wall's edge reads the edge's value, not the zero a tracker leaves there."""
    if inside.all() or not inside.any():
        return field
    nearest = ndimage.distance_transform_edt(~inside, return_distances=False, return_indices=True)
    return field[..., nearest[0], nearest[1]]


def compose_window(displacement: np.ndarray, window_displacement: np.ndarray, first: int, spacing_mm,
                   wall_first: np.ndarray) -> np.ndarray:
    """The sequence's Lagrangian displacement with a window's frames replaced by their own tracking.

    Parameters
    ----------
    displacement : (T, 2, H, W) mm, from frame 0's material points (component 0 along columns, x)
    window_displacement : (L, 2, H, W) mm, from frame ``first``'s points, for frames first .. first+L-1
        (its frame 0 is zero)
    first : the window's first frame in the sequence
    spacing_mm : (row, col) mm
    wall_first : (H, W) bool, the wall in frame ``first`` (where the window's tracking is defined)

    Returns
    -------
    (T, 2, H, W) mm: frames outside the window as given; frame ``first + j`` is
    U_first(X) + w_j(X + U_first(X)), the point X of frame 0 carried to frame ``first`` and then on by the
    window's own motion, sampled bilinearly.
    """
    U = np.asarray(displacement, dtype=np.float64)
    window = np.asarray(window_displacement, dtype=np.float64)
    T, _, H, W = U.shape
    if window.ndim != 4 or window.shape[1:] != U.shape[1:] or not (0 <= first and first + len(window) <= T):
        raise ValueError(f"a window of shape {window.shape} from frame {first} does not fit a sequence of shape {U.shape}")
    row_mm, col_mm = (float(s) for s in spacing_mm)
    rows, cols = np.mgrid[:H, :W].astype(np.float64)
    at = [rows + U[first, 1] / row_mm, cols + U[first, 0] / col_mm]
    window = extend_nearest(window, np.asarray(wall_first, bool))
    out = U.copy()
    for j in range(1, len(window)):
        for c in range(2):
            out[first + j, c] = U[first, c] + ndimage.map_coordinates(window[j, c], at, order=1, mode="nearest")
    return out


def tracking_velocity(displacement: np.ndarray, frame_interval_s: float, *, periodic: bool) -> np.ndarray:
    """(T, 2, H, W) mm/s: the displacement's central difference in time, closed over a beat when
    ``periodic`` (the last frame runs on into the first), one-sided at the ends otherwise."""
    if periodic:
        return (np.roll(displacement, -1, axis=0) - np.roll(displacement, 1, axis=0)) / (2 * frame_interval_s)
    return np.gradient(displacement, frame_interval_s, axis=0)
