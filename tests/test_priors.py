"""Spatial priors, the evidence choice of their weight, Huber updates and the log-modulus form."""
import json
import types
from dataclasses import replace

import numpy as np
import pytest
import scipy.sparse as sp

from elastomap.stages import rect_benchmark as rect
from elastomap.stages.identify import IdentifierSettings, identify
from elastomap.stages.identify.ekf import ekf_update
from elastomap.stages.identify.priors import (
    graph_laplacian,
    initial_state_prior,
    neighbour_pairs,
    prior_information,
    tv_weights,
)
from elastomap.stages.identify.problem import IdentificationProblem
from elastomap.stages.identify.robust import HUBER_K, huber_weights
from elastomap.stages.identify.weight_choice import choose_weight, discrepancy_weight
from tests.conftest import relative_error


@pytest.fixture(scope="module")
def mesh():
    return rect.rect_mesh(4.0)  # 4 x 7 squares, 56 triangles


def test_neighbour_pairs_are_the_interior_edges_of_the_structured_mesh(mesh):
    pairs = neighbour_pairs(mesh)
    nx, ny = 4, 7  # squares: one diagonal each, plus the edges between neighbouring squares
    assert len(pairs) == nx * ny + nx * (ny - 1) + (nx - 1) * ny
    counts = np.bincount(pairs.ravel(), minlength=mesh.n_elements)
    assert counts.min() >= 1 and counts.max() == 3
    shared = [len(set(mesh.elements[i]) & set(mesh.elements[j])) for i, j in pairs]
    assert set(shared) == {2}


def test_laplacian_null_space_is_the_constant_field(mesh):
    L = graph_laplacian(neighbour_pairs(mesh), mesh.n_elements).toarray()
    assert np.allclose(L, L.T)
    w, V = np.linalg.eigh(L)
    assert abs(w[0]) < 1e-10 and w[1] > 1e-3  # one zero eigenvalue: the mesh is connected
    assert np.allclose(np.abs(V[:, 0]), 1 / np.sqrt(mesh.n_elements))


def test_tv_weights_reduce_to_the_laplacian_for_small_differences(mesh):
    pairs = neighbour_pairs(mesh)
    theta = 75.0 + 1e-4 * np.random.default_rng(0).standard_normal(mesh.n_elements)
    w = tv_weights(theta, pairs, delta=1.5)
    d = theta[pairs[:, 0]] - theta[pairs[:, 1]]
    assert np.all(np.abs(1 - w) <= 0.5 * (d / 1.5) ** 2 + 1e-15)  # second order in d / delta
    L = graph_laplacian(pairs, mesh.n_elements)
    assert abs(graph_laplacian(pairs, mesh.n_elements, w) - L).max() < 1e-7
    # A jump d >> delta is smoothed delta / d times less.
    jump = np.where(np.arange(mesh.n_elements) < 28, 45.0, 105.0)
    w_jump = tv_weights(jump, pairs, delta=1.5)
    assert np.isclose(w_jump.min(), 1.5 / np.hypot(60.0, 1.5))


def test_prior_information_scaling_keeps_the_paper_prior_on_the_mean(mesh):
    q0 = (0.5 * 75.0) ** -2
    ne = mesh.n_elements
    Q = prior_information(mesh, "smooth", 1e3, q0).toarray()
    mean = np.ones(ne) / ne  # mean(theta) = mean . theta has variance mean^T Q^-1 mean
    assert np.isclose(mean @ np.linalg.solve(Q, mean), 1 / q0, rtol=1e-10)
    assert sp.issparse(prior_information(mesh, "tv", 1e3, q0, theta=np.full(ne, 75.0), delta=1.5))
    assert np.allclose(prior_information(mesh, "none", 1e3, q0).toarray(), q0 * np.eye(ne))


def linear_gaussian_map(mesh, J, y, q0):
    """solve_map for y = J theta + e (unit noise, theta0 = 0): the exact MAP and its evidence."""
    from elastomap.stages.identify.weight_choice import MapFit, evidence_of

    def solve(weight, start):
        Q = prior_information(mesh, "smooth", weight, q0).toarray()
        theta = np.linalg.solve(J.T @ J + Q, J.T @ y)
        r = y - J @ theta
        return MapFit(weight, theta, float(r @ r), evidence_of(J.T @ J, J.T @ r, float(r @ r), theta, Q), True)
    return solve


def test_the_weight_path_picks_the_weight_the_data_were_drawn_with(mesh):
    # A linear Gaussian problem y = J theta + e with theta drawn from the smooth prior of W = 300:
    # the evidence along the path peaks within a factor 3 of it (ground truth: the generative W).
    rng = np.random.default_rng(1)
    ne, q0, W_true = mesh.n_elements, 1.0, 300.0
    Q_true = prior_information(mesh, "smooth", W_true, q0).toarray()
    chosen = []
    for _ in range(5):
        theta = np.linalg.cholesky(np.linalg.inv(Q_true)) @ rng.standard_normal(ne)
        J = rng.standard_normal((400, ne))
        y = J @ theta + rng.standard_normal(400)
        choice = choose_weight(linear_gaussian_map(mesh, J, y, q0), n_measurements=400)
        assert not any("largest at the" in w for w in choice.warnings), choice.warnings
        chosen.append(choice.weight)
    assert W_true / 3 <= np.exp(np.mean(np.log(chosen))) <= 3 * W_true


def test_a_diverging_solve_on_the_path_is_left_out_and_the_path_recovers(mesh):
    rng = np.random.default_rng(2)
    ne, q0 = mesh.n_elements, 1.0
    theta = np.linalg.cholesky(np.linalg.inv(prior_information(mesh, "smooth", 300.0, q0).toarray())) @ rng.standard_normal(ne)
    J = rng.standard_normal((400, ne))
    y = J @ theta + rng.standard_normal(400)
    exact = linear_gaussian_map(mesh, J, y, q0)
    honest = choose_weight(exact, n_measurements=400)
    starts = []

    def sometimes_diverging(weight, start):
        # The solve at W = 10^2.5 runs away (misfit 100x, evidence higher than any other: a trap).
        starts.append(start)
        fit = exact(weight, start)
        if np.isclose(np.log10(weight), 2.5):
            return fit.__class__(weight, 10 * fit.theta, 100 * fit.chi2, fit.log_evidence + 1e6, False)
        return fit

    choice = choose_weight(sometimes_diverging, n_measurements=400)
    assert any("diverged" in w and "316" in w for w in choice.warnings), choice.warnings
    assert not np.isclose(np.log10(choice.weight), 2.5)
    assert abs(np.log10(choice.weight / honest.weight)) <= 0.5
    # No later solve starts from the runaway: the path goes on from the last sound estimate.
    assert not any(s is not None and np.isclose(np.log10(s.weight), 2.5) for s in starts)


def test_a_best_weight_at_the_end_of_the_path_is_reported():
    from elastomap.stages.identify.weight_choice import MapFit

    flat = lambda weight, start: MapFit(weight, np.zeros(3), 10.0, np.log10(weight), True)  # noqa: E731
    choice = choose_weight(flat, n_measurements=10)
    assert any("strongest prior tried" in w for w in choice.warnings)


def test_discrepancy_weight_is_the_strongest_within_two_chi2_std_of_the_floor():
    tried = [(1.0, 0.0, 1000.0), (10.0, 0.0, 1050.0), (100.0, 0.0, 1200.0)]
    # n = 400: 2 sqrt(2 n) = 56.6 above the floor of 1000.
    assert discrepancy_weight(tried, 400) == 10.0


@pytest.fixture(scope="module")
def constant_rect(request):
    mp = pytest.MonkeyPatch()
    mp.setattr(rect, "REGION_MODULUS", {"normal": 60.0, "hard": 60.0, "soft": 60.0})
    data = rect.simulate(4.0, n_frames=40)
    mp.undo()
    return data


def test_smooth_prior_leaves_a_constant_modulus_noise_free_problem_exact(constant_rect):
    # The Laplacian does not see a constant field: W = 1e4 adds no error to what W = 0 (the
    # weak I / Ne pull towards theta0 = 75 alone) leaves, measured 1.3e-5 / 3.6e-6 (equation
    # rows, whose noise floor sigma_b is large on noise-free data) and 1e-7 / 1e-8 (output).
    problem = rect.identification_problem(constant_rect, constant_rect.U, constant_rect.V)
    for residual, state in (("equation", "measured"), ("output", "rest")):
        E = {}
        for weight in (0.0, 1e4):
            settings = IdentifierSettings(prior="smooth", prior_weight=weight, ls_residual=residual, initial_state=state)
            E[weight] = identify("ls", problem, settings).E
        assert relative_error(E[1e4], 60.0).max() <= relative_error(E[0.0], 60.0).max(), residual
        assert relative_error(E[1e4], 60.0).max() < 1e-5, residual


def test_ls_with_the_tv_prior_recovers_the_regions_noise_free(small_rect, small_problem):
    settings = IdentifierSettings(prior="tv", ls_residual="output", initial_state="rest")
    result = identify("ls", small_problem, settings)
    regions, failed = rect.region_scores(result.E, small_rect.model.mesh)
    assert not failed
    for name, r in regions.items():
        assert abs(r["mean"] / r["true"] - 1) < 1e-4, name
    assert relative_error(result.E, small_rect.E).max() < 1e-3
    assert result.diagnostics["prior_weight"] > 0 and np.all(np.isfinite(result.std))


def test_rest_start_refuses_a_boundary_that_is_not_at_rest(small_rect, small_problem):
    R = np.ones(2 * small_problem.n_free)
    x0, P0 = initial_state_prior(small_problem, IdentifierSettings(initial_state="rest"), R)
    assert np.all(x0 == 0) and np.allclose(P0, 1e-4)
    P = small_problem  # the same data from frame 5 on: the top edge is already moving
    moving = IdentificationProblem(P.model, P.times[5:], P.U[5:], P.V[5:], P.free, P.alpha, P.beta)
    with pytest.raises(ValueError, match="rest"):
        initial_state_prior(moving, IdentifierSettings(initial_state="rest"), R)


@pytest.mark.parametrize("method", ["ekf", "npfsi"])
def test_log_modulus_stays_positive_where_the_linear_filter_goes_negative(small_rect, small_problem, method):
    # theta0 = 200 with a wide prior: the first linear updates overshoot below zero (the
    # projection then pins them at the lower bound); theta0 exp(phi) cannot, and ends closer.
    linear = identify(method, small_problem, IdentifierSettings(theta0=200.0, prior_std=1.0, npfsi_path="dense"))
    logged = identify(method, small_problem,
                      IdentifierSettings(theta0=200.0, prior_std=1.0, log_modulus=True, npfsi_path="dense"))
    assert linear.diagnostics["negative_updates"] > 0
    assert np.isclose(linear.history.min(), 0.01 * 200.0)
    assert logged.history.min() > 0.02 * 200.0 and np.all(logged.std > 0)
    assert relative_error(logged.E, small_rect.E).max() < 0.3 < relative_error(linear.E, small_rect.E).max()


def test_huber_weights_cap_large_standardised_innovations():
    nu = np.array([0.5, -1.0, 1.345, 2.69, -13.45])
    w = huber_weights(nu, 1.0)
    assert np.allclose(w, [1, 1, 1, 0.5, 0.1])
    assert np.allclose(np.abs(w * nu).max(), HUBER_K)  # influence capped at k s


def test_huber_update_equals_the_plain_update_for_small_innovations():
    rng = np.random.default_rng(2)
    nx, ne = 6, 3
    A = rng.standard_normal((nx + ne, nx + ne))
    P = A @ A.T + np.eye(nx + ne)
    R = np.full(nx, 0.5)
    z = rng.standard_normal(nx + ne)
    s = np.sqrt(np.diag(P)[:nx] + R)
    y = z[:nx] + 0.9 * HUBER_K * s * np.sign(rng.standard_normal(nx))  # every |nu_i| < k s_i
    w = huber_weights(y - z[:nx], s)
    assert np.all(w == 1)
    plain, robust = ekf_update(z, P, y, R), ekf_update(z, P, y, R / w)
    assert np.array_equal(plain[0], robust[0]) and np.array_equal(plain[1], robust[1])


@pytest.mark.parametrize("method", ["ekf", "npfsi"])
def test_robust_filter_equals_the_plain_one_when_no_innovation_is_large(small_problem, method):
    # With a measurement std far above the innovations no component is down-weighted.
    settings = dict(measurement_std=(10.0, 10.0), npfsi_path="dense")
    plain = identify(method, small_problem, IdentifierSettings(**settings))
    robust = identify(method, small_problem, IdentifierSettings(robust=True, **settings))
    assert robust.diagnostics["huber_downweighted"] == 0
    assert np.allclose(plain.history, robust.history, rtol=1e-12, atol=0)


def test_bench_rect_takes_the_prior_options_and_records_them(tmp_path, capsys):
    from elastomap.pipeline.cli import main

    out = tmp_path / "ls.json"
    argv = ["bench", "rect", "--method", "ls", "--noise", "gaussian", "--snr", "30", "--h", "4", "--prior", "smooth",
            "--prior-weight", "100", "--ls-residual", "output", "--initial-state", "rest", "--json", str(out), "-q"]
    assert main(argv) == 0
    assert "prior smooth W=100" in capsys.readouterr().out
    record = json.loads(out.read_text())
    assert record["options"]["prior"] == "smooth" and record["options"]["prior_weight"] == 100
    assert record["failed"] is False  # the paper's equation-error LS fails here (test_cli_bench)
    assert len(record["std"]) == 56 and record["poorly_identified"] == 0


def test_error_std_is_the_rms_error_of_a_regularised_linear_estimate_over_noise():
    """Monte Carlo on a linear Gaussian problem: theta^ = (F + Q0)^-1 (J^T y + Q0 theta0)."""
    from elastomap.stages.identify.priors import error_std

    rng = np.random.default_rng(7)
    n_obs, ne = 40, 12
    J = rng.normal(size=(n_obs, ne))
    Q0 = 5.0 * (np.eye(ne) + np.diag(np.full(ne - 1, -0.45), 1) + np.diag(np.full(ne - 1, -0.45), -1))
    theta0 = np.full(ne, 1.0)
    truth = theta0 + np.where(np.arange(ne) < 6, 0.8, -0.5)
    P = np.linalg.inv(J.T @ J + Q0)
    draws = 20000
    y = truth @ J.T + rng.normal(size=(draws, n_obs))
    estimates = (y @ J + theta0 @ Q0) @ P
    rms = np.sqrt(np.mean((estimates - truth) ** 2, axis=0))
    np.testing.assert_allclose(error_std(P, Q0, truth - theta0), rms, rtol=0.03)
    # The posterior std is larger than the spread of the estimate when the prior is informative.
    spread = np.std(estimates, axis=0)
    assert np.all(np.sqrt(np.diag(P)) > 1.05 * spread)


def test_the_prior_brings_its_companions_as_defaults_and_the_paper_keeps_its_own():
    paper = IdentifierSettings()
    assert (paper.initial_state, paper.process_std) == ("measured", 0.1)
    for settings in (IdentifierSettings(prior="tv"), IdentifierSettings(prior="smooth"),
                     IdentifierSettings(ls_residual="output")):
        assert (settings.initial_state, settings.process_std) == ("rest", 0.01)
    given = IdentifierSettings(prior="tv", initial_state="measured", process_std=0.2)
    assert (given.initial_state, given.process_std) == ("measured", 0.2)


@pytest.fixture(scope="module")
def rect_30db_small(small_rect):
    data = small_rect
    U, V = rect.noisy_measurements(data, "gaussian", 30.0, 3)
    return data, rect.identification_problem(data, U, V)


@pytest.mark.slow
def test_the_estimate_with_a_prior_does_not_depend_on_the_initial_modulus(rect_30db_small):
    # From 35, 75 and 95 kPa (the starts) the prior is centred on the same level of the data,
    # found globally, so the weight and the estimate agree; the level is the best constant field's.
    data, problem = rect_30db_small
    results = {t: identify("ls", problem, IdentifierSettings(theta0=t, prior="tv", ls_residual="output"))
               for t in (35.0, 75.0, 95.0)}
    # The level's grid is fixed in kPa, so every start brackets the same minimum the same way: the
    # level, and all that is computed from it, agree to the last bit.
    levels = np.array([r.diagnostics["level_kpa"] for r in results.values()])
    assert np.ptp(levels) == 0.0, levels
    assert 0.9 * data.E.mean() <= levels.mean() <= 1.1 * data.E.mean()
    weights = np.array([r.diagnostics["prior_weight"] for r in results.values()])
    assert np.ptp(weights) == 0.0, weights
    estimates = np.array([r.E for r in results.values()])
    assert np.array_equal(estimates[0], estimates[1]) and np.array_equal(estimates[0], estimates[2]), "the starts disagree"
    for t, result in results.items():
        regions, failed = rect.region_scores(result.E, data.model.mesh)
        assert not failed and not any("largest at the" in w for w in result.diagnostics["prior_weight_warnings"])
        for name, r in regions.items():
            assert abs(r["mean"] / r["true"] - 1) < 0.02, (t, name, r)


@pytest.mark.parametrize("initial_state", ["rest", "measured"])
def test_output_error_normal_equations_in_modal_coordinates_equal_the_substep_tangent_sweep(rect_30db_small,
                                                                                         initial_state):
    # The reference: the tangents pushed through every Newmark substep (bridge.advance), by hand.
    from elastomap.stages.identify.bridge import NewmarkBridge
    from elastomap.stages.identify.output_error import output_error_normal_equations
    from elastomap.stages.identify.settings import measurement_noise

    data, problem = rect_30db_small
    settings = IdentifierSettings(prior="tv", initial_state=initial_state)
    sigma_u, sigma_v = measurement_noise(problem, settings)
    R = np.concatenate([np.full(problem.n_free, sigma_u**2), np.full(problem.n_free, sigma_v**2)])
    x0, _ = initial_state_prior(problem, settings, R)
    theta = data.E * np.random.default_rng(4).uniform(0.8, 1.2, problem.n_elements)
    F, g, chi2 = output_error_normal_equations(problem, theta, x0, sigma_u, sigma_v, settings.substeps)
    bridge = NewmarkBridge(problem, theta, settings.substeps)
    nf, f = problem.n_free, problem.free
    u, v, du, dv = x0[:nf], x0[nf:], None, None
    F_ref, g_ref, chi2_ref = np.zeros_like(F), np.zeros_like(g), 0.0
    for k in range(problem.n_frames - 1):
        moved = bridge.advance(k, u, v, sensitivities=True, du0=du, dv0=dv)
        u, v, du, dv = moved.u_end, moved.v_end, moved.du_end, moved.dv_end
        ru, rv = (problem.U[k + 1, f] - u) / sigma_u, (problem.V[k + 1, f] - v) / sigma_v
        chi2_ref += ru @ ru + rv @ rv
        F_ref += du.T @ du / sigma_u**2 + dv.T @ dv / sigma_v**2
        g_ref += du.T @ ru / sigma_u + dv.T @ rv / sigma_v
    # The motion runs in modal coordinates here (``modal_motion``, equal to the substeps to ~1e-13 of its size);
    # chi2 sums (y - x)^2 / sigma^2 with |x| ~ 30 sigma at 30 dB, so that round-off moves it by ~1e-11.
    assert chi2 == pytest.approx(chi2_ref, rel=1e-10)
    assert np.abs(F - F_ref).max() <= 1e-8 * np.abs(F_ref).max()
    assert np.abs(g - g_ref).max() <= 1e-8 * np.abs(g_ref).max()


def test_a_filter_that_diverges_with_the_chosen_weight_is_rerun_with_a_stronger_prior(monkeypatch):
    import elastomap.stages.identify as identification
    from elastomap.stages.identify.settings import IdentificationResult, PriorChoice

    calls = []

    def chosen(problem, settings):
        weight = 100.0 if settings.prior_weight is None else settings.prior_weight
        return PriorChoice(weight, {"prior_weight": weight, "prior_weight_warnings": []}, np.full(3, 75.0))

    def diverges_below_300(problem, settings, progress=None, prior=None):
        # Stands in for a filter: the data-chosen W = 100 diverges, a prior half a decade stronger holds.
        weight = prior.weight
        assert prior.estimate is not None  # the retries keep the LS estimate's TV weights
        calls.append(weight)
        diverged = weight < 300.0
        diagnostics = {"diverged": diverged, "reason": "existence condition failed" if diverged else "",
                       "prior_weight": weight, "prior_weight_warnings": []}
        return IdentificationResult("ekf", np.ones(3), np.ones((1, 3)), diagnostics, {})

    monkeypatch.setitem(identification._IDENTIFIERS, "ekf", diverges_below_300)
    monkeypatch.setattr(identification, "data_level", lambda problem, settings: 75.0)
    monkeypatch.setattr(identification, "choose_prior", chosen)
    three_elements = types.SimpleNamespace(n_elements=3)  # all the stand-ins above read of a problem
    result = identification.identify("ekf", three_elements, IdentifierSettings(prior="tv"))
    assert not result.diagnostics["diverged"]
    assert calls == pytest.approx([100.0, 316.2278]) and result.diagnostics["prior_weight"] == pytest.approx(316.2278)
    assert result.diagnostics["prior_retries"][0]["prior_weight"] == 100.0
    assert any("diverged with W = 100" in w for w in result.diagnostics["prior_weight_warnings"])
    # A weight the user gave is not changed: the divergence is reported as it is.
    calls.clear()
    given = identification.identify("ekf", three_elements, IdentifierSettings(prior="tv", prior_weight=100.0))
    assert given.diagnostics["diverged"] and calls == [100.0]


def test_methods_sharing_the_prepared_prior_get_what_each_gets_alone(rect_30db_small):
    from elastomap.stages.identify import prepare_prior

    _, problem = rect_30db_small
    settings = IdentifierSettings(theta0=35.0, prior="tv", prior_weight=100.0)
    prepared = prepare_prior(problem, settings)
    assert prepared.settings.theta0 == prepared.level != 35.0
    for method in ("ekf", "npfsi"):
        shared = identify(method, problem, settings, prepared=prepared)
        alone = identify(method, problem, settings)
        assert np.array_equal(shared.E, alone.E) and shared.diagnostics["level_kpa"] == alone.diagnostics["level_kpa"]


def test_the_transition_takes_its_moduli_derivative_on_the_regressor_motion(rect_30db_small):
    from elastomap.stages.identify.bridge import NewmarkBridge
    from elastomap.stages.identify.modal import modal_transition

    data, problem = rect_30db_small
    f, k = problem.free, 20
    bridge = NewmarkBridge(problem, data.E, 4)
    state = (problem.U[k, f], problem.V[k, f])
    clean = (data.U[k, f], data.V[k, f])
    mean, Jx, Jt = modal_transition(bridge, k, *state, regressor=clean)
    own_mean, own_Jx, _ = modal_transition(bridge, k, *state)
    _, _, clean_Jt = modal_transition(bridge, k, *clean)
    assert np.array_equal(mean, own_mean) and np.array_equal(Jx, own_Jx)
    assert np.allclose(Jt, clean_Jt, rtol=0, atol=1e-12 * np.abs(clean_Jt).max())


def test_an_ekf_pass_linearised_about_the_reference_is_the_gauss_newton_step_of_the_output_error(rect_30db_small,
                                                                                                monkeypatch):
    # Linearised about the model's motion at the reference (here the pass's start), the augmented system is
    # linear, so with the start known and no process noise the Kalman filter is the batch solution: one
    # Gauss-Newton step of the output error with the prior, by the dense tangents (``output_error``), a
    # second implementation. The "rest" start's std (REST_STD, 1 % of the noise) frees x0 a little, which
    # moves a step from this far start by 9 % of its length: it is made negligible here.
    import scipy.linalg as la

    import elastomap.stages.identify.priors as priors_module
    from elastomap.stages.identify.ekf import identify_ekf
    from elastomap.stages.identify.output_error import output_error_normal_equations
    from elastomap.stages.identify.output_error_dynamic import noise_and_start
    from elastomap.stages.identify.settings import PriorChoice

    monkeypatch.setattr(priors_module, "REST_STD", 1e-7)
    _, problem = rect_30db_small
    settings = IdentifierSettings(theta0=70.0, prior="smooth", prior_weight=30.0, process_std=0.0, passes=1)
    assert settings.regressor_motion == "model" and settings.initial_state == "rest"
    start = np.full(problem.n_elements, settings.theta0)
    sigma_u, sigma_v, x0 = noise_and_start(problem, settings)
    F, g, _ = output_error_normal_equations(problem, start, x0, sigma_u, sigma_v, settings.substeps)
    Q0 = priors_module.parameter_information(problem.model.mesh, settings, 30.0).toarray()
    step = la.solve(F + Q0, g)
    E = identify_ekf(problem, settings, prior=PriorChoice(30.0)).E
    assert np.abs(step).max() > 10.0  # a long step, far from linear in the moduli
    assert np.abs(E - (start + step)).max() <= 1e-7 * np.abs(step).max()


def test_the_models_motion_as_regressor_undoes_the_dilution_of_the_contrast_by_noise(small_rect):
    # Noise in the regressor biases the moduli towards the prior's level (regression dilution); the
    # model's noise-free motion is an instrument free of it. 20 dB on the coarse mesh, W from the data
    # (the same W and level for both). The TV prior without its partition refit, whose strong pooling
    # inside the regions hides most of the dilution (RMSE 0.59 filtered, 0.49 model; here 6.54 and 3.72 kPa).
    from elastomap.stages.identify import PreparedPrior, prepare_prior

    data = small_rect
    problem = rect.identification_problem(data, *rect.noisy_measurements(data, "poisson", 20.0, 1))
    prepared = prepare_prior(problem, IdentifierSettings(prior="tv", tv_refit=False))
    assert prepared.settings.regressor_motion == "model"  # the prior's companion
    rmse = {}
    for motion in ("filtered", "model"):
        settings = replace(prepared.settings, regressor_motion=motion)
        E = identify("ekf", problem, settings, prepared=PreparedPrior(settings, prepared.level, prepared.choice)).E
        regions, failed = rect.region_scores(E, data.model.mesh)
        assert not failed
        rmse[motion] = float(np.sqrt(np.mean((E - data.E) ** 2)))
    assert rmse["model"] < 0.8 * rmse["filtered"], rmse
