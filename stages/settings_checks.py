"""The checks both identifier families' settings share (``identify.settings.IdentifierSettings``, the
dynamic one, and ``wall_settings.WallSettings``, the quasi-static one): each raises ValueError naming
the setting. Plain Python, light to import."""
from __future__ import annotations

import math


def check_shared_settings(s) -> None:
    """theta0, gamma, measurement_std, process_std, prior_std, error_weight, q_form, passes and bounds of ``s``."""
    if not (math.isfinite(s.theta0) and s.theta0 > 0):
        raise ValueError(f"theta0 must be a positive modulus in kPa, got {s.theta0}")
    if not s.gamma > 1:
        raise ValueError(f"gamma must exceed its bound gamma* = 1, got {s.gamma}")
    if s.measurement_std is not None and (len(s.measurement_std) != 2 or min(s.measurement_std) <= 0):
        raise ValueError("measurement_std must be two positive numbers (displacement, velocity)")
    if not s.process_std >= 0:
        raise ValueError(f"process_std must be >= 0, got {s.process_std}")
    for name in ("prior_std", "error_weight"):
        if not getattr(s, name) > 0:
            raise ValueError(f"{name} must be > 0, got {getattr(s, name)}")
    if s.q_form not in ("information", "fixed"):
        raise ValueError(f"q_form must be 'information' or 'fixed', got {s.q_form!r}")
    if s.q_form == "information" and s.error_weight >= s.gamma**2:
        raise ValueError(f"gamma = {s.gamma} is at or below its bound sqrt(error_weight) = {s.error_weight ** 0.5:g}")
    if s.passes is not None and (int(s.passes) != s.passes or s.passes < 1):
        raise ValueError(f"passes must be a positive integer, got {s.passes}")
    lo, hi = s.bounds
    if not 0 < lo < 1 < hi:
        raise ValueError(f"bounds must satisfy 0 < low < 1 < high (relative to theta0), got {s.bounds}")
