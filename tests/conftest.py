import os

# One BLAS / OpenMP / OpenCV thread per test process, set before numpy is imported: on a 2-core
# machine the libraries' default pools oversubscribe the cores and made the suite about 5x slower.
for _name in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS", "OPENCV_FOR_THREADS_NUM"):
    os.environ.setdefault(_name, "1")

import numpy as np  # noqa: E402
import pytest  # noqa: E402

from elastomap.stages import rect_benchmark as rect  # noqa: E402


@pytest.fixture(scope="session")
def small_rect():
    """The rect benchmark on the coarse h = 4 mesh (56 elements), 60 frames: fast, same physics."""
    return rect.simulate(4.0, n_frames=60)


@pytest.fixture(scope="session")
def small_problem(small_rect):
    return rect.identification_problem(small_rect, small_rect.U, small_rect.V)


def relative_error(estimate, truth):
    return np.abs(np.asarray(estimate) / np.asarray(truth) - 1)


def grid_wall_mesh() -> tuple[np.ndarray, np.ndarray]:
    """A rectangular 'wall' (x 8..40 mm, y 6..26 mm) meshed with 80 grid triangles: nodes (54, 2), triangles (80, 3)."""
    x, y = np.meshgrid(np.linspace(8.0, 40.0, 9), np.linspace(6.0, 26.0, 6))
    nodes = np.column_stack([x.ravel(), y.ravel()])
    i, j = np.meshgrid(np.arange(8), np.arange(5))
    n00 = (j * 9 + i).ravel()
    cells = np.column_stack([n00, n00 + 1, n00 + 10, n00 + 9])
    return nodes, np.vstack([cells[:, [0, 1, 2]], cells[:, [0, 2, 3]]])
