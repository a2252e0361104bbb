"""The dynamic output error's tangent and adjoint sweeps (``output_error_dynamic``) against finite
differences of the forward run, against each other, and against the dense modal normal equations."""
import numpy as np
import pytest

from elastomap.stages import rect_benchmark as rect
from elastomap.stages.identify.output_error import output_error_normal_equations
from elastomap.stages.identify.output_error_dynamic import DynamicOutputError, noise_and_start
from elastomap.stages.identify.settings import IdentifierSettings

SUBSTEPS = 4


@pytest.fixture(scope="module")
def setup(small_rect):
    problem = rect.identification_problem(small_rect, *rect.noisy_measurements(small_rect, "gaussian", 30.0, 2))
    sigma_u, sigma_v, x0 = noise_and_start(problem, IdentifierSettings(ls_residual="output"))
    theta = small_rect.E * np.random.default_rng(3).uniform(0.8, 1.2, problem.n_elements)
    return problem, theta, x0, sigma_u, sigma_v


def test_the_tangent_is_the_derivative_of_the_forward_run(setup):
    problem, theta, x0, su, sv = setup
    direction = np.random.default_rng(5).normal(size=problem.n_elements) * theta
    model = DynamicOutputError(problem, theta, x0, su, sv, SUBSTEPS)
    du, dv = model.tangent(direction)
    step = 1e-5  # relative: the central difference's O(step^2) error is then below 1e-8 over the 60 frames
    plus = DynamicOutputError(problem, theta + step * direction, x0, su, sv, SUBSTEPS)
    minus = DynamicOutputError(problem, theta - step * direction, x0, su, sv, SUBSTEPS)
    fd_u = (plus.U[1:] - minus.U[1:]) / (2 * step)
    fd_v = (plus.V[1:] - minus.V[1:]) / (2 * step)
    assert np.linalg.norm(du - fd_u) <= 1e-7 * np.linalg.norm(fd_u)
    assert np.linalg.norm(dv - fd_v) <= 1e-7 * np.linalg.norm(fd_v)


def test_the_adjoint_is_the_transpose_of_the_tangent(setup):
    problem, theta, x0, su, sv = setup
    rng = np.random.default_rng(6)
    model = DynamicOutputError(problem, theta, x0, su, sv, SUBSTEPS)
    direction = rng.normal(size=problem.n_elements)
    wu, wv = rng.normal(size=model.residual_u.shape), rng.normal(size=model.residual_v.shape)
    du, dv = model.tangent(direction)
    left = float(np.sum(wu * du) + np.sum(wv * dv))
    right = float(model.adjoint(wu, wv) @ direction)
    assert abs(left - right) <= 1e-10 * abs(left)


def test_gradient_and_gauss_newton_products_equal_the_dense_modal_normal_equations(setup):
    problem, theta, x0, su, sv = setup
    F, g, chi2 = output_error_normal_equations(problem, theta, x0, su, sv, SUBSTEPS)
    model = DynamicOutputError(problem, theta, x0, su, sv, SUBSTEPS)
    assert model.chi2 == pytest.approx(chi2, rel=1e-10)
    np.testing.assert_allclose(model.gradient(), g, rtol=0, atol=1e-7 * np.abs(g).max())
    # The chi^2 gradient by central differences: -2 g.
    direction = np.random.default_rng(8).normal(size=problem.n_elements)
    step = 1e-4
    plus = DynamicOutputError(problem, theta + step * direction, x0, su, sv, SUBSTEPS).chi2
    minus = DynamicOutputError(problem, theta - step * direction, x0, su, sv, SUBSTEPS).chi2
    assert (plus - minus) / (2 * step) == pytest.approx(-2 * model.gradient() @ direction, rel=1e-7)
    np.testing.assert_allclose(model.gauss_newton_product(direction), F @ direction, rtol=0,
                               atol=1e-7 * np.abs(F @ direction).max())


def test_a_misfit_only_run_refuses_the_sweeps(setup):
    problem, theta, x0, su, sv = setup
    full = DynamicOutputError(problem, theta, x0, su, sv, SUBSTEPS)
    misfit_only = DynamicOutputError(problem, theta, x0, su, sv, SUBSTEPS, sweeps=False)
    assert misfit_only.chi2 == full.chi2
    with pytest.raises(ValueError, match="sweeps=False"):
        misfit_only.gradient()
