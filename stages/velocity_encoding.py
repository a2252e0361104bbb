"""Phase-contrast velocity as image grey values (SPEC section 4): 0 = -VENC, full scale = +VENC, linear.

The study format's codec, used by the phantom writer and the study reader alike.
"""
from __future__ import annotations

import math

import numpy as np

PNG_FULL_SCALE = {np.dtype(np.uint8): 255, np.dtype(np.uint16): 65535}


def _positive(name: str, value) -> None:
    if not (isinstance(value, (int, float, np.number)) and math.isfinite(value) and value > 0):
        raise ValueError(f"{name} must be a finite positive number, got {value!r}")


def encode_velocity_png(velocity: np.ndarray, venc: float) -> np.ndarray:
    """Velocity as 16-bit image values: 0 = -VENC, 65535 = +VENC, linear (SPEC section 4).

    Parameters
    ----------
    velocity : ndarray, any shape
        mm/s; values beyond +-VENC are clipped.
    venc : float
        mm/s, > 0.

    Returns
    -------
    ndarray of uint16, same shape
    """
    _positive("venc", venc)
    velocity = np.asarray(velocity, dtype=np.float64)
    if not np.all(np.isfinite(velocity)):
        raise ValueError("velocity must be finite to encode")
    scaled = (velocity + venc) / (2.0 * venc) * 65535.0
    return np.clip(np.rint(scaled), 0, 65535).astype(np.uint16)


def decode_velocity_png(images: np.ndarray, venc: float, *, full_scale: float | None = None) -> np.ndarray:
    """Image values to velocity in mm/s: 0 = -VENC, full scale = +VENC, linear.

    Parameters
    ----------
    images : ndarray, any shape
        Grey values; uint8 (full scale 255) or uint16 (65535).
    venc : float
        mm/s, > 0.
    full_scale : float, optional
        The value that means +VENC; default from the dtype (65535 for non-uint8 input).

    Returns
    -------
    ndarray of float64, same shape, mm/s
    """
    _positive("venc", venc)
    images = np.asarray(images)
    if full_scale is None:
        full_scale = PNG_FULL_SCALE.get(images.dtype, 65535)
    _positive("full_scale", full_scale)
    return images.astype(np.float64) / float(full_scale) * 2.0 * venc - venc

