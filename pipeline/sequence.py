"""What every reader of a study returns (``ImageSequence``), the error it raises (``StudyError``) and
the check that phase-encoded velocity is not wrapped beyond unwrapping: the bottom of the readers,
which import it (the study folder in ``study``, DICOM and NIfTI in ``scanner``; ``load`` on top)."""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

# Wrap check (check_velocity_not_wrapped). Strong signal: magnitude above STRONG_SIGNAL_FRACTION of
# its 99th percentile (blood pool and wall, not the noisy background; a percentile of the image
# instead depends on the field of view: on a 64 px phantom the top quarter is the motionless blood
# pool alone and VENC 0.1 mm/s went unnoticed). A study is rejected when more than
# WRAP_FRACTION_LIMIT of the neighbour differences between strong pixels exceed VENC. Measured on
# `elastomap phantom` renders (112 px, 1 mm, 20 frames, peak tissue speed 4.1 mm/s): default VENC
# 10 -> 0, VENC 4 -> 0.0003, 2 -> 0.0075, 1 -> 0.0095, 0.5 -> 0.018, 0.3 -> 0.029, 0.1 -> 0.079;
# 10 frames (peak 8.6 mm/s, the unwrapping test of the pipeline) at VENC 4 -> 0.0066; SNR 10 dB at
# VENC 4 -> 0.0042; tags at VENC 4 -> 0.0002. The tracker still recovers the motion down to VENC 0.2
# (0.043; mean endpoint error unchanged) and fails at 0.1 (0.33 mm), so the limit sits between the
# two: only studies the unwrapper cannot save are refused.
STRONG_SIGNAL_FRACTION = 0.3
WRAP_FRACTION_LIMIT = 0.06


class StudyError(ValueError):
    """A study folder that does not follow SPEC section 4; the message names the file and the fix."""


@dataclass(frozen=True)
class ImageSequence:
    """magnitude (T, H, W) float32; velocity (T, 2, H, W) float32 mm/s or None; spacing (row, col) mm;
    times (T,) s; pressure_kpa (T,) or None; masks on the image grid where the study has them;
    venc_mm_s where the velocity is phase-encoded (then it may be wrapped); warnings, one line each,
    about what was read (e.g. velocity that could not be used); slice_info, for scanner input
    (pipeline/scanner.py), the slice chosen, the number of slices, the series and the trigger times;
    cycle, what the study says of its cardiac phases (meta.json ``phase``, ``ed_frame``, ``es_frame``;
    absent keys are None), or None."""

    magnitude: np.ndarray
    velocity: np.ndarray | None
    spacing_mm: tuple
    times: np.ndarray
    pressure_kpa: np.ndarray | None
    infarct_mask: np.ndarray | None
    myocardium_mask: np.ndarray | None
    source: str
    venc_mm_s: float | None = None
    warnings: tuple = ()
    slice_info: dict | None = None
    cycle: dict | None = None


def wrap_fraction(velocity: np.ndarray, magnitude: np.ndarray, venc_mm_s: float) -> float:
    """Fraction of neighbour velocity differences larger than VENC among strong-signal pixels.

    A wrap turns a small true difference into one of about 2 VENC, so on smooth motion the
    fraction counts wrap lines: about zero with a sane VENC, growing as peak speed / VENC.

    Parameters
    ----------
    velocity : ndarray, shape (T, 2, H, W)
        mm/s, as decoded (within [-VENC, VENC]).
    magnitude : ndarray, shape (T, H, W)
        Any scale; pixels above STRONG_SIGNAL_FRACTION of its 99th percentile (whole sequence) count.
    venc_mm_s : float
        > 0.

    Returns
    -------
    float in [0, 1]; 0 when no two strong pixels are neighbours.
    """
    velocity = np.asarray(velocity, dtype=np.float64)
    magnitude = np.asarray(magnitude, dtype=np.float64)
    strong = magnitude > STRONG_SIGNAL_FRACTION * np.percentile(magnitude, 99)
    jumps = pairs = 0
    for near, far in (((..., slice(None), slice(None, -1)), (..., slice(None), slice(1, None))),  # along rows
                      ((..., slice(None, -1), slice(None)), (..., slice(1, None), slice(None)))):  # along columns
        both = strong[near] & strong[far]  # (T, H', W')
        big = np.abs(velocity[far] - velocity[near]) > venc_mm_s  # (T, 2, H', W')
        jumps += int(np.count_nonzero(big & both[:, None]))
        pairs += 2 * int(np.count_nonzero(both))
    return jumps / pairs if pairs else 0.0



def check_velocity_not_wrapped(velocity: np.ndarray, magnitude: np.ndarray, venc_mm_s: float, *,
                               where: str = "the velocity frames",
                               max_fraction: float = WRAP_FRACTION_LIMIT) -> float:
    """Raise StudyError when phase-encoded velocity wraps too often to be unwrapped; else its wrap fraction.

    Parameters
    ----------
    velocity : ndarray, shape (T, 2, H, W)
        Decoded phase-contrast velocity, mm/s.
    magnitude : ndarray, shape (T, H, W)
    venc_mm_s : float
    where : str
        Names the data in the message (the study's velocity folders).
    max_fraction : float
        The largest :func:`wrap_fraction` accepted.
    """
    fraction = wrap_fraction(velocity, magnitude, venc_mm_s)
    if fraction > max_fraction:
        raise StudyError(
            f"velocity wraps almost everywhere in {where}: VENC = {venc_mm_s:g} mm/s is far below the tissue "
            f"velocity ({100 * fraction:.1f} % of neighbouring strong-signal pixels differ by more than VENC; "
            f"the limit is {100 * max_fraction:g} %); check venc_mm_s in meta.json is in mm/s, "
            f"else re-acquire or supply unwrapped .npy velocity"
        )
    return fraction

