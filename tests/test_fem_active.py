"""The active-tension load against Lamé's ring with a uniform circumferential tension (plane strain).

With sigma = D eps + T c (x) c, radial equilibrium d sigma_rr/dr + (sigma_rr - sigma_tt)/r = 0 gives
u'' + u'/r - u/r^2 = T / ((lambda + 2 mu) r), so
    u_r(r) = T r ln r / (2 (lambda + 2 mu)) + C1 r + C2 / r,
with C1, C2 from sigma_rr(a) = -p and sigma_rr(b) = 0 (the tension is circumferential, so it adds
nothing to sigma_rr): a closed form independent of the FEM core.

Measured (a = 1, b = 2, E = 1, nu = 0.47, T = 1, 6-node annulus (2, 16) / (4, 32) / (8, 64)): max nodal
radial error relative to |u_r(a)| 6.1e-3 / 1.07e-3 / 1.53e-4 (orders 2.5, 2.8), with p = 0.2 too
1.50e-4 on the finest; the ring contracts (u_r(a) = -1.40 for T = 1). With the direction taken once
per element (at its centroid) instead of at each quadrature point the order dropped to 2 (1.9e-3).
"""
import numpy as np
import pytest

from elastomap.stages.fem.active import active_tension_matrix, ring_center
from elastomap.stages.fem.assembly import ElasticModel, pressure_load
from elastomap.stages.fem.elasticity import lame_parameters
from elastomap.stages.fem.mesh import annulus_mesh, boundary_edges, circle_projection, edges_within, to_quadratic
from elastomap.stages.fem.solvers import solve_static

A_IN, B_OUT, E, NU = 1.0, 2.0, 1.0, 0.47


def exact_ur(r, tension, pressure):
    lam, mu = lame_parameters(E, NU)
    k = tension / (2 * (lam + 2 * mu))

    def sigma_rr_terms(r):  # sigma_rr = particular + 2 (lam + mu) C1 - 2 mu C2 / r^2
        particular = k * ((2 * lam + 2 * mu) * np.log(r) + (lam + 2 * mu))
        return particular, 2 * (lam + mu), -2 * mu / r**2

    (pa, c1a, c2a), (pb, c1b, c2b) = sigma_rr_terms(A_IN), sigma_rr_terms(B_OUT)
    C1, C2 = np.linalg.solve([[c1a, c2a], [c1b, c2b]], [-pressure - pa, -pb])
    return k * r * np.log(r) + C1 * r + C2 / r


def ring(n_radial, n_circ):
    return to_quadratic(annulus_mesh(A_IN, B_OUT, n_radial, n_circ), project=circle_projection((A_IN, B_OUT)))


def radial_error(mesh, tension, pressure):
    """Max nodal |u_r - exact| / |exact u_r(a)| and the FEM's u_r at the inner surface."""
    model = ElasticModel.build(mesh, nu=NU, density=1.0)
    K = model.stiffness(np.full(mesh.n_elements, E))
    F = active_tension_matrix(mesh, np.zeros(2))
    f = F @ np.full(mesh.n_elements, tension)
    if pressure:
        f = f + pressure_load(mesh, edges_within(boundary_edges(mesh), mesh.boundary["inner"]), pressure)
    x, y = mesh.nodes.T
    r = np.hypot(x, y)
    # Mirror symmetry (n_circ % 4 == 0) removes the rigid motion as in test_fem_lame.
    on_x, on_y = np.flatnonzero(np.abs(y) < 1e-9 * r), np.flatnonzero(np.abs(x) < 1e-9 * r)
    u = solve_static(K, f, np.concatenate([2 * on_x + 1, 2 * on_y]), 0.0).reshape(-1, 2)
    ur = (u[:, 0] * x + u[:, 1] * y) / r
    inner = np.abs(r - A_IN) < 1e-9
    return np.abs(ur - exact_ur(r, tension, pressure)).max() / abs(exact_ur(A_IN, tension, pressure)), ur[inner].mean()


@pytest.mark.parametrize("tension, pressure", [(1.0, 0.0), (1.0, 0.2), (0.0, 0.2)])
def test_active_tension_on_a_ring_matches_lame_with_a_uniform_tension(tension, pressure):
    coarse, _ = radial_error(ring(4, 32), tension, pressure)
    fine, inner_ur = radial_error(ring(8, 64), tension, pressure)
    assert fine < 3e-4, fine
    assert np.log2(coarse / fine) > 2.4, (coarse, fine)  # converges at about the 6-node order (2.8)
    assert np.isclose(inner_ur, exact_ur(A_IN, tension, pressure), rtol=1e-3)


def test_a_positive_tension_pulls_the_wall_inwards():
    _, inner_ur = radial_error(ring(4, 32), 1.0, 0.0)
    assert inner_ur < 0


def test_the_active_load_is_self_equilibrated_and_linear_in_the_tensions():
    mesh = ring(2, 16)
    F = active_tension_matrix(mesh)
    rng = np.random.default_rng(0)
    T = rng.uniform(0, 2, mesh.n_elements)
    f = (F @ T).reshape(-1, 2)
    # No net force and no net moment: an internal stress cannot move the body's centre.
    assert np.allclose(f.sum(axis=0), 0, atol=1e-12)
    assert abs(np.sum(mesh.nodes[:, 0] * f[:, 1] - mesh.nodes[:, 1] * f[:, 0])) < 1e-12
    assert np.allclose(F @ (2 * T), 2 * (F @ T))


def test_three_node_elements_and_the_default_centre():
    mesh = annulus_mesh(A_IN, B_OUT, 2, 16)
    assert active_tension_matrix(mesh).shape == (mesh.n_dofs, mesh.n_elements)
    assert np.allclose(ring_center(mesh), 0, atol=1e-12)

