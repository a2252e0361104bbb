"""The wall's TV prior (``stages.identify.wall_prior``), its filling frames whitened in time, and the shortcuts they
rest on (one solve for every frame of one load shape; the filters linearised about the LS MAP), on the pressurised
ring of ``test_identify_static`` (an independent static solve with a statically determinate support)."""
from dataclasses import replace

import numpy as np
import pytest

from elastomap.stages.identify import static
from elastomap.stages.identify.static import StaticModel, measured_rows, output_misfit, pressure_problem, reference_linearisation
from elastomap.stages.identify.wall import identify_wall, whitened_in_time
from tests.test_identify_static import PRESSURE, pressurised_ring

FILLING = np.linspace(0.0, 2.0, 13)  # kPa: a filling window's pressure rise over 13 frames
SETTINGS = {"method": "npfsi", "poisson": 0.47, "reference_kpa": 75.0, "gamma": 3.0, "process_std": 0.0,
            "prior_std": 0.5, "passes": None, "bounds": [0.05, 20.0], "prior_length_mm": 6.0, "model_error": 0.03,
            "ls_residual": "output"}


@pytest.fixture(scope="module")
def ring():
    model, E, infarct, U = pressurised_ring(1)
    # The wall is linear: the motion under the filling pressure is the last frame's scaled by it.
    return model, E, infarct, np.outer(FILLING / PRESSURE[-1], U[-1])


def random_walk(shape, std: float, seed: int) -> np.ndarray:
    """A tracker's accumulated error (T, n) mm: independent steps of ``std`` per frame, none at the reference."""
    walk = np.cumsum(np.random.default_rng(seed).normal(0.0, std, shape), axis=0)
    walk[0] = 0.0
    return walk


def test_one_load_shape_gives_every_frames_misfit_and_tangent_from_one_solve(ring, monkeypatch):
    model, E, _, U = ring
    problem = pressure_problem(model, U + random_walk(U.shape, 0.01, 1), FILLING)
    theta = np.random.default_rng(2).uniform(50.0, 150.0, len(E))
    y = measured_rows(problem)
    shortcut = output_misfit(problem, theta, y, 4.0, tangent=True)
    monkeypatch.setattr(static, "single_load", lambda problem: None)  # frame by frame, as for several loads
    frame_by_frame = output_misfit(problem, theta, y, 4.0, tangent=True)
    for fast, slow in zip(shortcut, frame_by_frame):
        np.testing.assert_allclose(fast, slow, rtol=1e-10, atol=1e-12 * np.abs(slow).max())


def test_the_reference_linearisation_is_the_models_own_tangent_there(ring):
    model, E, _, U = ring
    problem = pressure_problem(model, U, FILLING)
    reference = np.where(np.arange(len(E)) % 3 == 0, 120.0, 70.0)
    linearised = reference_linearisation(problem, reference)
    step = np.random.default_rng(4).normal(0.0, 1e-3, len(E))  # kPa
    for k in (3, 12):
        h, H = StaticModel(problem, reference).predict(k)
        h_lin, H_lin, information = linearised(k, reference + step)
        np.testing.assert_allclose(H_lin, H, rtol=1e-10, atol=1e-12 * np.abs(H).max())
        np.testing.assert_allclose(information, H.T @ H, rtol=1e-9, atol=1e-12 * np.abs(H.T @ H).max())
        np.testing.assert_allclose(h_lin, h + H @ step, rtol=1e-10, atol=1e-12 * np.abs(h).max())


def test_whitening_leaves_exact_data_alone_and_makes_a_random_walks_frames_err_alike(ring):
    model, E, _, U = ring
    exact, record = whitened_in_time(pressure_problem(model, U, FILLING))
    assert record["temporal_error"].startswith("white") and np.array_equal(exact.U, U)
    raw = pressure_problem(model, U + random_walk(U.shape, 0.005, 3), FILLING)
    mixed, record = whitened_in_time(raw)
    assert record["walk_share"] > 0.95

    def error_by_frame(problem):
        """Rms of the data's departure from the true moduli's motion, per frame (the loads mixed alike)."""
        truth = StaticModel(problem, E)
        error = measured_rows(problem) - np.array([truth.displacement(k) for k in range(len(FILLING))])
        return np.sqrt(np.mean(error[problem.frames] ** 2, axis=1))

    before, after = error_by_frame(raw), error_by_frame(mixed)
    assert before[-1] / before[0] > 2.0  # a random walk's error grows as the square root of the frame (sqrt(12))
    assert 0.5 < after[-1] / after[0] < 2.0 and np.ptp(after) < 0.5 * after.mean()  # mixed: one size, frame by frame


@pytest.mark.parametrize("method", ["npfsi", "ekf", "ls"])
def test_noise_free_the_tv_prior_recovers_the_stiff_region_the_gaussian_one_smooths(ring, method):
    model, E, infarct, U = ring
    tv = identify_wall(model.mesh, U, FILLING, SETTINGS | {"method": method})
    gaussian = identify_wall(model.mesh, U, FILLING, SETTINGS | {"method": method, "wall_prior": "gaussian"})
    assert tv.result.diagnostics["prior"] == "tv" and gaussian.result.diagnostics["prior"] == "gaussian"
    ratio = tv.E[infarct].mean() / tv.E[~infarct].mean()
    assert ratio == pytest.approx(3.0, rel=0.01)
    tv_error, gaussian_error = (np.sqrt(np.mean((fit.E / E - 1) ** 2)) for fit in (tv, gaussian))
    assert tv_error < 0.02 and gaussian_error > 3 * tv_error  # 0.007 against 0.14 (NPFSI)


def test_with_an_accumulated_tracking_error_the_tv_prior_keeps_the_contrast(ring):
    """A random walk of 5 um a frame (0.02 mm by the last of 13, 1 % of the 2 mm motion): the TV prior on the
    whitened frames, its W from the evidence, holds the ratio to 5 % (measured 2.96); the Gaussian kernel on the
    frames as they are, the former default, 2.69."""
    model, E, infarct, U = ring
    tracked = U + random_walk(U.shape, 0.005, 5)
    tv = identify_wall(model.mesh, tracked, FILLING, SETTINGS)
    gaussian = identify_wall(model.mesh, tracked, FILLING, SETTINGS | {"wall_prior": "gaussian"})
    diagnostics = tv.result.diagnostics
    assert diagnostics["walk_share"] > 0.95 and "walk_share" not in gaussian.result.diagnostics
    assert diagnostics["prior_weight_warnings"] == []
    tried = [w for w, *_ in diagnostics["prior_weights_tried"]]
    assert min(tried) < diagnostics["prior_weight"] < max(tried)
    ratio = lambda fit: fit.E[infarct].mean() / fit.E[~infarct].mean()
    assert ratio(tv) == pytest.approx(3.0, rel=0.05) and ratio(gaussian) < ratio(tv)
    error = lambda fit: np.sqrt(np.mean((fit.E / E - 1) ** 2))
    assert error(tv) < 0.5 * error(gaussian)
    assert tv.result.std is not None and np.all(np.isfinite(tv.result.std))


def test_with_too_few_frames_for_their_noise_level_the_gaussian_prior_is_used_and_said(ring):
    model, _, _, U = ring
    outcome = identify_wall(model.mesh, U[:3], FILLING[:3], SETTINGS)  # two frames after the reference
    assert outcome.result.diagnostics["prior"] == "gaussian"
    assert "cannot tell their own noise level" in outcome.result.diagnostics["prior_fallback"]
    assert identify_wall(model.mesh, U[:4], FILLING[:4], SETTINGS).result.diagnostics["prior"] == "tv"


def test_the_identify_line_names_the_prior_and_why_it_fell_back():
    from elastomap.pipeline.stage_steps import prior_phrase

    assert prior_phrase({"prior": "tv", "prior_weight": 29.7}) == ", TV prior (W 29.7 by the evidence)"
    fallback = {"prior": "gaussian", "prior_fallback": "1 frame(s) after the reference cannot tell their own noise level"}
    assert prior_phrase(fallback) == ", Gaussian prior in place of TV: 1 frame(s) after the reference cannot tell their own noise level"
    assert prior_phrase({"prior": "none"}) == ""


def test_with_the_contours_motion_prescribed_the_gaussian_prior_stands_in_and_says_why():
    """No pressure: the endo- and epicardial motion imposed (6-node elements, whose interior equations outnumber the
    moduli). Without a load course the frames cannot tell their noise, which the TV prior's weight needs."""
    model, E, infarct, U = pressurised_ring(2)
    U = np.outer(FILLING / PRESSURE[-1], U[-1])
    outcome = identify_wall(model.mesh, U, None, SETTINGS)
    diagnostics = outcome.result.diagnostics
    assert diagnostics["prior"] == "gaussian" and "prescribed" in diagnostics["prior_fallback"]
    assert "walk_share" not in diagnostics and outcome.scale == "relative"
    assert outcome.E[infarct].mean() / outcome.E[~infarct].mean() == pytest.approx(3.0, rel=0.1)  # measured 2.83


def test_a_fit_that_explains_little_of_the_motion_is_flagged(ring):
    model, E, _, U = ring
    exact = identify_wall(model.mesh, U, FILLING, SETTINGS).result.diagnostics
    assert exact["explained_motion"] > 0.99 and "fit_warning" not in exact
    noise = np.random.default_rng(7).normal(0.0, 2.0 * np.sqrt(np.mean(U[1:] ** 2)), U.shape)  # twice the motion
    noise[0] = 0.0
    noisy = identify_wall(model.mesh, U + noise, FILLING, SETTINGS).result.diagnostics
    assert noisy["explained_motion"] < 0.5 and "explains only" in noisy["fit_warning"]


def test_the_weight_path_reports_its_progress_and_ends_full(ring):
    from elastomap.stages.identify.static import displacement_noise_std
    from elastomap.stages.identify.wall import identifier_settings
    from elastomap.stages.identify.wall_prior import choose_tv_prior

    model, _, _, U = ring
    problem, _ = whitened_in_time(pressure_problem(model, U + random_walk(U.shape, 0.005, 5), FILLING))
    settings = identifier_settings(SETTINGS)
    calls = []
    choose_tv_prior(problem, settings, displacement_noise_std(problem, settings), progress=lambda *c: calls.append(c))
    assert calls[-1][0] == calls[-1][1] and all(done <= total for done, total in calls)
    assert [done for done, _ in calls] == sorted(done for done, _ in calls) and len(calls) >= 3


def test_the_matrix_free_tv_map_and_its_evidence_are_the_dense_ones(ring):
    """A second implementation: the MAP of ``output_error_scale.gauss_newton_map`` with the sparse TV information
    refreshed at each iterate is the dense Levenberg-Marquardt's (``static.output_error_map``), and its evidence by
    stochastic Lanczos quadrature is the exact log determinant's to within the quadrature's standard error."""
    from elastomap.stages.identify.static import displacement_noise_std
    from elastomap.stages.identify.wall import identifier_settings
    from elastomap.stages.identify.wall_prior import tv_map, tv_map_matrix_free

    model, E, _, U = ring
    problem, _ = whitened_in_time(pressure_problem(model, U + random_walk(U.shape, 0.005, 5), FILLING))
    settings = identifier_settings(SETTINGS)
    sigma_u = displacement_noise_std(problem, settings)
    start = np.full(len(E), settings.theta0)
    evidence = {}
    for weight in (10.0, 100.0):
        dense = tv_map(problem, settings, sigma_u, weight, start, iterations=200, tolerance=1e-5)
        free = tv_map_matrix_free(problem, settings, sigma_u, weight, start, iterations=200, tolerance=1e-5)
        assert dense.converged and free.converged
        np.testing.assert_allclose(free.theta, dense.theta, rtol=1e-3)  # 3e-4 and 3e-5 measured
        assert abs(free.log_evidence - dense.log_evidence) < 3 * free.state.log_det_standard_error
        evidence[weight] = (dense.log_evidence, free.log_evidence)
    # The probes are the same at every W, so the evidence's course over W is closer than each value:
    # from W = 10 to 100 the dense one falls 7.4 nats, the quadrature's 5.6.
    fall_dense, fall_free = (evidence[10.0][i] - evidence[100.0][i] for i in (0, 1))
    assert fall_free > 0 and abs(fall_free - fall_dense) < 0.5 * fall_dense


@pytest.mark.parametrize("method", ["npfsi", "ekf"])
def test_the_matrix_free_filter_linearised_about_a_reference_is_the_dense_one(ring, monkeypatch, method):
    """A second implementation: every frame linearised once about the same moduli, on the same TV prior, the
    matrix-free filter's estimates are the dense filter's (``static.reference_linearisation``) frame by frame."""
    from elastomap.stages.identify.output_error_scale import identify_static_filter_matrix_free
    from elastomap.stages.identify.static import displacement_noise_std, identify_static
    from elastomap.stages.identify.wall import identifier_settings
    from elastomap.stages.identify.wall_prior import tv_information

    monkeypatch.setattr("elastomap.stages.identify.output_error_scale.FILTER_CG_TOLERANCE", 1e-10)
    model, E, _, U = ring
    problem, _ = whitened_in_time(pressure_problem(model, U + random_walk(U.shape, 0.005, 5), FILLING))
    settings = identifier_settings(SETTINGS | {"method": method})
    settings = replace(settings, measurement_std=(displacement_noise_std(problem, settings), 1.0))
    reference = E * np.random.default_rng(3).uniform(0.8, 1.2, len(E))
    Q = tv_information(problem, settings, 30.0, reference, sparse=True)
    dense = identify_static(method, problem, settings, prior_information=Q.toarray(), reference=reference)
    free = identify_static_filter_matrix_free(method, problem, settings, prior=Q, reference=reference, uncertainty=False)
    np.testing.assert_allclose(free.history, dense.history, rtol=1e-6)


def test_above_the_dense_size_the_tv_prior_runs_matrix_free_and_keeps_the_contrast(ring, monkeypatch):
    """The tracked-error ring of the test above with the dense path's size limit lowered below its 192 elements:
    the TV prior is used (no fallback), its W and map are the dense path's, and the ratio holds to 5 %."""
    from elastomap.stages.identify import wall

    model, E, infarct, U = ring
    tracked = U + random_walk(U.shape, 0.005, 5)
    dense = identify_wall(model.mesh, tracked, FILLING, SETTINGS)
    monkeypatch.setattr(wall, "SCALE_ELEMENTS", 100)
    for method, solver in (("npfsi", "matrix-free filter"), ("ls", "gauss-newton-krylov")):
        free = identify_wall(model.mesh, tracked, FILLING, SETTINGS | {"method": method})
        diagnostics = free.result.diagnostics
        assert diagnostics["prior"] == "tv" and "prior_fallback" not in diagnostics and diagnostics["solver"] == solver
        assert diagnostics["prior_weight"] == pytest.approx(dense.result.diagnostics["prior_weight"], rel=0.3)
        ratio = free.E[infarct].mean() / free.E[~infarct].mean()
        assert ratio == pytest.approx(3.0, rel=0.05)
        assert free.result.std is not None and np.all(np.isfinite(free.result.std))
    np.testing.assert_allclose(free.E, identify_wall(model.mesh, tracked, FILLING, SETTINGS | {"method": "ls"}).E,
                               rtol=0.02)
