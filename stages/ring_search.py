"""The best closed contour through a polar cost image: dynamic programming around the ring.

A contour about a centre is one radius per ray, r(theta). Given a cost per ray and candidate
radius, the contour of least total cost whose radius changes by at most ``max_step`` samples
between neighbouring rays is found exactly by dynamic programming along the angle. The ring
closes on itself: the programme runs over three turns and the middle turn is kept, so the
arbitrary starting ray has no say (its influence decays within a fraction of a turn).
"""
from __future__ import annotations

import numpy as np


def circular_path(cost: np.ndarray, max_step: int, step_cost: float = 0.0) -> np.ndarray:
    """Indices (A,) into the candidates of ``cost`` (A, J) (A rays, J candidate radii each, +inf where
    a candidate is not allowed), one per ray, minimising the summed cost plus ``step_cost`` times the
    squared change of index between neighbouring rays, which may change by at most ``max_step``."""
    cost = np.asarray(cost, dtype=np.float64)
    if cost.ndim != 2 or cost.shape[0] < 2 or cost.shape[1] < 1:
        raise ValueError(f"cost must have shape (rays >= 2, candidates >= 1), got {cost.shape}")
    if max_step < 0:
        raise ValueError(f"max_step must be >= 0, got {max_step}")
    rays, candidates = cost.shape
    turns = np.concatenate([cost, cost, cost])
    steps = np.arange(-max_step, max_step + 1)
    back = np.zeros(turns.shape, dtype=np.int64)
    total = turns[0].copy()
    padded = np.full(candidates + 2 * max_step, np.inf)
    # windows[j, s] views padded[j + s]: arriving at candidate j from candidate j + steps[s].
    windows = np.lib.stride_tricks.sliding_window_view(padded, 2 * max_step + 1)
    penalty = step_cost * steps**2
    index = np.arange(candidates)
    for a in range(1, len(turns)):
        padded[max_step:max_step + candidates] = total
        options = windows + penalty if step_cost else windows
        choice = np.argmin(options, axis=1)
        back[a] = index + steps[choice]
        total = turns[a] + options[index, choice]
    # A step off either end only ever wins where every option is infinite; clipped once, not per ray.
    np.clip(back, 0, candidates - 1, out=back)
    path = np.empty(len(turns), dtype=np.int64)
    path[-1] = int(np.argmin(total))
    for a in range(len(turns) - 1, 0, -1):
        path[a - 1] = back[a, path[a]]
    return path[rays:2 * rays]
