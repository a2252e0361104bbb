"""The model between frames, its tangent, the Cramér-Rao bound, LS against a dense solve."""
import dataclasses

import numpy as np
import pytest

from elastomap.stages import rect_benchmark as rect
from elastomap.stages.fem.assembly import ElasticModel
from elastomap.stages.fem.mesh import Mesh
from elastomap.stages.identify import IdentificationProblem, IdentifierSettings, identify
from elastomap.stages.identify import dense_reference as ref
from elastomap.stages.identify.bridge import NewmarkBridge
from elastomap.stages.identify.crb import cramer_rao_bound, fisher_information
from elastomap.stages.identify.modal import modal_transition
from elastomap.stages.identify.problem import DiscreteForm


def test_bridge_reproduces_newmark_data_between_frames(small_rect, small_problem):
    f = small_problem.free
    bridge = NewmarkBridge(small_problem, small_rect.E, 10)
    for k in (0, 17, 58):
        moved = bridge.advance(k, small_rect.U[k, f], small_rect.V[k, f])
        np.testing.assert_allclose(moved.u_end, small_rect.U[k + 1, f], atol=1e-12)
        np.testing.assert_allclose(moved.v_end, small_rect.V[k + 1, f], atol=1e-11)
        np.testing.assert_allclose(moved.sum_v[f], small_rect.U[k + 1, f] - small_rect.U[k, f], atol=1e-12)


def test_bridge_tangent_matches_central_finite_differences(small_rect, small_problem):
    f = small_problem.free
    rng = np.random.default_rng(0)
    theta = small_rect.E * rng.uniform(0.8, 1.2, len(small_rect.E))
    k = 20
    u0, v0 = small_rect.U[k, f], small_rect.V[k, f]
    moved = NewmarkBridge(small_problem, theta, 10).advance(k, u0, v0, sensitivities=True, state_tangent=True)
    for e in (0, 13, 40):
        step = 1e-4 * theta[e]
        plus, minus = theta.copy(), theta.copy()
        plus[e] += step
        minus[e] -= step
        a = NewmarkBridge(small_problem, plus, 10).advance(k, u0, v0)
        b = NewmarkBridge(small_problem, minus, 10).advance(k, u0, v0)
        nx = 2 * len(f)
        fd_u = (a.u_end - b.u_end) / (2 * step)
        fd_v = (a.v_end - b.v_end) / (2 * step)
        np.testing.assert_allclose(moved.du_end[:, nx + e], fd_u, rtol=1e-5, atol=1e-7 * np.abs(fd_u).max())
        np.testing.assert_allclose(moved.dv_end[:, nx + e], fd_v, rtol=1e-5, atol=1e-7 * np.abs(fd_v).max())
    # The state columns: the transition is linear in the initial state.
    bridge = NewmarkBridge(small_problem, theta, 10)
    du = rng.standard_normal(len(f)) * 1e-3
    shifted = bridge.advance(k, u0 + du, v0)
    base = bridge.advance(k, u0, v0)
    np.testing.assert_allclose(shifted.u_end - base.u_end, moved.du_end[:, : len(f)] @ du, rtol=1e-8, atol=1e-14)


@pytest.mark.parametrize("alpha, beta", [(0.0, 0.0), (3.0, 2e-3)])
def test_modal_jacobian_equals_the_tangent_sweep(small_rect, small_problem, alpha, beta):
    """The modal transition (one eigendecomposition) against the tangent pushed through the substeps."""
    problem = dataclasses.replace(small_problem, alpha=alpha, beta=beta)
    f = problem.free
    theta = small_rect.E * np.random.default_rng(1).uniform(0.5, 2.0, len(small_rect.E))
    k = 31
    bridge = NewmarkBridge(problem, theta, 7)
    swept = bridge.advance(k, small_rect.U[k, f], small_rect.V[k, f], sensitivities=True, state_tangent=True)
    x, Jx, Jt = modal_transition(bridge, k, small_rect.U[k, f], small_rect.V[k, f])
    J = np.vstack([swept.du_end, swept.dv_end])
    nx = 2 * len(f)
    np.testing.assert_allclose(x, np.concatenate([swept.u_end, swept.v_end]), rtol=0, atol=1e-15)
    np.testing.assert_allclose(Jx, J[:, :nx], rtol=0, atol=1e-10 * np.abs(J[:, :nx]).max())
    np.testing.assert_allclose(Jt, J[:, nx:], rtol=0, atol=1e-10 * np.abs(J[:, nx:]).max())


@pytest.mark.parametrize("alpha, beta", [(0.0, 0.0), (3.0, 2e-3)])
@pytest.mark.parametrize("boundary", ["function", "hermite"])
def test_modal_motion_equals_the_newmark_substeps(small_rect, small_problem, alpha, beta, boundary):
    """The whole run in modal coordinates against ``advance`` frame by frame, with loads, damping and the
    prescribed dofs from the benchmark's function or the frames' Hermite interpolant."""
    from elastomap.stages.identify.modal import modal_motion

    loads = 1e-3 * np.random.default_rng(3).normal(size=(small_problem.n_frames, small_problem.model.n_dofs))
    problem = dataclasses.replace(small_problem, alpha=alpha, beta=beta, loads=loads,
                                  boundary_motion=small_problem.boundary_motion if boundary == "function" else None)
    f = problem.free
    theta = small_rect.E * np.random.default_rng(1).uniform(0.5, 2.0, len(small_rect.E))
    bridge = NewmarkBridge(problem, theta, 7)
    x0 = np.concatenate([small_rect.U[0, f], small_rect.V[0, f]]) + 1e-3 * np.random.default_rng(2).normal(size=2 * len(f))
    U, V, W = modal_motion(bridge, x0, trajectory=True)
    u, v = x0[: len(f)], x0[len(f):]
    for k in range(problem.n_frames - 1):
        np.testing.assert_allclose(U[k], u, rtol=0, atol=1e-10 * np.abs(small_rect.U).max())
        np.testing.assert_allclose(V[k], v, rtol=0, atol=1e-10 * np.abs(small_rect.V).max())
        moved = bridge.advance(k, u, v, trajectory=True)
        np.testing.assert_allclose(W[k], moved.trajectory, rtol=0, atol=1e-10 * np.abs(moved.trajectory).max())
        u, v = moved.u_end, moved.v_end
    np.testing.assert_allclose(U[-1], u, rtol=0, atol=1e-10 * np.abs(small_rect.U).max())


def test_hermite_least_squares_equals_dense_lstsq_of_the_stacked_rows(small_rect, small_problem):
    form = DiscreteForm.build(small_problem)
    rows = [form.regression(k) for k in range(small_problem.n_frames - 1)]
    A = np.vstack([a.toarray() for a, _ in rows])
    b = np.concatenate([r for _, r in rows])
    dense = ref.least_squares(A, b)
    # The dense minimum-norm solution and ours (nearest theta0) differ only in invisible directions.
    ours = identify("ls", small_problem, IdentifierSettings(quadrature="hermite")).E
    np.testing.assert_allclose(A @ ours, A @ dense, rtol=1e-8, atol=1e-10 * np.abs(b).max())


def one_dof_oscillator(theta, n_frames=40, dt=0.2, u0=0.3):
    """A single triangle with only the x-dof of node 1 free: m u'' + theta k' u = 0."""
    mesh = Mesh(np.array([[0.0, 0.0], [1.0, 0.0], [0.0, 1.0]]), np.array([[0, 1, 2]]))
    model = ElasticModel.build(mesh, nu=0.3, density=2.0)
    times = dt * np.arange(n_frames + 1)
    U = np.zeros((len(times), 6))
    U[0, 2] = u0
    problem = IdentificationProblem(model, times, U, np.zeros_like(U), np.array([2]))
    k_unit = model.unit_stiffness[0, 2, 2]
    m = model.mass(lumped=True).diagonal()[2]
    return problem, k_unit, m


def test_cramer_rao_bound_of_a_one_dof_oscillator_matches_the_closed_form():
    theta, sigma_u, sigma_v, u0 = 50.0, 0.01, 0.05, 0.3
    problem, k_unit, m = one_dof_oscillator(np.array([theta]), u0=u0)
    substeps, dt = 10, problem.dt
    h = dt / substeps
    F = fisher_information(problem, np.array([theta]), sigma_u, sigma_v, substeps=substeps)
    # Newmark average acceleration: u_n = u0 cos(n w_h h), v_n = -w u0 sin(n w_h h), w_h = 2/h atan(w h / 2).
    w = np.sqrt(theta * k_unit / m)
    dw = w / (2 * theta)
    w_h = 2 / h * np.arctan(w * h / 2)
    dw_h = dw / (1 + (w * h / 2) ** 2)
    t = dt * np.arange(1, problem.n_frames)
    du = -u0 * np.sin(w_h * t) * t * dw_h
    dv = -u0 * (dw * np.sin(w_h * t) + w * np.cos(w_h * t) * t * dw_h)
    expected = np.sum(du**2) / sigma_u**2 + np.sum(dv**2) / sigma_v**2
    assert F[0, 0] == pytest.approx(expected, rel=1e-8)
    assert cramer_rao_bound(F).std[0] == pytest.approx(expected**-0.5, rel=1e-8)


def test_cramer_rao_bound_marks_invisible_elements_infinite(small_rect, small_problem):
    F = fisher_information(small_problem, small_rect.E, 0.01, 0.002)
    std = cramer_rao_bound(F).std
    assert np.isinf(std).sum() >= 2  # pairs of elements that share one free node by the fixed edge
    assert np.all(np.isfinite(std[small_rect.model.mesh.centroids()[:, 1] > 4.0]))


@pytest.mark.parametrize(
    "kwargs,word",
    [
        ({"gamma": 1.0}, "gamma"),
        ({"theta0": -5.0}, "theta0"),
        ({"theta0": float("nan")}, "theta0"),
        ({"prior_std": 0.0}, "prior_std"),
        ({"passes": 0}, "passes"),
        ({"measurement_std": (0.1,)}, "measurement_std"),
        ({"gamma": 0.9, "error_weight": 1.0}, "gamma"),
    ],
)
def test_bad_settings_raise_an_error_naming_the_setting(kwargs, word):
    with pytest.raises(ValueError, match=word):
        IdentifierSettings(**kwargs)


def test_measurements_with_nan_are_rejected_with_the_frame(small_rect):
    U = small_rect.U.copy()
    U[7, 11] = np.nan
    with pytest.raises(ValueError, match="frame 7"):
        rect.identification_problem(small_rect, U, small_rect.V)


def test_measurements_of_the_wrong_shape_are_rejected(small_rect):
    with pytest.raises(ValueError, match="U must have shape"):
        rect.identification_problem(small_rect, small_rect.U[:, :-2], small_rect.V)


def test_unknown_method_is_rejected(small_problem):
    with pytest.raises(ValueError, match="method"):
        identify("kalman", small_problem)


def test_npfsi_with_a_fixed_weight_too_large_stops_and_reports_the_frame(small_problem):
    result = identify("npfsi", small_problem, IdentifierSettings(q_form="fixed", error_weight=8.0, gamma=3.0))
    assert result.diagnostics["diverged"]
    assert "existence condition" in result.diagnostics["reason"] and "frame" in result.diagnostics["reason"]


def test_continuous_identification_form_reproduces_the_newmark_acceleration(small_rect, small_problem):
    # Newmark enforces M a + C v + K u = R at every step, so x' = (V, A) of the data must
    # equal F x + A_c(x) theta + B_c w with the true moduli (paper eq. (8)).
    from elastomap.stages.fem.assembly import rayleigh_damping
    from elastomap.stages.fem.solvers import newmark_average_acceleration
    from elastomap.stages.identify.problem import continuous_form

    model, E = small_rect.model, small_rect.E
    M = model.mass(lumped=True)
    K = model.stiffness(E)
    motion = rect.boundary_motion(model.mesh)
    dofs = np.sort(small_rect.prescribed)

    def prescribed(t):
        u, v = motion(t)
        return u, v, np.zeros_like(u)

    traj = newmark_average_acceleration(
        M, rayleigh_damping(M, K, rect.ALPHA, rect.BETA), K, small_rect.times[:12], substeps=10,
        prescribed=dofs, prescribed_motion=prescribed,
    )
    f = small_problem.free
    for k in (3, 11):
        form = continuous_form(small_problem, traj.U[k], traj.V[k])
        x = np.concatenate([traj.U[k, f], traj.V[k, f]])
        xdot = form.F @ x + form.A_c @ E + form.B_c_w
        np.testing.assert_allclose(xdot[: len(f)], traj.V[k, f], rtol=1e-12, atol=1e-14)
        np.testing.assert_allclose(xdot[len(f):], traj.A[k, f], rtol=1e-8, atol=1e-9 * np.abs(traj.A[k, f]).max())
    assert form.F.shape == (2 * len(f), 2 * len(f)) and form.A_c.shape == (2 * len(f), len(E))
