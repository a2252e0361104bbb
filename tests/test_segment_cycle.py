"""The segmenter's closed-contour search, its smoothing over the cycle, and its settings file table.

The contour search is checked against exhaustive enumeration (every closed path of a small
problem), and on costs whose optimum is known by construction.
"""
import itertools

import numpy as np
import pytest

from elastomap.pipeline.config import RUN_DEFAULTS, dump_toml, load_config, merge_settings
from elastomap.stages.ring_search import circular_path
from elastomap.stages.segment import SegmentSettings, cycle_smoothed


def brute_force(cost, max_step, step_cost):
    best, best_path = np.inf, None
    rays, candidates = cost.shape
    for path in itertools.product(range(candidates), repeat=rays):
        steps = np.diff(np.append(path, path[0]))
        if np.abs(steps).max() > max_step:
            continue
        total = cost[np.arange(rays), path].sum() + step_cost * (steps**2).sum()
        if total < best:
            best, best_path = total, np.array(path)
    return best, best_path


@pytest.mark.parametrize("seed", range(5))
def test_the_closed_path_is_the_cheapest_of_all_closed_paths(seed):
    rng = np.random.default_rng(seed)
    cost = rng.random((6, 5))
    best, _ = brute_force(cost, max_step=1, step_cost=0.1)
    path = circular_path(cost, max_step=1, step_cost=0.1)
    steps = np.diff(np.append(path, path[0]))
    total = cost[np.arange(6), path].sum() + 0.1 * (steps**2).sum()
    assert np.abs(steps).max() <= 1
    assert total == pytest.approx(best, abs=1e-12)


def test_a_smooth_ring_is_followed_and_a_far_outlier_ignored():
    angles = np.linspace(0, 2 * np.pi, 120, endpoint=False)
    target = np.round(20 + 4 * np.sin(2 * angles)).astype(int)  # changes by at most 1 per ray
    candidates = np.arange(40)
    cost = np.minimum(np.abs(candidates[None] - target[:, None]), 3.0)
    cost[30] = np.minimum(np.abs(candidates - 35), 3.0)  # one ray's evidence points 14 samples out
    path = circular_path(cost, max_step=1)
    assert np.array_equal(np.delete(path, 30), np.delete(target, 30))
    assert abs(path[30] - target[30]) <= 1


def test_a_contour_that_jumps_in_one_frame_is_smoothed_and_motion_is_kept():
    frames = np.arange(20)
    radius = 20 + 3 * np.cos(2 * np.pi * frames / 20)  # one contraction per cycle
    r_endo = np.repeat(radius[:, None], 180, axis=1)
    r_epi = r_endo + 8.0
    jumped_endo, jumped_epi = r_endo.copy(), r_epi.copy()
    jumped_endo[7] += 5.0
    jumped_epi[7] += 9.0
    endo, epi = cycle_smoothed(jumped_endo, jumped_epi)
    # A three-frame median keeps a smooth contraction to within its change over one frame.
    step = np.abs(np.diff(radius)).max()
    assert np.abs(endo - r_endo).max() <= step + 1e-9
    assert np.abs((epi - endo) - 8.0).max() < 1e-9


def test_segmentation_settings_come_from_a_segment_table(tmp_path):
    path = tmp_path / "run.toml"
    path.write_text('[run]\nmethod = "ekf"\n\n[segment]\nstack-offset-mm = 15\nepicardium = "threshold"\n'
                    'level-passes = 2\nplausible-thickness = [0.4, 1.8]\n')
    settings = merge_settings(RUN_DEFAULTS, load_config(path), {})
    assert settings["segment"] == {"stack_offset_mm": 15.0, "epicardium": "threshold", "level_passes": 2,
                                   "plausible_thickness": (0.4, 1.8)}
    assert SegmentSettings(**settings["segment"]).level_passes == 2
    again = tmp_path / "again.toml"
    again.write_text(dump_toml(settings))
    assert merge_settings(RUN_DEFAULTS, load_config(again), {}) == settings
    assert RUN_DEFAULTS["segment"] == {}


@pytest.mark.parametrize("table, words", [
    ("stack-ofset-mm = 15", ["stack-ofset-mm", "did you mean 'stack_offset_mm'"]),
    ("min-thickness-mm = 30", ["[segment]", "min_thickness_mm"]),
    ('epicardium = "guess"', ["[segment]", "epicardium"]),
    ("level-passes = 1.5", ["segment.level-passes", "an integer"]),
    ("plausible-thickness = 1.6", ["segment.plausible-thickness", "a list of 2 numbers"]),
])
def test_a_wrong_segment_table_says_what_to_fix(tmp_path, table, words):
    path = tmp_path / "run.toml"
    path.write_text(f"[segment]\n{table}\n")
    with pytest.raises(ValueError) as error:
        load_config(path)
    assert all(word in str(error.value) for word in words), str(error.value)
