"""Reference-element pieces of the FEM core and the mesh builders.

Ground truth: closed-form integrals on the reference triangle, the defining properties of
Lagrange bases, central finite differences, and elementary geometry computed here
independently of ``stages.fem``.
"""
from math import factorial

import numpy as np
import pytest

from elastomap.stages.fem.elements import physical_gradients, shape_functions, triangle_quadrature
from elastomap.stages.fem.mesh import (
    Mesh,
    annulus_mesh,
    boundary_edges,
    circle_projection,
    edges_within,
    rectangle_mesh,
    to_quadratic,
)

# Reference nodes in the project's ordering [v0, v1, v2, m01, m12, m20].
REF_NODES = {
    1: np.array([[0.0, 0.0], [1.0, 0.0], [0.0, 1.0]]),
    2: np.array([[0.0, 0.0], [1.0, 0.0], [0.0, 1.0], [0.5, 0.0], [0.5, 0.5], [0.0, 0.5]]),
}


def random_reference_points(rng, n):
    """Uniform random points inside the reference triangle."""
    p = rng.random((n, 2))
    flip = p.sum(axis=1) > 1
    p[flip] = 1 - p[flip]
    return p


def tri_area(p):
    """Signed area of triangles p (..., 3, 2), computed here independently."""
    return 0.5 * (
        (p[..., 1, 0] - p[..., 0, 0]) * (p[..., 2, 1] - p[..., 0, 1])
        - (p[..., 2, 0] - p[..., 0, 0]) * (p[..., 1, 1] - p[..., 0, 1])
    )


# --------------------------------------------------------------------------- quadrature


@pytest.mark.parametrize("degree", [1, 2, 4])
def test_quadrature_integrates_all_monomials_up_to_its_degree_exactly(degree):
    q = triangle_quadrature(degree)
    xi, eta = q.points[:, 0], q.points[:, 1]
    for a in range(degree + 1):
        for b in range(degree + 1 - a):
            exact = factorial(a) * factorial(b) / factorial(a + b + 2)
            approx = np.sum(q.weights * xi**a * eta**b)
            assert abs(approx - exact) <= 1e-12, (a, b, approx, exact)


@pytest.mark.parametrize("degree", [1, 2, 4])
def test_quadrature_points_lie_inside_reference_triangle_with_positive_weights(degree):
    q = triangle_quadrature(degree)
    assert np.all(q.weights > 0)
    assert np.all(q.points >= 0) and np.all(q.points.sum(axis=1) <= 1)


def test_degree_two_rule_is_not_exact_for_degree_three_so_the_monomial_check_can_fail():
    # Guards the monomial test itself: one degree too high must show a visible error.
    q = triangle_quadrature(2)
    exact = factorial(3) / factorial(5)
    assert abs(np.sum(q.weights * q.points[:, 0] ** 3) - exact) > 1e-4


def test_quadrature_rejects_unsupported_degree():
    with pytest.raises(ValueError, match="degree"):
        triangle_quadrature(5)


# ---------------------------------------------------------------------- shape functions


@pytest.mark.parametrize("order", [1, 2])
def test_shape_functions_partition_of_unity_and_gradients_sum_to_zero(order):
    pts = random_reference_points(np.random.default_rng(0), 50)
    N, dN = shape_functions(order, pts)
    assert N.shape == (50, 3 * order) and dN.shape == (50, 3 * order, 2)
    np.testing.assert_allclose(N.sum(axis=1), 1.0, rtol=0, atol=1e-14)
    np.testing.assert_allclose(dN.sum(axis=1), 0.0, rtol=0, atol=1e-13)


@pytest.mark.parametrize("order", [1, 2])
def test_shape_functions_are_kronecker_delta_at_their_nodes(order):
    N, _ = shape_functions(order, REF_NODES[order])
    np.testing.assert_allclose(N, np.eye(3 * order), rtol=0, atol=1e-15)


@pytest.mark.parametrize("order", [1, 2])
def test_shape_function_gradients_equal_central_finite_differences(order):
    # Central differences are exact for quadratics; only round-off ~ eps/step remains.
    pts = random_reference_points(np.random.default_rng(1), 20) * 0.9 + 0.03
    _, dN = shape_functions(order, pts)
    step = 1e-4
    for j in range(2):
        e = np.zeros(2)
        e[j] = step
        fd = (shape_functions(order, pts + e)[0] - shape_functions(order, pts - e)[0]) / (2 * step)
        np.testing.assert_allclose(dN[:, :, j], fd, rtol=0, atol=1e-10)


@pytest.mark.parametrize("order", [1, 2])
def test_shape_functions_interpolate_complete_polynomials_of_their_order_exactly(order):
    rng = np.random.default_rng(2)
    pts = random_reference_points(rng, 30)
    N, dN = shape_functions(order, pts)
    c = rng.normal(size=6)

    def poly(p):
        x, y = p[:, 0], p[:, 1]
        val = c[0] + c[1] * x + c[2] * y
        if order == 2:
            val = val + c[3] * x * x + c[4] * x * y + c[5] * y * y
        return val

    def grad(p):
        x, y = p[:, 0], p[:, 1]
        g = np.column_stack([np.full_like(x, c[1]), np.full_like(x, c[2])])
        if order == 2:
            g = g + np.column_stack([2 * c[3] * x + c[4] * y, c[4] * x + 2 * c[5] * y])
        return g

    nodal = poly(REF_NODES[order])
    np.testing.assert_allclose(N @ nodal, poly(pts), rtol=0, atol=1e-13)
    np.testing.assert_allclose(np.einsum("qnj,n->qj", dN, nodal), grad(pts), rtol=0, atol=1e-12)


def test_shape_functions_reject_order_three():
    with pytest.raises(ValueError, match="order"):
        shape_functions(3, REF_NODES[1])


def test_physical_gradients_of_linear_triangle_match_the_closed_form():
    # dN_i/dx = (y_j - y_k) / 2A, dN_i/dy = (x_k - x_j) / 2A for (i, j, k) cyclic.
    X = np.array([[0.3, -0.2], [2.1, 0.4], [0.9, 1.7]])
    A = tri_area(X)
    expected = np.empty((3, 2))
    for i in range(3):
        j, k = (i + 1) % 3, (i + 2) % 3
        expected[i] = [(X[j, 1] - X[k, 1]) / (2 * A), (X[k, 0] - X[j, 0]) / (2 * A)]
    dNdx, w = physical_gradients(X, np.array([[0, 1, 2]]), triangle_quadrature(2))
    for q in range(3):
        np.testing.assert_allclose(dNdx[0, q], expected, rtol=0, atol=1e-14)
    assert abs(w.sum() - A) <= 1e-14


def test_physical_gradients_reject_inverted_element():
    X = np.array([[0.0, 0.0], [1.0, 0.0], [0.0, 1.0]])
    with pytest.raises(ValueError, match="inverted"):
        physical_gradients(X, np.array([[0, 2, 1]]), triangle_quadrature(1))


# ------------------------------------------------------------------------ mesh builders


def test_rectangle_mesh_16_by_28_step_2_has_9_by_15_nodes_and_224_ccw_triangles():
    m = rectangle_mesh(16, 28, 2)
    assert m.nodes.shape == (9 * 15, 2)
    assert m.elements.shape == (224, 3)
    areas = tri_area(m.nodes[m.elements])
    assert np.all(areas > 0)
    np.testing.assert_allclose(areas, 2.0, rtol=1e-14)  # every triangle is half a 2 x 2 square
    assert len(np.unique(np.sort(m.elements, axis=1), axis=0)) == 224
    for name, axis, value, count in [("bottom", 1, 0, 9), ("top", 1, 28, 9), ("left", 0, 0, 15), ("right", 0, 16, 15)]:
        ids = m.boundary[name]
        assert len(ids) == count
        np.testing.assert_allclose(m.nodes[ids, axis], value, atol=1e-12)


def test_rectangle_mesh_diagonals_alternate_like_a_checkerboard():
    h = 2.0
    m = rectangle_mesh(16, 28, h)
    p = m.nodes[m.elements]  # (Ne, 3, 2)
    cell = np.floor(p.mean(axis=1) / h).astype(int)  # (i, j) of the square holding each triangle
    # The diagonal is the triangle's longest edge; its direction is +1 (/) or -1 (\).
    edges = np.stack([p[:, 1] - p[:, 0], p[:, 2] - p[:, 1], p[:, 0] - p[:, 2]], axis=1)
    longest = edges[np.arange(len(p)), np.argmax(np.linalg.norm(edges, axis=2), axis=1)]
    slope = np.sign(longest[:, 0] * longest[:, 1]).astype(int)
    grid = np.zeros((8, 14), dtype=int)
    for (i, j), s in zip(cell, slope):
        assert grid[i, j] in (0, s), "the two triangles of a square share its diagonal"
        grid[i, j] = s
    assert np.all(grid != 0)
    assert np.all(grid[1:, :] == -grid[:-1, :])  # neighbours in x differ
    assert np.all(grid[:, 1:] == -grid[:, :-1])  # neighbours in y differ


def test_rectangle_mesh_rejects_step_that_does_not_divide_the_sides():
    with pytest.raises(ValueError, match="divide"):
        rectangle_mesh(16, 28, 3)


@pytest.mark.parametrize("n_radial, n_circ", [(2, 8), (3, 20)])
def test_annulus_mesh_areas_sum_to_the_inscribed_polygon_ring_area(n_radial, n_circ):
    a, b = 1.5, 4.0
    m = annulus_mesh(a, b, n_radial, n_circ)
    areas = tri_area(m.nodes[m.elements])
    assert np.all(areas > 0)
    polygon_ring = 0.5 * n_circ * np.sin(2 * np.pi / n_circ) * (b * b - a * a)
    assert abs(areas.sum() - polygon_ring) <= 1e-12 * polygon_ring
    # and that approximates pi (b^2 - a^2) to within the polygon's deficit
    deficit = 1 - n_circ * np.sin(2 * np.pi / n_circ) / (2 * np.pi)
    assert abs(areas.sum() / (np.pi * (b * b - a * a)) - 1) <= deficit + 1e-12
    r = np.hypot(*m.nodes.T)
    np.testing.assert_allclose(r[m.boundary["inner"]], a, rtol=1e-14)
    np.testing.assert_allclose(r[m.boundary["outer"]], b, rtol=1e-14)
    assert len(m.nodes) == (n_radial + 1) * n_circ


def test_annulus_mesh_rejects_odd_circumferential_count():
    with pytest.raises(ValueError, match="even"):
        annulus_mesh(1.0, 2.0, 2, 7)


def _independent_edge_set(triangles):
    return {tuple(sorted((int(t[i]), int(t[(i + 1) % 3])))) for t in triangles for i in range(3)}


@pytest.mark.parametrize("builder", ["rectangle", "annulus"])
def test_to_quadratic_shares_one_midside_node_per_edge_between_neighbours(builder):
    m1 = rectangle_mesh(6, 4, 1) if builder == "rectangle" else annulus_mesh(1.0, 2.0, 3, 12)
    m2 = to_quadratic(m1)
    edges = _independent_edge_set(m1.elements)
    assert m2.n_nodes == m1.n_nodes + len(edges)
    np.testing.assert_array_equal(m2.elements[:, :3], m1.elements)
    np.testing.assert_array_equal(m2.nodes[: m1.n_nodes], m1.nodes)
    mid_of = {}
    for t in m2.elements:
        for k, (i, j) in enumerate([(0, 1), (1, 2), (2, 0)]):
            key = tuple(sorted((int(t[i]), int(t[j]))))
            # a neighbour that saw this edge first must have used the same midside node
            assert mid_of.setdefault(key, int(t[3 + k])) == int(t[3 + k])
            np.testing.assert_allclose(m2.nodes[t[3 + k]], 0.5 * (m2.nodes[t[i]] + m2.nodes[t[j]]), atol=1e-14)
    assert len(set(mid_of.values())) == len(edges)


def test_to_quadratic_projection_puts_boundary_midside_nodes_on_the_circles():
    a, b = 1.0, 2.0

    project = circle_projection((a, b))

    m1 = annulus_mesh(a, b, 2, 12)
    m2 = to_quadratic(m1, project=project)
    r = np.hypot(*m2.nodes.T)
    for name, R in (("inner", a), ("outer", b)):
        ids = m2.boundary[name]
        assert len(ids) == 2 * 12  # vertices + one midside node per boundary edge
        np.testing.assert_allclose(r[ids], R, rtol=1e-14)
    # interior midside nodes stay at the straight-edge midpoints
    interior_mid = np.setdiff1d(np.arange(m1.n_nodes, m2.n_nodes), np.concatenate(list(m2.boundary.values())))
    assert np.all((r[interior_mid] > a + 1e-9) & (r[interior_mid] < b - 1e-9))


def test_to_quadratic_rejects_quadratic_input():
    with pytest.raises(ValueError, match="3-node"):
        to_quadratic(to_quadratic(rectangle_mesh(2, 2, 1)))


@pytest.mark.parametrize("quadratic", [False, True])
def test_boundary_edges_of_rectangle_cover_the_perimeter_with_body_on_the_left(quadratic):
    w, h = 6.0, 4.0
    m = rectangle_mesh(w, h, 1)
    if quadratic:
        m = to_quadratic(m)
    e = boundary_edges(m)
    assert e.shape == (2 * (6 + 4), 3 if quadratic else 2)
    d = m.nodes[e[:, 1]] - m.nodes[e[:, 0]]
    assert abs(np.linalg.norm(d, axis=1).sum() - 2 * (w + h)) <= 1e-12
    mid = 0.5 * (m.nodes[e[:, 0]] + m.nodes[e[:, 1]])
    outward = np.column_stack([d[:, 1], -d[:, 0]])
    assert np.all(np.einsum("ij,ij->i", outward, mid - [w / 2, h / 2]) > 0)
    # every edge lies on the rectangle's border
    on_border = (
        np.isclose(mid[:, 0], 0) | np.isclose(mid[:, 0], w) | np.isclose(mid[:, 1], 0) | np.isclose(mid[:, 1], h)
    )
    assert np.all(on_border)
    if quadratic:
        np.testing.assert_allclose(m.nodes[e[:, 2]], mid, atol=1e-14)


def test_boundary_edges_of_annulus_have_outward_normals_away_from_the_body():
    m = annulus_mesh(1.0, 2.0, 2, 16)
    e = boundary_edges(m)
    inner = edges_within(e, m.boundary["inner"])
    outer = edges_within(e, m.boundary["outer"])
    assert len(inner) == 16 and len(outer) == 16 and len(e) == 32
    for edges, sign in ((inner, -1), (outer, +1)):
        d = m.nodes[edges[:, 1]] - m.nodes[edges[:, 0]]
        mid = 0.5 * (m.nodes[edges[:, 0]] + m.nodes[edges[:, 1]])
        outward = np.column_stack([d[:, 1], -d[:, 0]])
        # inner contour: the outward normal points to the hole (toward the centre)
        assert np.all(sign * np.einsum("ij,ij->i", outward, mid) > 0)


# ----------------------------------------------------------------------- clear errors


def test_mesh_with_clockwise_element_raises_value_error_mentioning_counter_clockwise():
    nodes = np.array([[0.0, 0.0], [1.0, 0.0], [0.0, 1.0], [1.0, 1.0]])
    with pytest.raises(ValueError, match="counter-clockwise"):
        Mesh(nodes, np.array([[0, 1, 3], [0, 2, 3]]))  # the second one is clockwise
    Mesh(nodes, np.array([[0, 1, 3], [0, 3, 2]]))  # the same pair, both ccw, is accepted


def test_mesh_rejects_bad_shapes_and_dangling_node_indices():
    nodes = np.array([[0.0, 0.0], [1.0, 0.0], [0.0, 1.0]])
    with pytest.raises(ValueError, match="nodes"):
        Mesh(nodes[:, :1], np.array([[0, 1, 2]]))
    with pytest.raises(ValueError, match="elements"):
        Mesh(nodes, np.array([[0, 1, 2, 0]]))
    with pytest.raises(ValueError, match="do not exist"):
        Mesh(nodes, np.array([[0, 1, 3]]))
