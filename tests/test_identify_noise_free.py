"""Each identifier recovers the modulus from noise-free benchmark data (small mesh)."""
import numpy as np
import pytest

from elastomap.stages import rect_benchmark as rect
from elastomap.stages.identify import IdentifierSettings, identify
from tests.conftest import relative_error


def test_ls_recovers_every_element_to_1e_6(small_rect, small_problem):
    result = identify("ls", small_problem, IdentifierSettings())
    assert not result.diagnostics["diverged"]
    assert relative_error(result.E, small_rect.E).max() < 1e-6


@pytest.mark.xfail(strict=True, reason="without the model between frames the interpolated int U dt misses the "
                   "modes above the frame rate, so the Hermite quadrature stays above 1e-5 (the reason for the "
                   "default model quadrature)")
def test_ls_with_hermite_quadrature_recovers_every_element_to_1e_5(small_rect, small_problem):
    result = identify("ls", small_problem, IdentifierSettings(quadrature="hermite"))
    assert relative_error(result.E, small_rect.E).max() < 1e-5


def test_fsdi_recovers_every_element_to_1e_6(small_rect, small_problem):
    result = identify("fsdi", small_problem, IdentifierSettings())
    assert not result.diagnostics["diverged"]
    assert relative_error(result.E, small_rect.E).max() < 1e-6


@pytest.mark.parametrize("method", ["ekf", "npfsi"])
def test_filters_recover_region_means_within_1_percent(small_rect, small_problem, method):
    result = identify(method, small_problem, IdentifierSettings())
    assert not result.diagnostics["diverged"]
    regions, failed = rect.region_scores(result.E, small_rect.model.mesh)
    assert not failed
    for name, r in regions.items():
        assert abs(r["mean"] / r["true"] - 1) < 0.01, name
    assert result.history.shape[1] == small_rect.model.mesh.n_elements
    assert np.all(np.isfinite(result.std)) and np.all(result.std > 0)


def test_npfsi_from_a_far_initial_modulus_still_converges(small_rect, small_problem):
    result = identify("npfsi", small_problem, IdentifierSettings(theta0=35.0))
    regions, _ = rect.region_scores(result.E, small_rect.model.mesh)
    for name, r in regions.items():
        assert abs(r["mean"] / r["true"] - 1) < 0.02, name
