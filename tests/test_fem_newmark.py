"""Newmark average acceleration (beta = 1/4, gamma = 1/2) in ``stages.fem.solvers``.

Ground truth: the scheme's closed-form discrete solution for one degree of freedom, an
independent 2x2 trapezoidal-rule recurrence for forced/damped/prescribed cases (Newmark
average acceleration is the trapezoidal rule on the first-order form z' = (v, M^-1 (f - C v
- K u))), scipy's generalized eigenproblem for modes, energy conservation, and the static
solution for slowly applied motion.
"""
import numpy as np
import pytest
import scipy.linalg as sla
import scipy.sparse as sp

from elastomap.stages.fem.assembly import ElasticModel, pressure_load, rayleigh_damping
from elastomap.stages.fem.mesh import boundary_edges, edges_within, rectangle_mesh, to_quadratic
from elastomap.stages.fem.solvers import free_dofs, newmark_average_acceleration, solve_static


def one_dof(value):
    return sp.csr_matrix(np.array([[float(value)]]))


def trapezoidal_reference(m, c, k, h, n_steps, u0, v0, forcing):
    """Independent trapezoidal rule for m a + c v + k u = forcing(t), z = (u, v)."""
    A = np.array([[0.0, 1.0], [-k / m, -c / m]])
    left = np.eye(2) - 0.5 * h * A
    right = np.eye(2) + 0.5 * h * A
    z = np.array([u0, v0], dtype=float)
    out = [z.copy()]
    for n in range(n_steps):
        g = 0.5 * h * np.array([0.0, (forcing(n * h) + forcing((n + 1) * h)) / m])
        z = np.linalg.solve(left, right @ z + g)
        out.append(z.copy())
    return np.array(out)


# ----------------------------------------------------------------- single-dof closed form


@pytest.mark.parametrize("substeps", [1, 4])
def test_single_dof_free_vibration_follows_discrete_closed_form(substeps):
    # The amplification of the trapezoidal rule has eigenvalues exp(+-i theta) with
    # tan(theta / 2) = w h / 2, so from (u0, 0): u_n = u0 cos(n theta), v_n = -u0 w sin(n theta),
    # a_n = -w^2 u_n; theta = w_h h with w_h = (2 / h) arctan(w h / 2).
    m, k, u0 = 2.0, 50.0, 0.3
    w = np.sqrt(k / m)
    frame = 0.4
    h = frame / substeps
    times = frame * np.arange(151)
    traj = newmark_average_acceleration(one_dof(m), one_dof(0.0), one_dof(k), times, substeps=substeps, u0=[u0])
    theta = 2 * np.arctan(w * h / 2)
    n = substeps * np.arange(len(times))
    np.testing.assert_allclose(traj.U[:, 0], u0 * np.cos(n * theta), rtol=0, atol=1e-10 * u0)
    np.testing.assert_allclose(traj.V[:, 0], -u0 * w * np.sin(n * theta), rtol=0, atol=1e-10 * u0 * w)
    np.testing.assert_allclose(traj.A[:, 0], -w * w * u0 * np.cos(n * theta), rtol=0, atol=1e-10 * u0 * w * w)
    # the period elongation is visible, so the closed form is not just the exact cos(w t)
    assert np.abs(traj.U[:, 0] - u0 * np.cos(w * times)).max() > 1e-2 * u0


def test_single_dof_step_load_from_rest_follows_discrete_closed_form():
    # w = u - F/k obeys the free recurrence from w0 = -F/k: u_n = (F/k) (1 - cos(n theta)).
    m, k, F, h = 1.5, 24.0, 0.8, 0.05
    w = np.sqrt(k / m)
    times = h * np.arange(301)
    traj = newmark_average_acceleration(
        one_dof(m), one_dof(0.0), one_dof(k), times, substeps=1, load=lambda t: np.array([F])
    )
    theta = 2 * np.arctan(w * h / 2)
    np.testing.assert_allclose(traj.U[:, 0], F / k * (1 - np.cos(np.arange(301) * theta)), rtol=0, atol=1e-10 * F / k)


def test_single_dof_damped_forced_motion_matches_independent_trapezoidal_recurrence():
    m, c, k, h = 1.2, 0.7, 30.0, 0.03
    force = lambda t: 2.0 * np.sin(3.0 * t) + 0.5
    times = h * 5 * np.arange(81)
    traj = newmark_average_acceleration(
        one_dof(m), one_dof(c), one_dof(k), times, substeps=5,
        load=lambda t: np.array([force(t)]), u0=[0.1], v0=[-0.4],
    )
    ref = trapezoidal_reference(m, c, k, h, 5 * 80, 0.1, -0.4, force)[::5]
    scale = np.abs(ref).max(axis=0)
    np.testing.assert_allclose(traj.U[:, 0], ref[:, 0], rtol=0, atol=1e-12 * scale[0])
    np.testing.assert_allclose(traj.V[:, 0], ref[:, 1], rtol=0, atol=1e-12 * scale[1])
    # the acceleration satisfies the equation of motion at every frame
    resid = m * traj.A[:, 0] + c * traj.V[:, 0] + k * traj.U[:, 0] - force(times)
    assert np.abs(resid).max() <= 1e-11 * k * scale[0]


# ---------------------------------------------------------------- finite element systems


@pytest.fixture(scope="module")
def clamped_plate():
    """6-node rectangle clamped on its left side: (M consistent, M lumped, K, prescribed)."""
    mesh = to_quadratic(rectangle_mesh(4, 2, 1))
    model = ElasticModel.build(mesh, nu=0.3, density=1.0)
    K = model.stiffness(np.random.default_rng(0).uniform(1.0, 3.0, mesh.n_elements))
    left = mesh.boundary["left"]
    prescribed = np.concatenate([2 * left, 2 * left + 1])
    return mesh, model.mass(lumped=False), model.mass(lumped=True), K, prescribed


@pytest.mark.parametrize("lumped", [False, True])
def test_undamped_free_vibration_conserves_total_energy(clamped_plate, lumped):
    mesh, Mc, Ml, K, prescribed = clamped_plate
    M = Ml if lumped else Mc
    rng = np.random.default_rng(1)
    free = free_dofs(mesh.n_dofs, prescribed)
    u0 = np.zeros(mesh.n_dofs)
    v0 = np.zeros(mesh.n_dofs)
    u0[free] = rng.normal(size=len(free)) * 1e-2
    v0[free] = rng.normal(size=len(free)) * 1e-2
    times = 0.5 * np.arange(401)
    traj = newmark_average_acceleration(M, sp.csr_matrix(M.shape), K, times, substeps=3, prescribed=prescribed, u0=u0, v0=v0)
    energy = 0.5 * np.einsum("ti,ti->t", traj.V, traj.V @ M) + 0.5 * np.einsum("ti,ti->t", traj.U, traj.U @ K)
    # 1200 steps; exact for linear systems up to round-off: measured drift 6e-14 (consistent),
    # 3e-14 (lumped)
    assert np.abs(energy / energy[0] - 1).max() <= 1e-10
    assert np.all(traj.U[:, prescribed] == 0)
    # the motion is not trivial: potential and kinetic energy trade places
    potential = 0.5 * np.einsum("ti,ti->t", traj.U, traj.U @ K)
    assert potential.max() - potential.min() > 0.1 * energy[0]


def test_damped_free_vibration_loses_energy_monotonically(clamped_plate):
    mesh, M, _, K, prescribed = clamped_plate
    free = free_dofs(mesh.n_dofs, prescribed)
    u0 = np.zeros(mesh.n_dofs)
    u0[free] = np.random.default_rng(2).normal(size=len(free)) * 1e-2
    C = rayleigh_damping(M, K, 0.05, 0.01)
    traj = newmark_average_acceleration(M, C, K, 0.5 * np.arange(101), substeps=2, prescribed=prescribed, u0=u0)
    energy = 0.5 * np.einsum("ti,ti->t", traj.V, traj.V @ M) + 0.5 * np.einsum("ti,ti->t", traj.U, traj.U @ K)
    assert np.all(np.diff(energy) <= 1e-14 * energy[0])
    assert energy[-1] < 0.5 * energy[0]


@pytest.mark.parametrize("mode", [0, 5])
def test_free_vibration_in_a_mode_follows_its_discrete_closed_form(clamped_plate, mode):
    mesh, M, _, K, prescribed = clamped_plate
    free = free_dofs(mesh.n_dofs, prescribed)
    w2, phi = sla.eigh(K[free][:, free].toarray(), M[free][:, free].toarray())
    w = np.sqrt(w2[mode])
    h = 0.7 / w  # w h = 0.7, a coarse step: the discrete frequency differs visibly from w
    u0 = np.zeros(mesh.n_dofs)
    u0[free] = phi[:, mode] / np.abs(phi[:, mode]).max()
    times = 2 * h * np.arange(60)
    traj = newmark_average_acceleration(M, sp.csr_matrix(M.shape), K, times, substeps=2, prescribed=prescribed, u0=u0)
    theta = 2 * np.arctan(w * h / 2)
    expected = np.cos(2 * np.arange(60) * theta)[:, None] * u0[None, :]
    # measured 1.4e-11 (mode 0), 1.0e-13 (mode 5); against cos(w t) the error is 1.99
    assert np.abs(traj.U - expected).max() <= 1e-9


def test_frame_substeps_equal_the_same_steps_taken_as_frames(clamped_plate):
    mesh, M, _, K, prescribed = clamped_plate
    C = rayleigh_damping(M, K, 0.02, 0.005)
    f = pressure_load(mesh, edges_within(boundary_edges(mesh), mesh.boundary["right"]), 0.01)
    load = lambda t: f * np.sin(0.3 * t)
    motion = lambda t: (
        1e-3 * np.sin(0.2 * t) * np.ones(len(prescribed)),
        2e-4 * np.cos(0.2 * t) * np.ones(len(prescribed)),
        -4e-5 * np.sin(0.2 * t) * np.ones(len(prescribed)),
    )
    coarse = newmark_average_acceleration(M, C, K, 1.0 * np.arange(31), substeps=4, load=load, prescribed=prescribed, prescribed_motion=motion)
    fine = newmark_average_acceleration(M, C, K, 0.25 * np.arange(121), substeps=1, load=load, prescribed=prescribed, prescribed_motion=motion)
    for name in ("U", "V", "A"):
        a, b = getattr(coarse, name), getattr(fine, name)[::4]
        assert np.abs(a - b).max() <= 1e-10 * np.abs(b).max(), name


# --------------------------------------------------------------------- prescribed motion


def test_prescribed_dofs_follow_the_given_motion_exactly_at_every_frame(clamped_plate):
    mesh, M, _, K, prescribed = clamped_plate
    C = rayleigh_damping(M, K, 0.1, 0.01)
    y = mesh.nodes[prescribed // 2, 1]
    om = 0.4
    motion = lambda t: (
        1e-2 * y * np.sin(om * t),
        1e-2 * y * om * np.cos(om * t),
        -1e-2 * y * om * om * np.sin(om * t),
    )
    times = 0.3 + 0.5 * np.arange(41)
    u0 = np.full(mesh.n_dofs, 7.0)  # prescribed entries of the initial state are overwritten
    traj = newmark_average_acceleration(M, C, K, times, substeps=3, prescribed=prescribed, prescribed_motion=motion, u0=u0)
    np.testing.assert_array_equal(traj.times, times)
    expect = [np.array([motion(t)[i] for t in times]) for i in range(3)]
    for got, exp in zip((traj.U, traj.V, traj.A), expect):
        np.testing.assert_allclose(got[:, prescribed], exp, rtol=0, atol=1e-13 * np.abs(exp).max())
    free = free_dofs(mesh.n_dofs, prescribed)
    assert np.all(traj.U[0, free] == 7.0)  # free entries of u0 are kept
    assert np.abs(traj.U[1:, free]).max() > 0


def test_prescribed_motion_drives_the_free_dof_through_mass_damping_and_stiffness_coupling():
    # Two dofs, dof 0 prescribed: the free equation is
    #   m a1 + c v1 + k u1 = -mc a_p - cc v_p + k u_p,
    # which the independent trapezoidal recurrence integrates with that forcing.
    m, mc, c, cc, k = 2.0, 0.3, 0.4, -0.1, 18.0
    M = sp.csr_matrix([[1.0, mc], [mc, m]])
    C = sp.csr_matrix([[0.2, cc], [cc, c]])
    K = sp.csr_matrix([[k, -k], [-k, k]])
    om = 1.7
    up = lambda t: 0.2 * np.sin(om * t)
    vp = lambda t: 0.2 * om * np.cos(om * t)
    ap = lambda t: -0.2 * om * om * np.sin(om * t)
    motion = lambda t: (np.array([up(t)]), np.array([vp(t)]), np.array([ap(t)]))
    h = 0.02
    times = h * 2 * np.arange(101)
    traj = newmark_average_acceleration(M, C, K, times, substeps=2, prescribed=[0], prescribed_motion=motion, u0=[0.0, 0.05])
    forcing = lambda t: -mc * ap(t) - cc * vp(t) + k * up(t)
    # the initial state: u1 = 0.05, v1 = 0 (dof 0's values come from the motion)
    ref = trapezoidal_reference(m, c, k, h, 200, 0.05, 0.0, forcing)[::2]
    scale = np.abs(ref).max(axis=0)
    np.testing.assert_allclose(traj.U[:, 1], ref[:, 0], rtol=0, atol=1e-12 * scale[0])
    np.testing.assert_allclose(traj.V[:, 1], ref[:, 1], rtol=0, atol=1e-12 * scale[1])


# ------------------------------------------------------------------------ static limit


@pytest.fixture(scope="module")
def slow_setup():
    """3-node 2 x 4 column, bottom clamped; lowest period T1 of the clamped column."""
    mesh = rectangle_mesh(2, 4, 1)
    model = ElasticModel.build(mesh, nu=0.3, density=1.0)
    K = model.stiffness(np.ones(mesh.n_elements))
    M = model.mass(lumped=False)
    return mesh, M, K


def _lowest_omega(M, K, prescribed):
    free = free_dofs(M.shape[0], prescribed)
    return np.sqrt(sla.eigh(K[free][:, free].toarray(), M[free][:, free].toarray(), eigvals_only=True)[0])


def _smoothstep(t, T):
    """s(t) = 3 tau^2 - 2 tau^3, tau = t / T clipped at 1; returns (s, s', s'')."""
    if t >= T:
        return 1.0, 0.0, 0.0
    tau = t / T
    return 3 * tau**2 - 2 * tau**3, (6 * tau - 6 * tau**2) / T, (6 - 12 * tau) / T**2


@pytest.mark.parametrize("n_ramp_periods, tol", [(20, 1e-6), (0.2, None)])
def test_slow_prescribed_ramp_with_damping_ends_at_the_static_solution(slow_setup, n_ramp_periods, tol):
    mesh, M, K = slow_setup
    bottom, top = mesh.boundary["bottom"], mesh.boundary["top"]
    prescribed = np.concatenate([2 * bottom, 2 * bottom + 1, 2 * top + 1])
    w1 = _lowest_omega(M, K, prescribed)
    T1 = 2 * np.pi / w1
    C = rayleigh_damping(M, K, 2 * 0.1 * w1, 0.0)  # 10 % of critical in the lowest mode
    d = 0.1
    ramp = n_ramp_periods * T1
    zero = np.zeros(2 * len(bottom))

    def motion(t):
        s = _smoothstep(t, ramp)
        return tuple(np.concatenate([zero, np.full(len(top), d * si)]) for si in s)

    hold = 10 * T1 if tol is not None else 0.0
    times = np.linspace(0.0, ramp + hold, 201)
    traj = newmark_average_acceleration(M, C, K, times, substeps=10, prescribed=prescribed, prescribed_motion=motion)
    static = solve_static(K, np.zeros(mesh.n_dofs), prescribed, motion(times[-1])[0])
    err = np.abs(traj.U[-1] - static).max() / np.abs(static).max()
    if tol is not None:
        # measured 1.9e-8 (ramp 20 T1, hold 10 T1, 10 % damping)
        assert err <= tol
    else:
        # a ramp of 0.2 T1 with no hold leaves a dynamic response far from static (measured 0.21)
        assert err > 1e-2


def test_slowly_applied_pressure_with_damping_ends_at_the_static_solution(slow_setup):
    mesh, M, K = slow_setup
    bottom = mesh.boundary["bottom"]
    prescribed = np.concatenate([2 * bottom, 2 * bottom + 1])
    w1 = _lowest_omega(M, K, prescribed)
    T1 = 2 * np.pi / w1
    C = rayleigh_damping(M, K, 2 * 0.1 * w1, 0.0)
    f = pressure_load(mesh, edges_within(boundary_edges(mesh), mesh.boundary["top"]), 0.05)
    ramp = 20 * T1
    times = np.linspace(0.0, ramp + 10 * T1, 201)
    traj = newmark_average_acceleration(M, C, K, times, substeps=10, prescribed=prescribed, load=lambda t: f * _smoothstep(t, ramp)[0])
    static = solve_static(K, f, prescribed, 0.0)
    # measured 6.0e-8
    assert np.abs(traj.U[-1] - static).max() <= 1e-6 * np.abs(static).max()


# -------------------------------------------------------------------------- bad input


def test_newmark_rejects_nonuniform_frames_and_zero_substeps():
    M, C, K = one_dof(1.0), one_dof(0.0), one_dof(1.0)
    with pytest.raises(ValueError, match="uniformly"):
        newmark_average_acceleration(M, C, K, np.array([0.0, 1.0, 3.0]))
    with pytest.raises(ValueError, match="substeps"):
        newmark_average_acceleration(M, C, K, np.array([0.0, 1.0]), substeps=0)
    with pytest.raises(ValueError, match="times"):
        newmark_average_acceleration(M, C, K, np.array([0.0]))
