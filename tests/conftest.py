import numpy as np
import pytest

from stages import rect_benchmark as rect


@pytest.fixture(scope="session")
def small_rect():
    """The rect benchmark on the coarse h = 4 mesh (56 elements), 60 frames: fast, same physics."""
    return rect.simulate(4.0, n_frames=60)


@pytest.fixture(scope="session")
def small_problem(small_rect):
    return rect.identification_problem(small_rect, small_rect.U, small_rect.V)


def relative_error(estimate, truth):
    return np.abs(np.asarray(estimate) / np.asarray(truth) - 1)
