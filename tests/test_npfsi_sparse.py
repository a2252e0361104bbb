"""The sparse NPFSI (``npfsi_sparse``) equals the dense information form of ``npfsi``."""
import dataclasses
import warnings

import numpy as np
import pytest
import scipy.sparse as sp

from elastomap.stages import rect_benchmark as rect
from elastomap.stages.identify import IdentifierSettings, identify
from elastomap.stages.identify.linalg import ExistenceError, factor_positive_definite
from elastomap.stages.identify.npfsi import identify_npfsi
from elastomap.stages.identify.npfsi_sparse import (
    DENSE_WARNING_STATE,
    DensePathWarning,
    IncidencePattern,
    choose_path,
    identify_npfsi_sparse,
    inverse_diagonal,
)
from elastomap.stages.identify.problem import DiscreteForm

MEASURED = IdentifierSettings(npfsi_regressor="measured")


@pytest.fixture(scope="module")
def rect_30db():
    """``bench rect`` at h = 2 (224 elements), 30 dB Gaussian noise, seed 0; the first 60 frames
    (the dense reference costs ~0.05 s a frame; the full 200 frames agree as well, see README)."""
    data = rect.simulate(2.0, n_frames=60)
    U, V = rect.noisy_measurements(data, "gaussian", 30.0, 0)
    return rect.identification_problem(data, U, V)


def dense(settings):
    return dataclasses.replace(settings, npfsi_path="dense")


def relative(a, b):
    return np.max(np.abs(a - b) / np.abs(b))


@pytest.mark.parametrize("q_form, error_weight, process_std", [("information", 1.0, 0.1), ("fixed", 1e-3, 0.1), ("information", 1.0, 0.0)])
def test_sparse_npfsi_gives_the_dense_estimates_history_and_std_to_1e_8(rect_30db, q_form, error_weight, process_std):
    # "fixed" with a weight small enough that the existence condition holds throughout;
    # process_std = 0: no state disturbance, the prediction without its Schur complement.
    settings = dataclasses.replace(MEASURED, q_form=q_form, error_weight=error_weight, process_std=process_std)
    reference = identify_npfsi(rect_30db, dense(settings))
    result = identify_npfsi(rect_30db, settings)
    assert result.diagnostics["path"] == "sparse" and reference.diagnostics["path"] == "dense"
    assert not result.diagnostics["diverged"] and not reference.diagnostics["diverged"]
    for key in ("at_bounds", "negative_updates", "noise_std"):
        assert result.diagnostics[key] == reference.diagnostics.get(key, result.diagnostics[key]), key
    assert result.history.shape == reference.history.shape == (rect_30db.n_frames, rect_30db.n_elements)
    assert relative(result.E, reference.E) < 1e-8
    assert relative(result.history, reference.history) < 1e-8
    assert relative(result.posterior_std, reference.posterior_std) < 1e-7


@pytest.mark.slow
@pytest.mark.parametrize("prior", ["smooth", "tv"])
def test_sparse_npfsi_keeps_the_spatial_prior_and_equals_the_dense_one(rect_30db, prior):
    """The graph-Laplacian and TV priors enter Sigma(0) sparse; TV's IRLS passes as on the dense path."""
    settings = dataclasses.replace(MEASURED, prior=prior, prior_weight=100.0)
    assert choose_path(settings) == "sparse"
    reference = identify_npfsi(rect_30db, dense(settings))
    result = identify_npfsi(rect_30db, settings)
    assert result.diagnostics["path"] == "sparse" and result.diagnostics["prior_weight"] == 100.0
    assert result.history.shape == reference.history.shape
    assert relative(result.E, reference.E) < 1e-8
    assert relative(result.history, reference.history) < 1e-8
    assert relative(result.posterior_std, reference.posterior_std) < 1e-7


def test_sparse_npfsi_restarts_each_pass_as_the_dense_one(small_problem):
    settings = dataclasses.replace(MEASURED, passes=2)
    reference = identify_npfsi(small_problem, dense(settings))
    result = identify_npfsi(small_problem, settings)
    assert result.history.shape == reference.history.shape == (2 * small_problem.n_frames, small_problem.n_elements)
    assert relative(result.history, reference.history) < 1e-8


def test_sparse_npfsi_reports_the_failed_existence_condition_at_the_dense_frame(rect_30db):
    # A fixed weight of gamma^-2 Q0 per frame outruns the information the data bring by frame 8.
    settings = dataclasses.replace(MEASURED, q_form="fixed", error_weight=1.0)
    reference = identify_npfsi(rect_30db, dense(settings))
    result = identify_npfsi(rect_30db, settings)
    assert reference.diagnostics["diverged"] and "existence condition" in reference.diagnostics["reason"]
    assert result.diagnostics["diverged"] and result.diagnostics["reason"] == reference.diagnostics["reason"]
    assert result.history.shape == reference.history.shape and len(result.history) > 1
    assert relative(result.history, reference.history) < 1e-8
    assert result.std is None and reference.std is None and reference.posterior_std is None


def test_auto_path_warns_naming_the_setting_that_keeps_it_dense(rect_30db):
    assert IdentifierSettings().npfsi_path == "auto"
    with pytest.warns(DensePathWarning, match="npfsi_regressor='estimate'"):
        assert choose_path(IdentifierSettings(), DENSE_WARNING_STATE + 1) == "dense"
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        assert choose_path(IdentifierSettings(), DENSE_WARNING_STATE) == "dense"  # small: dense is right, quietly
        assert choose_path(IdentifierSettings(npfsi_path="dense")) == "dense"
        assert choose_path(MEASURED) == "sparse"
    with pytest.raises(ValueError, match="npfsi_regressor"):
        identify("npfsi", rect_30db, IdentifierSettings(npfsi_path="sparse"))
    with pytest.raises(ValueError, match="npfsi_path"):
        IdentifierSettings(npfsi_path="fast")


def test_sparse_npfsi_refuses_settings_that_break_the_structure(rect_30db):
    with pytest.raises(ValueError, match="npfsi_regressor"):
        identify_npfsi_sparse(rect_30db, IdentifierSettings())


def test_incidence_pattern_holds_the_scaled_g_matrix_of_the_transition(rect_30db):
    form = DiscreteForm.build(rect_30db)
    pattern = IncidencePattern.build(rect_30db)
    W_u, W_v, _ = form.transition_fields(5)
    gamma, _ = form.transition(5)
    stacked = pattern.stacked(-pattern.scaled_g(rect_30db, W_u, form.inv_mass), -pattern.scaled_g(rect_30db, W_v, form.inv_mass))
    np.testing.assert_allclose(stacked.toarray(), gamma, rtol=0, atol=1e-14 * np.abs(gamma).max())
    # Every element holds 6 dofs; the prescribed ones are not rows.
    assert pattern.nnz == np.count_nonzero(np.isin(rect_30db.model.dofs, rect_30db.free))


def random_adjacency_matrix(rng, n, shift):
    """A symmetric sparse matrix with a mesh-like pattern and lowest eigenvalue ~ shift."""
    A = sp.random(n, n, density=4.0 / n, random_state=rng)
    S = (A @ A.T + sp.diags(rng.uniform(0.5, 1.0, n))).toarray()
    S += (shift - np.linalg.eigvalsh(S)[0]) * np.eye(n)
    return sp.csr_matrix(S * (np.abs(S) > 1e-12)), S


@pytest.mark.parametrize("shift, positive", [(1e-3, True), (0.5, True), (-1e-3, False), (-0.5, False)])
def test_sparse_factor_certifies_positive_definiteness_exactly_when_the_lowest_eigenvalue_is_positive(shift, positive):
    rng = np.random.default_rng(int(abs(shift) * 1e4))
    S, dense_S = random_adjacency_matrix(rng, 120, shift)
    if positive:
        factor = factor_positive_definite(S)
        b = rng.standard_normal(120)
        np.testing.assert_allclose(factor.solve(b), np.linalg.solve(dense_S, b), rtol=1e-8)
        np.testing.assert_allclose(inverse_diagonal(factor), np.diag(np.linalg.inv(dense_S)), rtol=1e-8)
    else:
        with pytest.raises(ExistenceError):
            factor_positive_definite(S)


@pytest.mark.parametrize("matrix", [np.diag([1.0, 0.0, 1.0]), np.array([[0.0, 1.0], [1.0, 0.0]]), np.array([[1.0, 2.0], [2.0, 1.0]])])
def test_sparse_factor_rejects_singular_and_zero_diagonal_matrices(matrix):
    # singular (a zero pivot), indefinite with a zero diagonal (an off-diagonal pivot), indefinite.
    with pytest.raises(ExistenceError):
        factor_positive_definite(sp.csr_matrix(matrix))


def test_rect_benchmark_meshes_at_half_and_quarter_spacing():
    for h, elements in ((0.5, 3584), (0.25, 14336)):
        mesh = rect.rect_mesh(h)
        assert mesh.n_elements == elements
        assert len(mesh.boundary["bottom"]) == len(mesh.boundary["top"]) == int(16 / h) + 1
        counts = np.bincount(mesh.regions, minlength=3)
        # Disk area pi 3.5^2 = 38.5 each, the rest 448 - 77: element areas h^2 / 2.
        np.testing.assert_allclose(counts * h * h / 2, [448 - 2 * np.pi * 3.5**2, np.pi * 3.5**2, np.pi * 3.5**2], rtol=0.03)


@pytest.mark.parametrize("h", [2.0, 1.0])
def test_sparse_hermite_least_squares_equals_the_dense_pseudo_inverse_solution(h):
    from elastomap.stages.identify.ls import hermite_least_squares
    from elastomap.stages.identify.ls_sparse import sparse_hermite_least_squares

    data = rect.simulate(h)
    U, V = rect.noisy_measurements(data, "gaussian", 30.0, 0)
    form = DiscreteForm.build(rect.identification_problem(data, U, V))
    theta0 = np.full(data.model.mesh.n_elements, 75.0)
    reference, reference_null = hermite_least_squares(form, theta0)
    theta, n_null = sparse_hermite_least_squares(form, theta0)
    # The invisible directions (elements at the fixed edge) are found and kept at theta0 alike.
    assert n_null == reference_null == {2.0: 4, 1.0: 8}[h]
    assert relative(theta, reference) < 1e-8


def test_options_the_sparse_path_lacks_keep_auto_on_the_dense_path():
    fields = {f.name for f in dataclasses.fields(IdentifierSettings)}
    for name, value in (("robust", True), ("log_modulus", True), ("initial_state", "rest")):
        if name not in fields:
            continue
        with pytest.warns(DensePathWarning, match=name):
            assert choose_path(dataclasses.replace(MEASURED, **{name: value})) == "dense"
