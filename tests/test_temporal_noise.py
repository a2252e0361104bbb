"""The tracking error's course in time (``stages.identify.temporal_noise``): white per frame or a random walk
from the reference, estimated from what the load courses leave, and the whitening that makes frames independent."""
import numpy as np
import pytest

from elastomap.stages.identify.temporal_noise import error_variances, whitening_in_time

RNG = np.random.default_rng(11)
COURSES = np.column_stack([np.linspace(0, 1, 12) ** 1.5, np.sin(np.linspace(0, np.pi, 12))])  # pressure, twitch


def motion(noise):
    """A linear wall's motion (each dof its own response to the two loads) plus ``noise`` (12, m)."""
    return COURSES @ RNG.normal(0, 2.0, (2, noise.shape[1])) + noise


def test_white_noise_and_a_random_walk_are_told_apart_and_their_variances_recovered():
    white = error_variances(motion(RNG.normal(0, 0.05, (12, 4000))), COURSES)
    assert white[0] == pytest.approx(0.05**2, rel=0.1) and white[1] < 0.05 * white[0] / 12
    walk = error_variances(motion(np.cumsum(RNG.normal(0, 0.02, (12, 4000)), axis=0)), COURSES)
    assert walk[1] == pytest.approx(0.02**2, rel=0.1) and walk[0] < 0.1 * walk[1]
    both = error_variances(motion(RNG.normal(0, 0.05, (12, 4000)) + np.cumsum(RNG.normal(0, 0.02, (12, 4000)), 0)),
                           COURSES)
    assert both == pytest.approx((0.05**2, 0.02**2), rel=0.15)


def test_the_whitened_frames_of_a_random_walk_err_independently_and_keep_the_model_linear():
    noise = np.cumsum(RNG.normal(0, 0.02, (12, 4000)), axis=0)
    M, record = whitening_in_time(motion(noise), COURSES)
    assert np.allclose(np.triu(M, 1), 0) and record["walk_share"] > 0.95
    covariance = (M @ noise) @ (M @ noise).T / noise.shape[1]
    off_diagonal = covariance - np.diag(np.diag(covariance))
    assert np.abs(off_diagonal).max() < 0.1 * np.diag(covariance).mean()  # before: correlation up to 0.96
    assert np.allclose(np.diag(covariance), np.diag(covariance).mean(), rtol=0.15)  # and of one size


def test_noise_free_data_and_too_few_frames_leave_the_frames_as_they_are():
    M, record = whitening_in_time(COURSES @ RNG.normal(size=(2, 50)), COURSES)
    assert np.array_equal(M, np.eye(12)) and record["temporal_error"].startswith("white")
    assert error_variances(RNG.normal(size=(3, 50)), COURSES[:3]) is None  # 3 frames, 2 courses: one dimension left
