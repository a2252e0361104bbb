import os

# One BLAS / OpenMP / OpenCV thread per test process, set before numpy is imported: on a 2-core
# machine the libraries' default pools oversubscribe the cores and made the suite about 5x slower.
for _name in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS", "OPENCV_FOR_THREADS_NUM"):
    os.environ.setdefault(_name, "1")

import numpy as np  # noqa: E402
import pytest  # noqa: E402

from stages import rect_benchmark as rect  # noqa: E402


@pytest.fixture(scope="session")
def small_rect():
    """The rect benchmark on the coarse h = 4 mesh (56 elements), 60 frames: fast, same physics."""
    return rect.simulate(4.0, n_frames=60)


@pytest.fixture(scope="session")
def small_problem(small_rect):
    return rect.identification_problem(small_rect, small_rect.U, small_rect.V)


def relative_error(estimate, truth):
    return np.abs(np.asarray(estimate) / np.asarray(truth) - 1)
