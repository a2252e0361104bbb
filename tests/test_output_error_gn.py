"""The dynamic output error at scale: the quasi-static Fisher preconditioner, the stochastic log determinant,
flexible conjugate gradients and the matrix-free MAP estimate against the dense path."""
import numpy as np
import pytest
import scipy.linalg as la
import scipy.sparse as sp
import scipy.sparse.linalg as spla

from elastomap.stages import rect_benchmark as rect
from elastomap.stages.identify import identify, ls_matrix_free
from elastomap.stages.identify.linalg import factor_positive_definite
from elastomap.stages.identify.log_determinant import log_det_ratio, prior_probes
from elastomap.stages.identify.ls_regularised import misfit_of, solve_map
from elastomap.stages.identify.output_error import output_error_normal_equations
from elastomap.stages.identify.output_error_dynamic import DynamicOutputError, noise_and_start
from elastomap.stages.identify.output_error_gn import flexible_conjugate_gradients, solve_map_matrix_free
from elastomap.stages.identify.priors import parameter_information
from elastomap.stages.identify.quasi_static_fisher import QuasiStaticFisher
from elastomap.stages.identify.settings import IdentifierSettings

SUBSTEPS = 4


@pytest.fixture(scope="module")
def noisy(small_rect):
    problem = rect.identification_problem(small_rect, *rect.noisy_measurements(small_rect, "gaussian", 30.0, 1))
    settings = IdentifierSettings(ls_residual="output", prior="tv", theta0=72.0, substeps=SUBSTEPS)
    sigma_u, sigma_v, x0 = noise_and_start(problem, settings)
    return problem, settings, (sigma_u, sigma_v, x0)


def test_the_quasi_static_fisher_is_the_static_response_of_every_frame(noisy):
    problem, _, (su, sv, x0) = noisy
    theta = rect.true_modulus(problem.model.mesh) * np.random.default_rng(0).uniform(0.9, 1.1, problem.n_elements)
    motion = DynamicOutputError(problem, theta, x0, su, sv, SUBSTEPS)
    fisher = QuasiStaticFisher(problem, theta, motion.U, motion.V, su, sv, energy_left=1e-14)
    f, model = problem.free, problem.model
    stiffness = model.stiffness(theta)[f][:, f].toarray()
    expected = np.zeros((problem.n_elements,) * 2)
    for k in range(1, problem.n_frames):  # frame by frame, dense: -K^-1 G(w) is the static tangent
        for measured, modelled, sigma in ((problem.U, motion.U, su), (problem.V, motion.V, sv)):
            w = measured[k].copy()
            w[f] = modelled[k]
            tangent = np.linalg.solve(stiffness, model.g_matrix(w)[f].toarray())
            expected += tangent.T @ tangent / sigma**2
    np.testing.assert_allclose(fisher.columns(np.eye(problem.n_elements)), expected, rtol=0,
                               atol=1e-6 * np.abs(expected).max())


def test_the_quasi_static_fisher_preconditions_the_dynamic_gauss_newton_system(noisy):
    problem, settings, (su, sv, x0) = noisy
    theta = rect.true_modulus(problem.model.mesh)
    F = output_error_normal_equations(problem, theta, x0, su, sv, SUBSTEPS)[0]
    motion = DynamicOutputError(problem, theta, x0, su, sv, SUBSTEPS)
    Fqs = QuasiStaticFisher(problem, theta, motion.U, motion.V, su, sv).columns(np.eye(problem.n_elements))
    Q = parameter_information(problem.model.mesh, settings, 100.0).toarray()
    rhs = motion.gradient()
    counts = {}
    for name, M in (("prior", Q), ("quasi-static", Q + Fqs)):
        count = [0]
        spla.cg(F + Q, rhs, rtol=1e-6, maxiter=500, M=la.inv(M), callback=lambda _: count.__setitem__(0, count[0] + 1))
        counts[name] = count[0]
    assert counts["quasi-static"] <= counts["prior"] / 2, counts


def test_prior_probes_have_the_inverse_prior_precision_as_covariance():
    mesh = rect.rect_mesh(4.0)
    Q = parameter_information(mesh, IdentifierSettings(prior="smooth", theta0=75.0), 300.0).tocsc()
    factor = factor_positive_definite(Q)
    assert not np.array_equal(factor.perm_c, np.arange(Q.shape[0]))  # a permuted factor, the case that matters
    probes = prior_probes(factor, Q.shape[0], 40000, 0)
    # In a Q-orthonormal basis X (X^T Q X = I) the probes' coefficients X^T Q w have the identity covariance.
    _, X = la.eigh(Q.toarray())
    X = X / np.sqrt(np.einsum("ij,ij->j", X, Q.toarray() @ X))
    coefficients = X.T @ (Q @ probes)
    np.testing.assert_allclose(np.mean(coefficients**2, axis=1), 1.0, atol=0.05)


def test_stochastic_lanczos_quadrature_matches_the_exact_log_determinant():
    rng = np.random.default_rng(1)
    n = 150
    basis = np.linalg.qr(rng.normal(size=(n, n)))[0]
    F = (basis * np.concatenate([10 ** rng.uniform(-2, 6, 30), 10 ** rng.uniform(-6, -1, n - 30)])) @ basis.T
    Q = sp.diags(rng.uniform(0.5, 2.0, n)) + sp.diags(np.full(n - 1, -0.2), 1) + sp.diags(np.full(n - 1, -0.2), -1)
    Q = Q.tocsc()
    exact = np.linalg.slogdet(Q.toarray() + F)[1] - np.linalg.slogdet(Q.toarray())[1]
    estimate, error = log_det_ratio(lambda V: F @ V, Q, factor_positive_definite(Q), probes=64)
    assert abs(estimate - exact) <= 3 * error
    assert error <= 0.05 * exact


def test_flexible_conjugate_gradients_solve_with_a_preconditioner_that_varies():
    rng = np.random.default_rng(2)
    n = 80
    A = rng.normal(size=(n, n))
    A = A @ A.T + n * np.eye(n)
    rhs = rng.normal(size=n)
    inverse = np.linalg.inv(A)
    # An inexact inverse that changes at every call, as the preconditioner's inner solve does.
    x, iterations = flexible_conjugate_gradients(lambda v: A @ v,
                                                 rhs, lambda r: inverse @ r * rng.uniform(0.7, 1.3), 1e-10)
    np.testing.assert_allclose(A @ x, rhs, atol=1e-8 * np.linalg.norm(rhs))
    assert iterations < n


def test_the_matrix_free_map_estimate_is_the_dense_one(noisy):
    problem, settings, _ = noisy
    start = np.full(problem.n_elements, settings.theta0)
    normal_equations, _ = misfit_of(problem, settings)
    dense = solve_map(normal_equations, problem, settings, 100.0, start, max_iterations=30, step_tolerance=1e-6)
    matrix_free = solve_map_matrix_free(problem, settings, 100.0, start, max_iterations=30, step_tolerance=1e-6)
    assert dense.converged and matrix_free.converged
    np.testing.assert_allclose(matrix_free.theta, dense.theta, rtol=2e-3)
    assert matrix_free.chi2 == pytest.approx(dense.chi2, rel=1e-5)


def test_the_matrix_free_path_recovers_the_regions_noise_free(monkeypatch):
    # The dense path's own test (test_priors), on 30 frames: the level, W by the evidence, TV, the partition's refit.
    short = rect.simulate(4.0, n_frames=30)
    monkeypatch.setattr(ls_matrix_free, "MATRIX_FREE_ABOVE", 0)
    reports = []
    result = identify("ls", rect.identification_problem(short, short.U, short.V),
                      IdentifierSettings(prior="tv", ls_residual="output", initial_state="rest"),
                      progress=lambda done, total: reports.append((done, total)))
    assert result.diagnostics["path"] == "matrix-free"
    assert [done for done, _ in reports] == list(range(1, len(reports) + 1)) and len(reports) >= 4
    assert all(total > done for done, total in reports)
    assert result.diagnostics["partition_regions"] == 3
    regions, failed = rect.region_scores(result.E, short.model.mesh)
    assert not failed
    for name, r in regions.items():
        assert abs(r["mean"] / r["true"] - 1) < 1e-4, name
    assert np.abs(result.E / short.E - 1).max() < 1e-3


def test_identify_takes_the_matrix_free_path_above_its_size_and_says_so(noisy, small_rect, monkeypatch):
    from elastomap.pipeline.bench import cell_record, format_table

    problem, _, _ = noisy
    # A given W: the evidence's path is the test above's.
    settings = IdentifierSettings(prior="tv", prior_weight=100.0, theta0=75.0, substeps=SUBSTEPS)
    dense = identify("ls", problem, IdentifierSettings(prior="tv", prior_weight=100.0, theta0=75.0, substeps=SUBSTEPS,
                                                       ls_residual="output"))
    assert "path" not in dense.diagnostics
    monkeypatch.setattr(ls_matrix_free, "MATRIX_FREE_ABOVE", 0)
    result = identify("npfsi", problem, settings)
    assert result.method == "npfsi"
    assert result.diagnostics["path"] == "matrix-free" and "npfsi" in result.diagnostics["path_reason"]
    assert result.diagnostics["level_kpa"] == pytest.approx(dense.diagnostics["level_kpa"], rel=1e-6)
    np.testing.assert_allclose(result.E, dense.E, rtol=2e-3)
    record = cell_record("npfsi", small_rect, result, 1.0, noise="gaussian", snr_db=30.0, seed=1, h=4.0, theta0=75.0,
                         options={"prior": "tv", "prior_weight": 100.0}, prior_weight=100.0)
    assert "path: matrix-free (npfsi with a spatial prior above" in format_table(record)


def test_methods_on_one_data_set_share_the_matrix_free_estimate(noisy, monkeypatch):
    import elastomap.stages.identify as identification

    problem, _, _ = noisy
    monkeypatch.setattr(ls_matrix_free, "MATRIX_FREE_ABOVE", 0)
    calls = []
    real = identification.identify_ls_matrix_free
    monkeypatch.setattr(identification, "identify_ls_matrix_free", lambda *a, **k: calls.append(1) or real(*a, **k))
    settings = IdentifierSettings(prior="tv", prior_weight=100.0, theta0=75.0, substeps=SUBSTEPS)
    prepared = identification.prepare_prior(problem, settings)
    ekf, npfsi = (identification.identify(m, problem, settings, prepared=prepared) for m in ("ekf", "npfsi"))
    assert len(calls) == 1
    assert (ekf.method, npfsi.method) == ("ekf", "npfsi") and "npfsi" in npfsi.diagnostics["path_reason"]
    np.testing.assert_array_equal(ekf.E, npfsi.E)


def test_the_matrix_free_rms_error_is_the_dense_one(monkeypatch):
    # At h = 2 (224 elements, 60 frames): the quasi-static information holds for elements small against the
    # wavelength, as where the path runs (on the h = 4 mesh its rms error is up to 1.4x the dense one).
    data = rect.simulate(2.0, n_frames=60)
    problem = rect.identification_problem(data, *rect.noisy_measurements(data, "gaussian", 30.0, 3))
    settings = IdentifierSettings(prior="tv", prior_weight=100.0, ls_residual="output")
    dense = identify("ls", problem, settings)
    monkeypatch.setattr(ls_matrix_free, "MATRIX_FREE_ABOVE", 0)
    matrix_free = identify("ls", problem, settings)
    ratio = matrix_free.std / dense.std
    # The quasi-static information with the constant field's exact correction, 64 samples (posterior_std).
    assert 0.85 <= np.median(ratio) <= 1.15, np.percentile(ratio, [5, 50, 95])
    assert np.percentile(ratio, 5) >= 0.7 and np.percentile(ratio, 95) <= 1.3, np.percentile(ratio, [5, 50, 95])
