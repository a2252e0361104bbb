"""The wall's output error at scale (``stages.identify.output_error_scale``) and its sparse Matérn prior
(``stages.identify.gmrf``): the adjoint gradient against finite differences and the dense tangent, the
Gauss-Newton products against the dense matrix, noise-free recovery, and the prior's variance and range."""
import numpy as np
import pytest
import scipy.sparse.linalg as spla
from scipy.special import kv

from elastomap.stages.fem.mesh import Mesh, annulus_mesh
from elastomap.stages.identify.gmrf import matern_precision
from elastomap.stages.identify.output_error_scale import Linearisation, identify_static_output_gn
from elastomap.stages.identify.static import StaticModel, measured_rows, pressure_problem
from elastomap.stages.wall_settings import WallSettings
from tests.test_identify_static import PRESSURE, pressurised_ring


@pytest.fixture(scope="module")
def ring():
    return pressurised_ring(1)


def test_the_adjoint_gradient_equals_finite_differences_and_the_dense_tangent(ring):
    model, E, _, U = ring
    rng = np.random.default_rng(1)
    noisy = U + 0.002 * rng.normal(size=U.shape)
    problem = pressure_problem(model, noisy, PRESSURE)
    y, r = measured_rows(problem), 1.0 / 0.002**2
    theta = 75.0 * (1 + 0.3 * rng.random(model.mesh.n_elements))
    state = Linearisation(problem, theta, y, r)
    gradient = state.gradient()  # r sum H^T (y - h) = -(1/2) d chi^2 / d theta
    dense = sum(r * H.T @ (y[k] - h) for k in problem.frames for h, H in [StaticModel(problem, theta).predict(k)])
    np.testing.assert_allclose(gradient, dense, rtol=1e-9, atol=1e-9 * np.abs(dense).max())
    # Central differences of chi^2 along random directions, Richardson-extrapolated (error O(h^4)).
    def central(v, h):
        plus, minus = (Linearisation(problem, theta + s * h * v, y, r).chi2 for s in (1, -1))
        return -(plus - minus) / (4 * h)

    for _ in range(3):
        v = rng.normal(size=theta.shape)
        fd = (4 * central(v, 0.05) - central(v, 0.1)) / 3  # smaller steps drown in round-off
        assert abs(fd - gradient @ v) <= 1e-7 * np.linalg.norm(gradient) * np.linalg.norm(v)  # relative to |g| |v|


def test_the_gauss_newton_products_equal_the_dense_matrix(ring):
    model, E, _, U = ring
    problem = pressure_problem(model, U, PRESSURE)
    y, r = measured_rows(problem), 2.0
    theta = E * 1.1
    state = Linearisation(problem, theta, y, r)
    solver = StaticModel(problem, theta)
    F = sum(r * H.T @ H for k in problem.frames for _, H in [solver.predict(k)])
    v = np.random.default_rng(2).normal(size=theta.shape)
    np.testing.assert_allclose(state.normal(v), F @ v, rtol=1e-9, atol=1e-9 * np.abs(F @ v).max())
    # The tangent itself, frame by frame.
    tangent = state.tangent(v)
    for i, k in enumerate(problem.frames):
        np.testing.assert_allclose(tangent[:, i], solver.predict(k)[1] @ v, rtol=1e-9, atol=1e-12)


def test_noise_free_motion_gives_back_the_moduli(ring):
    model, E, infarct, U = ring
    problem = pressure_problem(model, U, PRESSURE)
    settings = WallSettings(theta0=75.0, prior_std=1.0, prior_length=6.0, model_error=0.0, bounds=(0.05, 20.0),
                            max_iterations=30)
    result = identify_static_output_gn(problem, settings)
    assert not result.diagnostics["diverged"]
    # Noise-free, the data dominate a weak prior: every element within 5 %, the two regions within 1 %.
    assert np.max(np.abs(result.E / E - 1)) < 0.05, np.max(np.abs(result.E / E - 1))
    assert np.median(result.E[infarct]) == pytest.approx(225.0, rel=0.01)
    assert np.median(result.E[~infarct]) == pytest.approx(75.0, rel=0.01)


def test_the_matern_prior_has_the_asked_variance_and_falls_to_the_gaussian_kernels_level_at_its_range():
    base = annulus_mesh(40.0, 90.0, 25, 200, center=(0.0, 0.0))  # a wide band: an interior far from the edges
    mesh = Mesh(base.nodes, base.elements, {"endo": base.boundary["inner"], "epi": base.boundary["outer"]})
    Q = matern_precision(mesh, 6.0, 2.0, normalise=False)
    covariance_of = spla.splu(Q.tocsc())
    centroids = mesh.centroids()
    r = np.hypot(*centroids.T)
    middle = np.flatnonzero(np.abs(r - 65.0) < 1.0)[0]
    e = np.zeros(mesh.n_elements)
    e[middle] = 1.0
    column = covariance_of.solve(e)
    assert column[middle] == pytest.approx(4.0, rel=0.2)  # the interior variance, std 2
    d = np.linalg.norm(centroids - centroids[middle], axis=1)
    kappa = np.sqrt(8.0) / 12.0
    for distance in (3.0, 6.0, 12.0):
        near = np.abs(d - distance) < 0.6
        matern = kappa * distance * kv(1, kappa * distance)
        assert np.median(column[near]) / column[middle] == pytest.approx(matern, abs=0.06), distance
    assert kappa * 12.0 * kv(1, kappa * 12.0) == pytest.approx(np.exp(-2), abs=0.01)  # rho = 2 length
    # Normalised, the mean variance over the elements is the one asked (up to the probes' scatter).
    small = pressurised_ring(1)[0].mesh
    Qn = matern_precision(small, 6.0, 2.0)
    variances = np.diag(np.linalg.inv(Qn.toarray()))
    assert variances.mean() == pytest.approx(4.0, rel=0.15)



def test_the_wall_runs_matrix_free_above_the_size_where_the_dense_paths_are_slow(ring, monkeypatch):
    from elastomap.stages.identify import wall

    model, E, _, U = ring
    problem = pressure_problem(model, U, PRESSURE)
    settings = WallSettings(theta0=75.0, ls_residual="output", max_iterations=3)
    assert "solver" not in wall.identify_wall_problem("ls", problem, settings).diagnostics  # 192 elements: dense
    monkeypatch.setattr(wall, "SCALE_ELEMENTS", 100)
    assert wall.identify_wall_problem("ls", problem, settings).diagnostics["solver"] == "gauss-newton-krylov"
    assert wall.identify_wall_problem("npfsi", problem, settings).diagnostics["solver"] == "matrix-free filter"
    assert wall.identify_wall_problem("ekf", problem, settings).diagnostics["solver"] == "matrix-free filter"
    # Settings the matrix-free filter does not follow keep the dense one.
    iterated = WallSettings(theta0=75.0, update_iterations=2)
    assert "solver" not in wall.identify_wall_problem("npfsi", problem, iterated).diagnostics


@pytest.mark.parametrize("method", ["npfsi", "ekf"])
def test_the_matrix_free_filter_with_a_linearisation_per_frame_is_the_dense_filter(ring, monkeypatch, method):
    """A second implementation: with every frame's information kept at its own estimate (growth 1) the
    matrix-free update is the dense information filter's (``static._filter``) on the same prior."""
    from elastomap.stages.identify import static
    from elastomap.stages.identify.output_error_scale import identify_static_filter_matrix_free

    model, E, _, U = ring
    noisy = U + 0.003 * np.random.default_rng(7).normal(size=U.shape)
    problem = pressure_problem(model, noisy, PRESSURE)
    settings = WallSettings(theta0=75.0, prior_length=6.0)
    Q = matern_precision(model.mesh, 6.0, settings.prior_std * settings.theta0)
    monkeypatch.setattr(static, "spatial_prior_precision",
                        lambda c, length, nugget=0.05: Q.toarray() * (settings.prior_std * settings.theta0) ** 2)
    monkeypatch.setattr("elastomap.stages.identify.output_error_scale.FILTER_CG_TOLERANCE", 1e-10)
    dense = static.identify_static(method, problem, settings)
    free = identify_static_filter_matrix_free(method, problem, settings, prior=Q, growth=1)
    np.testing.assert_allclose(free.history, dense.history, rtol=1e-6)


@pytest.mark.parametrize("method", ["npfsi", "ekf"])
def test_the_matrix_free_filters_rms_error_is_the_dense_one_at_its_estimate(ring, method):
    """The sampled rms error (64 draws: its own error about 9 %) against priors.error_std of the dense matrices:
    the information Q + g r sum_k H_k^T H_k with every frame's dense tangent at the filter's estimate."""
    import scipy.linalg as la

    from elastomap.stages.identify.output_error_scale import identify_static_filter_matrix_free, sparse_prior
    from elastomap.stages.identify.priors import error_std
    from elastomap.stages.identify.static import displacement_noise_std

    model, E, _, U = ring
    noisy = U + 0.003 * np.random.default_rng(7).normal(size=U.shape)
    problem = pressure_problem(model, noisy, PRESSURE)
    settings = WallSettings(theta0=75.0, prior_length=6.0)
    free = identify_static_filter_matrix_free(method, problem, settings)
    Q = sparse_prior(problem, settings).toarray()
    gain = 1.0 - settings.error_weight / settings.gamma**2 if method == "npfsi" else 1.0
    r = 1.0 / (displacement_noise_std(problem, settings) ** 2 * (1.0 + settings.process_std**2))
    solver = StaticModel(problem, free.E)
    information = Q + gain * r * sum(H.T @ H for k in problem.frames for _, H in [solver.predict(k)])
    dense = error_std(la.inv(information), Q, free.E - settings.theta0)
    ratio = free.std / dense  # measured 5th / 50th / 95th percentile 0.90 / 1.00 / 1.12 (both filters)
    assert np.median(ratio) == pytest.approx(1.0, abs=0.04)
    assert 0.8 < np.percentile(ratio, 5) and np.percentile(ratio, 95) < 1.2


def test_the_gauss_newton_krylov_ls_reports_the_dense_output_errors_rms_error(ring, monkeypatch):
    from elastomap.stages.identify import static

    model, E, _, U = ring
    noisy = U + 0.003 * np.random.default_rng(7).normal(size=U.shape)
    problem = pressure_problem(model, noisy, PRESSURE)
    settings = WallSettings(theta0=75.0, prior_length=6.0, ls_residual="output")
    Q = matern_precision(model.mesh, 6.0, settings.prior_std * settings.theta0)
    monkeypatch.setattr(static, "spatial_prior_precision",
                        lambda c, length, nugget=0.05: Q.toarray() * (settings.prior_std * settings.theta0) ** 2)
    dense, free = static.identify_static("ls", problem, settings), identify_static_output_gn(problem, settings, prior=Q)
    assert np.abs(free.E - dense.E).max() < 1e-2  # the same MAP estimate (measured 6e-4 kPa apart)
    ratio = free.std / dense.std  # measured 0.88 / 1.00 / 1.13
    assert np.median(ratio) == pytest.approx(1.0, abs=0.04)
    assert 0.8 < np.percentile(ratio, 5) and np.percentile(ratio, 95) < 1.2


def test_block_conjugate_gradients_solve_every_column_to_its_tolerance(ring):
    from elastomap.stages.identify.output_error_scale import block_conjugate_gradients

    Q = matern_precision(ring[0].mesh, 6.0, 37.5).tocsc()
    rhs = np.random.default_rng(3).normal(size=(Q.shape[0], 5)) * np.array([1.0, 1e-3, 1e3, 1.0, 1.0])
    X, iterations = block_conjugate_gradients(lambda V: Q @ V, rhs, lambda V: V / Q.diagonal()[:, None], 1e-8)
    assert 0 < iterations < 300
    exact = spla.spsolve(Q, rhs)
    assert np.all(np.linalg.norm(Q @ X - rhs, axis=0) <= 1e-8 * np.linalg.norm(rhs, axis=0) * 1.0001)
    assert np.all(np.linalg.norm(X - exact, axis=0) <= 1e-5 * np.linalg.norm(exact, axis=0))  # columns 1e-3..1e3 alike


def test_the_blocked_matrix_free_filter_finds_the_infarct_as_the_dense_filter_does(ring):
    from elastomap.stages.identify.output_error_scale import frame_blocks, identify_static_filter_matrix_free
    from elastomap.stages.identify.static import identify_static
    from elastomap.stages.report import roc_auc

    assert [list(b) for b in frame_blocks(7)] == [[0], [1, 2], [3, 4, 5, 6]]
    model, E, infarct, U = ring
    problem, settings = pressure_problem(model, U, PRESSURE), WallSettings(theta0=75.0, prior_length=6.0)
    free, dense = (identify_static_filter_matrix_free("npfsi", problem, settings),
                   identify_static("npfsi", problem, settings))
    ratio = [np.median(r.E[infarct]) / np.median(r.E[~infarct]) for r in (free, dense)]
    # One pass over four frames leaves both filters short of the true 3 (2.21 and 2.14), by the same amount.
    assert roc_auc(free.E, infarct) > 0.99 and roc_auc(dense.E, infarct) > 0.99
    assert ratio[0] == pytest.approx(ratio[1], abs=0.2) and ratio[0] > 2.0


def test_the_batched_gauss_newton_columns_equal_the_products_one_by_one(ring):
    model, E, _, U = ring
    problem = pressure_problem(model, U, PRESSURE)
    state = Linearisation(problem, E * 0.9, measured_rows(problem), 3.0)
    V = np.random.default_rng(4).normal(size=(model.mesh.n_elements, 3))
    expected = np.column_stack([state.normal(V[:, j]) for j in range(3)])
    np.testing.assert_allclose(3.0 * state.normal_columns(V), expected, rtol=1e-10, atol=1e-10 * np.abs(expected).max())


def test_the_data_preconditioner_is_the_exact_inverse_when_the_data_have_low_rank(ring):
    from elastomap.stages.identify.linalg import DataPreconditioner, factor_positive_definite

    model = ring[0]
    Q = matern_precision(model.mesh, 6.0, 37.5)
    rng = np.random.default_rng(5)
    A = rng.normal(size=(model.mesh.n_elements, 6)) * 0.05  # generalised eigenvalues ~1e2: well conditioned
    data = DataPreconditioner(lambda V: A @ (A.T @ V), Q, factor_positive_definite(Q), rank=12)
    v = rng.normal(size=model.mesh.n_elements)
    for c in (1.0, 7.0):
        x = data.solve(v, c)
        np.testing.assert_allclose(c * (Q @ x) + A @ (A.T @ x), v, rtol=1e-10, atol=1e-10 * np.abs(v).max())


def test_the_data_preconditioner_cuts_the_filters_iterations_and_keeps_its_estimate(ring, monkeypatch):
    from elastomap.stages.identify.output_error_scale import identify_static_filter_matrix_free

    # The ring's four frames never reach the shipped threshold: built after the first frame here; each frame
    # solved tightly, so that the two preconditioners' solutions are the same filter's.
    monkeypatch.setattr("elastomap.stages.identify.output_error_scale.REBUILD_AFTER_ITERATIONS", 2)
    monkeypatch.setattr("elastomap.stages.identify.output_error_scale.FILTER_CG_TOLERANCE", 1e-6)
    model, E, _, U = ring
    noisy = U + 0.002 * np.random.default_rng(8).normal(size=U.shape)
    problem = pressure_problem(model, noisy, PRESSURE)
    settings = WallSettings(theta0=75.0, prior_length=6.0)
    plain = identify_static_filter_matrix_free("npfsi", problem, settings, precondition=False)
    fast = identify_static_filter_matrix_free("npfsi", problem, settings)
    assert fast.diagnostics["preconditioner_builds"] >= 1
    assert sum(fast.diagnostics["cg_iterations"]) < 0.5 * sum(plain.diagnostics["cg_iterations"])
    assert np.abs(fast.E - plain.E).max() < 1e-4 * np.abs(plain.E - 75.0).max()
