"""The wall's noise level: what the loads' time courses leave unexplained, and how many nodes err together."""
import numpy as np
import pytest
from scipy.ndimage import gaussian_filter

from elastomap.stages.identify.problem import estimate_noise_std
from elastomap.stages.identify.static import correlated_count, load_shape_noise_std, load_shape_residual

RNG = np.random.default_rng(7)
NODES = np.stack(np.meshgrid(np.arange(0, 60, 3.0), np.arange(0, 60, 3.0)), -1).reshape(-1, 2)  # 400 nodes, 3 mm


def test_white_noise_on_a_load_shaped_motion_is_recovered_whatever_each_dof_amplitude():
    course = np.linspace(0, 1, 12) ** 1.5  # any pressure rise
    amplitude = RNG.normal(0, 2.0, 800)  # each dof its own response to the load (any moduli)
    series = course[:, None] * amplitude[None] + RNG.normal(0, 0.05, (12, 800))
    assert load_shape_noise_std(series, course) == pytest.approx(0.05, rel=0.05)
    assert load_shape_noise_std(series[:1], course[:1]) is None  # a frame per course: nothing left to see


def test_the_drift_of_integrated_velocity_noise_is_seen_where_4th_differences_miss_it():
    course = np.linspace(0, 1, 12)
    drift = np.cumsum(RNG.normal(0, 0.02, (12, 800)), axis=0)  # a random walk: velocity noise integrated
    series = course[:, None] * RNG.normal(0, 1.0, 800)[None] + drift
    truth = np.sqrt(np.mean(load_shape_residual(drift, course) ** 2) * 12 / 11)
    assert load_shape_noise_std(series, course) == pytest.approx(truth, rel=1e-6)
    # measured 2.3 times the 4th-difference estimate here (4.8 on the first cycle phantom's tracked motion)
    assert load_shape_noise_std(series, course) > 2 * estimate_noise_std(series)


def test_white_errors_count_once_and_errors_smooth_over_centimetres_count_many_nodes():
    white = RNG.normal(size=(10, 2 * len(NODES)))
    assert correlated_count(white, NODES) == pytest.approx(1.0, abs=0.1)
    field = gaussian_filter(RNG.normal(size=(10, 2, 20, 20)), (0, 0, 3, 3))  # correlated over about 9 mm
    smooth = np.moveaxis(field, 1, -1).reshape(10, -1)
    count = correlated_count(smooth, NODES)
    # Smoothing white noise with a Gaussian of 9 mm correlates it over pi (2 x 9^2) mm^2, about 57 nodes of 9 mm^2.
    assert 30 < count < 150, count
