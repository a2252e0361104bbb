"""Lamé's thick-walled cylinder under internal pressure (plane strain) against the FEM core.

Exact solution (inner radius a, outer b, internal pressure p, free outer surface):
    u_r(r) = A r + B / r,  A = p a^2 (1 + nu)(1 - 2 nu) / (E (b^2 - a^2)),
                           B = p a^2 b^2 (1 + nu) / (E (b^2 - a^2)),  u_theta = 0.
The error measure is the largest nodal radial-displacement error relative to u_r(a).

Measured (a = 1, b = 2, E = 1, p = 1):

checkerboard ring of ``annulus_mesh`` (n_radial, n_circ) = (2, 16), (4, 32), (8, 64):
  6-node, nu = 0.49: 8.66e-3, 1.32e-3, 1.80e-4 -> observed orders 2.71, 2.87
  3-node, nu = 0.3 : 1.32e-1, 3.83e-2, 1.01e-2 -> observed orders 1.78, 1.92
  3-node, (4, 32), nu = 0.3 / 0.49 / 0.499 / 0.4999: 0.0383 / 0.0620 / 0.0643 / 0.0645:
  the alternating diagonals keep 3-node triangles from locking (ratio 1.68 at 0.499).

ring with every quadrilateral cut along the same diagonal, (4, 32), rigid motion removed:
  3-node, nu = 0.3 / 0.49 / 0.499: 0.0372 / 0.254 / 0.457 -> locking ratio 12.3 at 0.499
  3-node, nu = 0.499 at (2, 16), (4, 32), (8, 64): 0.495, 0.457, 0.357 (orders 0.12, 0.36)
  3-node, nu = 0.3   at the same meshes: 0.125, 0.0372, 0.0098 (orders 1.75, 1.92)
"""
import numpy as np
import pytest

from elastomap.stages.fem.assembly import ElasticModel, pressure_load
from elastomap.stages.fem.mesh import Mesh, annulus_mesh, boundary_edges, circle_projection, edges_within, to_quadratic
from elastomap.stages.fem.solvers import solve_static

A_IN, B_OUT, P, E = 1.0, 2.0, 1.0, 1.0


def exact_ur(r, nu):
    d = E * (B_OUT**2 - A_IN**2)
    return P * A_IN**2 * (1 + nu) * (1 - 2 * nu) / d * r + P * A_IN**2 * B_OUT**2 * (1 + nu) / d / r


project_onto_circles = circle_projection((A_IN, B_OUT))


def uniform_diagonal_ring(n_radial, n_circ):
    """The nodes of ``annulus_mesh`` with every cell cut along the same diagonal."""
    m = annulus_mesh(A_IN, B_OUT, n_radial, n_circ)
    j, i = np.meshgrid(np.arange(n_radial), np.arange(n_circ), indexing="ij")
    i, j = i.ravel(), j.ravel()
    ip = (i + 1) % n_circ
    n00, n10 = j * n_circ + i, j * n_circ + ip
    n01, n11 = (j + 1) * n_circ + i, (j + 1) * n_circ + ip
    tri = np.stack([np.column_stack([n00, n01, n11]), np.column_stack([n00, n11, n10])], axis=1)
    return Mesh(m.nodes, tri.reshape(-1, 3), m.boundary)


def ring(n_radial, n_circ, order, pattern="checkerboard"):
    m = annulus_mesh(A_IN, B_OUT, n_radial, n_circ) if pattern == "checkerboard" else uniform_diagonal_ring(n_radial, n_circ)
    return m if order == 1 else to_quadratic(m, project=project_onto_circles)


def lame_error(mesh, nu, supports="symmetry"):
    """Max nodal |u_r - u_r exact| / u_r(a) of the pressurised ring."""
    K = ElasticModel.build(mesh, nu=nu, density=1.0).stiffness(np.full(mesh.n_elements, E))
    f = pressure_load(mesh, edges_within(boundary_edges(mesh), mesh.boundary["inner"]), P)
    x, y = mesh.nodes.T
    r = np.hypot(x, y)
    exact = np.column_stack([exact_ur(r, nu) * x / r, exact_ur(r, nu) * y / r]).ravel()
    if supports == "symmetry":
        # Mirror-symmetric mesh (n_circ % 4 == 0): nodes on the x axis have v = 0, nodes on the
        # y axis u = 0, in the discrete solution as in the exact one; this removes rigid motion.
        on_x = np.flatnonzero(np.abs(y) < 1e-9 * r)
        on_y = np.flatnonzero(np.abs(x) < 1e-9 * r)
        assert len(on_x) and len(on_y)
        u = solve_static(K, f, np.concatenate([2 * on_x + 1, 2 * on_y]), 0.0)
    else:
        # No mirror symmetry: hold the rigid motion with three dofs, then remove the rigid
        # motion that best fits the exact field (nodal least squares).
        inner = np.flatnonzero(np.abs(r - A_IN) < 1e-9)
        i0 = inner[np.argmax(x[inner])]
        i1 = inner[np.argmin(x[inner])]
        u = solve_static(K, f, [2 * i0, 2 * i0 + 1, 2 * i1 + 1], 0.0)
        R = np.zeros((mesh.n_dofs, 3))
        R[0::2, 0], R[1::2, 1], R[0::2, 2], R[1::2, 2] = 1.0, 1.0, -y, x
        u = u - R @ np.linalg.lstsq(R, u - exact, rcond=None)[0]
    U = u.reshape(-1, 2)
    ur = (U[:, 0] * x + U[:, 1] * y) / r
    return np.abs(ur - exact_ur(r, nu)).max() / exact_ur(A_IN, nu)


REFINEMENTS = [(2, 16), (4, 32), (8, 64)]  # finest: 6-node, 4352 dofs


@pytest.fixture(scope="module")
def p2_errors_nu049():
    return np.array([lame_error(ring(nr, nc, 2), 0.49) for nr, nc in REFINEMENTS])


def test_six_node_lame_error_converges_at_order_at_least_2p5_at_nu_049(p2_errors_nu049):
    orders = np.log2(p2_errors_nu049[:-1] / p2_errors_nu049[1:])
    # measured 2.71, 2.87 (the nodal max error including midside nodes, ~h^3)
    assert np.all(orders >= 2.5), orders


def test_six_node_lame_error_is_below_1e_3_on_the_finest_ring_at_nu_049(p2_errors_nu049):
    # measured 1.80e-4
    assert p2_errors_nu049[-1] < 1e-3


def test_three_node_lame_error_converges_at_second_order_at_nu_03():
    errors = np.array([lame_error(ring(nr, nc, 1), 0.3) for nr, nc in REFINEMENTS])
    orders = np.log2(errors[:-1] / errors[1:])
    # measured 1.78, 1.92
    assert np.all(orders >= 1.6), orders


def test_three_node_triangles_lock_at_nu_0499_on_a_uniform_diagonal_ring():
    mesh = ring(4, 32, 1, pattern="uniform")
    e03 = lame_error(mesh, 0.3, supports="rigid-fit")
    e0499 = lame_error(mesh, 0.499, supports="rigid-fit")
    # measured 0.0372 and 0.457: ratio 12.3
    assert e0499 > 5 * e03, (e03, e0499)
    assert e0499 > 0.3  # about half of the wall's displacement is lost


def test_three_node_convergence_stalls_at_nu_0499_on_a_uniform_diagonal_ring():
    orders = {}
    for nu in (0.3, 0.499):
        e = np.array([lame_error(ring(nr, nc, 1, pattern="uniform"), nu, supports="rigid-fit") for nr, nc in REFINEMENTS])
        orders[nu] = np.log2(e[:-1] / e[1:])
    # measured: nu = 0.3 -> 1.75, 1.92; nu = 0.499 -> 0.12, 0.36
    assert np.all(orders[0.3] >= 1.5), orders
    assert np.all(orders[0.499] <= 0.6), orders


def test_checkerboard_ring_keeps_three_node_triangles_from_locking_at_nu_0499():
    # The contrast to the uniform-diagonal ring: annulus_mesh's alternating diagonals leave
    # the 3-node error nearly independent of nu (measured 0.0383 -> 0.0643, ratio 1.68).
    mesh = ring(4, 32, 1)
    ratio = lame_error(mesh, 0.499) / lame_error(mesh, 0.3)
    assert 1.0 < ratio < 2.5, ratio


def test_symmetry_supports_and_rigid_fit_agree_on_the_mirror_symmetric_ring():
    # On the checkerboard ring both ways of removing rigid motion give the same error
    # (measured identical to 1e-12), so the uniform-ring numbers are comparable.
    mesh = ring(2, 16, 2)
    e_sym = lame_error(mesh, 0.3, supports="symmetry")
    e_fit = lame_error(mesh, 0.3, supports="rigid-fit")
    assert abs(e_sym - e_fit) <= 1e-8 * e_sym
