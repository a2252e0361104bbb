"""Global matrices, G-matrix, patch tests and pressure loads of the FEM core.

Ground truth: scikit-fem as a second implementation of plane-strain elasticity and mass,
analytic fields (linear / quadratic displacements, rigid motions), and closed-form
geometry (polygon and parabolic-segment areas).
"""
import numpy as np
import pytest
import scipy.sparse as sp
import skfem
from scipy.spatial import cKDTree
from skfem.helpers import dot
from skfem.models.elasticity import lame_parameters as skfem_lame
from skfem.models.elasticity import linear_elasticity

from elastomap.stages.conventions import element_dofs
from elastomap.stages.fem.assembly import ElasticModel, assemble, pressure_load
from elastomap.stages.fem.elasticity import plane_strain_matrix, strain_displacement
from elastomap.stages.fem.elements import physical_gradients, triangle_quadrature
from elastomap.stages.fem.mesh import (
    Mesh,
    annulus_mesh,
    boundary_edges,
    circle_projection,
    edges_within,
    rectangle_mesh,
    to_quadratic,
)
from elastomap.stages.fem.solvers import solve_static


def irregular_rectangle(w=3.0, h=2.0, step=0.5, seed=0, amplitude=0.25):
    """rectangle_mesh with interior nodes moved by up to ``amplitude * step`` (seeded)."""
    m = rectangle_mesh(w, h, step)
    on_boundary = np.zeros(m.n_nodes, dtype=bool)
    for ids in m.boundary.values():
        on_boundary[ids] = True
    rng = np.random.default_rng(seed)
    nodes = m.nodes.copy()
    nodes[~on_boundary] += rng.uniform(-amplitude * step, amplitude * step, size=(int((~on_boundary).sum()), 2))
    return Mesh(nodes, m.elements, m.boundary)


def all_boundary_nodes(mesh):
    return np.unique(np.concatenate(list(mesh.boundary.values())))


def ring_project(a, b):
    return circle_projection((a, b))


def rel_max_diff(A, B):
    A = A.toarray() if sp.issparse(A) else np.asarray(A)
    B = B.toarray() if sp.issparse(B) else np.asarray(B)
    return np.abs(A - B).max() / np.abs(B).max()


# ------------------------------------------------------------- scikit-fem comparison


def skfem_permutation(mesh, basis):
    """perm[our dof] = scikit-fem dof of the same node and component."""
    perm = np.full(mesh.n_dofs, -1)
    nv = basis.mesh.p.shape[1]
    for c in range(2):  # component c of vertex i: our dof 2 i + c
        perm[2 * np.arange(nv) + c] = basis.nodal_dofs[c]
    if mesh.order == 2:
        # scikit-fem numbers its facets itself: match facet midpoints to our midside nodes.
        facet_mid = basis.mesh.p[:, basis.mesh.facets].mean(axis=1).T
        dist, ours = cKDTree(mesh.nodes).query(facet_mid)
        assert dist.max() < 1e-12 and np.all(ours >= nv)
        for c in range(2):
            perm[2 * ours + c] = basis.facet_dofs[c]
    assert np.array_equal(np.sort(perm), np.arange(mesh.n_dofs))
    return perm


def skfem_setup(mesh):
    skm = skfem.MeshTri(mesh.nodes[: mesh.elements[:, :3].max() + 1].T, mesh.elements[:, :3].T)
    np.testing.assert_array_equal(skm.p.T, mesh.nodes[: skm.p.shape[1]])
    elem = skfem.ElementVector(skfem.ElementTriP1() if mesh.order == 1 else skfem.ElementTriP2())
    basis = skfem.Basis(skm, elem, intorder=4)
    return basis, skfem_permutation(mesh, basis)


@skfem.BilinearForm
def vector_mass(u, v, w):
    return dot(u, v)


def shuffle_midside_nodes(mesh, seed):
    """The same 6-node mesh with its midside nodes renumbered at random (vertices kept)."""
    nv = mesh.elements[:, :3].max() + 1
    new_id = np.arange(mesh.n_nodes)
    new_id[nv:] = nv + np.random.default_rng(seed).permutation(mesh.n_nodes - nv)
    nodes = np.empty_like(mesh.nodes)
    nodes[new_id] = mesh.nodes
    boundary = {k: new_id[v] for k, v in mesh.boundary.items()}
    return Mesh(nodes, new_id[mesh.elements], boundary)


@pytest.fixture(scope="module")
def irregular_meshes():
    m1 = irregular_rectangle()
    # Shuffled so that our midside numbering cannot coincide with scikit-fem's facet order
    # (unshuffled, both happen to follow the sorted edge list).
    m2 = shuffle_midside_nodes(to_quadratic(m1), seed=1)
    return {1: m1, 2: m2}


@pytest.mark.parametrize("order", [1, 2])
@pytest.mark.parametrize("nu", [0.3, 0.49])
def test_global_stiffness_equals_scikit_fem_plane_strain(irregular_meshes, order, nu):
    mesh = irregular_meshes[order]
    basis, perm = skfem_setup(mesh)
    K_sk = skfem.asm(linear_elasticity(*skfem_lame(1.0, nu)), basis)
    K = ElasticModel.build(mesh, nu=nu, density=1.0).stiffness(np.ones(mesh.n_elements))
    # measured: 2e-15 (P1), 5e-15 (P2) relative to the largest entry
    assert rel_max_diff(K, K_sk[perm][:, perm]) <= 1e-12
    if order == 2:  # the explicit dof map matters: without it the matrices disagree
        assert rel_max_diff(K, K_sk) > 1e-2


@pytest.mark.parametrize("order", [1, 2])
def test_global_consistent_mass_equals_scikit_fem_vector_mass(irregular_meshes, order):
    mesh = irregular_meshes[order]
    rho = 2.7
    basis, perm = skfem_setup(mesh)
    M_sk = rho * skfem.asm(vector_mass, basis)
    M = ElasticModel.build(mesh, nu=0.3, density=rho).mass(lumped=False)
    # measured: 3e-15 (P1), 4e-15 (P2)
    assert rel_max_diff(M, M_sk[perm][:, perm]) <= 1e-12


@pytest.mark.parametrize("order", [1, 2])
def test_global_matrices_do_not_depend_on_which_vertex_an_element_lists_first(irregular_meshes, order):
    mesh = irregular_meshes[order]
    rng = np.random.default_rng(3)
    shift = rng.integers(0, 3, size=mesh.n_elements)
    el = mesh.elements.copy()
    for e, s in enumerate(shift):  # cyclic rotation keeps counter-clockwise order
        v = np.roll(mesh.elements[e, :3], -s)
        el[e, :3] = v
        if order == 2:
            el[e, 3:] = np.roll(mesh.elements[e, 3:], -s)
    rotated = Mesh(mesh.nodes, el, mesh.boundary)
    E = rng.uniform(0.5, 2.0, mesh.n_elements)
    a = ElasticModel.build(mesh, nu=0.35, density=1.3)
    b = ElasticModel.build(rotated, nu=0.35, density=1.3)
    assert rel_max_diff(b.stiffness(E), a.stiffness(E)) <= 1e-13
    assert rel_max_diff(b.mass(lumped=False), a.mass(lumped=False)) <= 1e-13
    assert rel_max_diff(b.mass(lumped=True), a.mass(lumped=True)) <= 1e-13


def test_plane_strain_matrix_matches_lame_form_and_rejects_incompressible():
    E, nu = 3.0, 0.3
    lam, mu = skfem_lame(E, nu)
    expected = np.array([[lam + 2 * mu, lam, 0], [lam, lam + 2 * mu, 0], [0, 0, mu]])
    np.testing.assert_allclose(plane_strain_matrix(E, nu), expected, rtol=1e-15)
    with pytest.raises(ValueError, match="Poisson"):
        plane_strain_matrix(E, 0.5)


# -------------------------------------------------------------------------- patch tests


def _strains(mesh, U):
    """Strain [exx, eyy, gxy] at the quadrature points of every element, (Ne, nq, 3)."""
    dNdx, _ = physical_gradients(mesh.nodes, mesh.elements, triangle_quadrature(4))
    return np.einsum("eqkj,ej->eqk", strain_displacement(dNdx), U[element_dofs(mesh.elements)])


@pytest.mark.parametrize("order, curved_interior", [(1, False), (2, False), (2, True)])
def test_linear_patch_test_reproduces_linear_field_and_constant_strain(order, curved_interior):
    mesh = irregular_rectangle(seed=5)
    if order == 2:
        mesh = to_quadratic(mesh)
        if curved_interior:  # isoparametric elements with curved interior edges still pass
            nodes = mesh.nodes.copy()
            interior_mid = np.setdiff1d(np.arange(mesh.elements[:, :3].max() + 1, mesh.n_nodes), all_boundary_nodes(mesh))
            nodes[interior_mid] += np.random.default_rng(6).uniform(-0.04, 0.04, (len(interior_mid), 2))
            mesh = Mesh(nodes, mesh.elements, mesh.boundary)
    G = np.array([[1.0e-3, -2.5e-3], [4.0e-3, 1.5e-3]])  # u = c + G x
    c = np.array([0.2, -0.1])
    exact = (c + mesh.nodes @ G.T).ravel()
    bnodes = all_boundary_nodes(mesh)
    pres = np.column_stack([2 * bnodes, 2 * bnodes + 1]).ravel()
    model = ElasticModel.build(mesh, nu=0.3, density=1.0)
    # uniform E: constant strain is then constant stress, so the linear field is in equilibrium
    K = model.stiffness(np.full(mesh.n_elements, 2.5))
    u = solve_static(K, np.zeros(mesh.n_dofs), pres, exact[pres])
    interior = np.setdiff1d(np.arange(mesh.n_nodes), bnodes)
    assert len(interior) > 0
    inner_dofs = np.column_stack([2 * interior, 2 * interior + 1]).ravel()
    assert np.abs(u[inner_dofs] - exact[inner_dofs]).max() <= 1e-10 * np.abs(G).max()
    eps = _strains(mesh, u)
    const = np.array([G[0, 0], G[1, 1], G[0, 1] + G[1, 0]])
    assert np.abs(eps - const).max() <= 1e-10 * np.abs(const).max()


def test_quadratic_patch_test_six_node_triangles_reproduce_quadratic_field_under_body_force():
    # u = quadratic; sigma = D eps(u) is linear, so b = -div sigma is a constant body force.
    # Its consistent load is M(rho=1) @ b_nodal exactly (a constant is interpolated exactly).
    mesh = to_quadratic(irregular_rectangle(seed=8))
    nu = 0.3
    lam, mu = skfem_lame(1.0, nu)
    x, y = mesh.nodes.T
    q = np.array([1.0, -0.5, 0.7, 0.3, 0.8, -0.4]) * 1e-2
    ux = q[0] * x * x + q[1] * x * y + q[2] * y * y
    uy = q[3] * x * x + q[4] * x * y + q[5] * y * y
    # second derivatives of the field
    uxx, uxy, uyy = 2 * q[0], q[1], 2 * q[2]
    vxx, vxy, vyy = 2 * q[3], q[4], 2 * q[5]
    # div sigma for sigma = lam tr(eps) I + 2 mu eps
    div_x = (lam + 2 * mu) * uxx + mu * uyy + (lam + mu) * vxy
    div_y = (lam + 2 * mu) * vyy + mu * vxx + (lam + mu) * uxy
    body = np.tile([-div_x, -div_y], mesh.n_nodes)
    model = ElasticModel.build(mesh, nu=nu, density=1.0)
    f = model.mass(lumped=False) @ body
    exact = np.column_stack([ux, uy]).ravel()
    bnodes = all_boundary_nodes(mesh)
    pres = np.column_stack([2 * bnodes, 2 * bnodes + 1]).ravel()
    u = solve_static(model.stiffness(np.ones(mesh.n_elements)), f, pres, exact[pres])
    assert np.abs(u - exact).max() <= 1e-10 * np.abs(exact).max()


def test_linear_triangles_fail_the_quadratic_patch_test_so_it_can_fail():
    # Same quadratic field on 3-node triangles: the interior error is far from round-off.
    mesh = irregular_rectangle(seed=8)
    nu = 0.3
    lam, mu = skfem_lame(1.0, nu)
    x, y = mesh.nodes.T
    exact = np.column_stack([1e-2 * x * x, 0 * x]).ravel()
    body = np.tile([-(lam + 2 * mu) * 2e-2, 0.0], mesh.n_nodes)
    model = ElasticModel.build(mesh, nu=nu, density=1.0)
    bnodes = all_boundary_nodes(mesh)
    pres = np.column_stack([2 * bnodes, 2 * bnodes + 1]).ravel()
    u = solve_static(model.stiffness(np.ones(mesh.n_elements)), model.mass(lumped=False) @ body, pres, exact[pres])
    assert np.abs(u - exact).max() > 1e-5 * np.abs(exact).max()


# --------------------------------------------------------------------------- G matrix


@pytest.mark.parametrize("order", [1, 2])
def test_g_matrix_times_modulus_equals_stiffness_times_displacement(order):
    mesh = irregular_rectangle(seed=9)
    if order == 2:
        mesh = to_quadratic(mesh)
    rng = np.random.default_rng(10)
    model = ElasticModel.build(mesh, nu=0.4, density=1.0)
    for _ in range(3):
        U = rng.normal(size=mesh.n_dofs)
        E = rng.uniform(0.1, 10.0, mesh.n_elements)
        lhs = model.g_matrix(U) @ E
        rhs = model.stiffness(E) @ U
        assert np.abs(lhs - rhs).max() <= 1e-12 * np.abs(rhs).max()
    G = model.g_matrix(U)
    assert G.shape == (mesh.n_dofs, mesh.n_elements)
    # column e is K'_e U_e: it lives on element e's dofs only
    assert np.all(G.getnnz(axis=0) <= 2 * mesh.elements.shape[1])


def test_element_forces_match_g_matrix_columns():
    mesh = to_quadratic(irregular_rectangle(seed=11))
    model = ElasticModel.build(mesh, nu=0.3, density=1.0)
    U = np.random.default_rng(12).normal(size=(2, mesh.n_dofs))
    F = model.element_forces(U)  # (2, Ne, nd)
    G = model.g_matrix(U[1]).toarray()
    for e in (0, 7, mesh.n_elements - 1):
        np.testing.assert_allclose(G[model.dofs[e], e], F[1, e], rtol=0, atol=1e-13 * np.abs(F).max())


# -------------------------------------------------------------------- rigid-body modes


def _rigid_modes(nodes, center):
    x, y = (nodes - center).T
    R = np.zeros((2 * len(nodes), 3))
    R[0::2, 0] = 1.0
    R[1::2, 1] = 1.0
    R[0::2, 2] = -y
    R[1::2, 2] = x
    return R


def _test_meshes():
    a, b = 1.0, 2.0
    ring = annulus_mesh(a, b, 2, 12)
    return {
        "P1-irregular": irregular_rectangle(seed=13),
        "P2-irregular": to_quadratic(irregular_rectangle(seed=13)),
        "P2-curved-ring": to_quadratic(ring, project=ring_project(a, b)),
    }


@pytest.mark.parametrize("name", ["P1-irregular", "P2-irregular", "P2-curved-ring"])
def test_stiffness_annihilates_rigid_translations_and_infinitesimal_rotation(name):
    mesh = _test_meshes()[name]
    E = np.random.default_rng(14).uniform(1.0, 5.0, mesh.n_elements)
    K = ElasticModel.build(mesh, nu=0.45, density=1.0).stiffness(E)
    R = _rigid_modes(mesh.nodes, mesh.nodes.mean(axis=0) + [0.3, -0.2])
    scale = abs(K).max() * np.abs(R).max(axis=0)
    assert np.all(np.abs(K @ R).max(axis=0) <= 1e-10 * scale)


@pytest.mark.parametrize("name", ["P1-irregular", "P2-irregular", "P2-curved-ring"])
def test_stiffness_is_symmetric_positive_semidefinite_with_exactly_three_zero_modes(name):
    mesh = _test_meshes()[name]
    K = ElasticModel.build(mesh, nu=0.3, density=1.0).stiffness(np.ones(mesh.n_elements)).toarray()
    assert np.abs(K - K.T).max() <= 1e-14 * np.abs(K).max()
    w = np.linalg.eigvalsh(K) / np.abs(K).max()
    # measured: the three rigid modes sit at |w| < 1e-14, the fourth at > 1e-3
    assert np.all(np.abs(w[:3]) <= 1e-12)
    assert w[3] >= 1e-5


def test_stiffness_scales_linearly_with_elementwise_modulus():
    mesh = irregular_rectangle(seed=15)
    model = ElasticModel.build(mesh, nu=0.3, density=1.0)
    rng = np.random.default_rng(16)
    E1, E2 = rng.uniform(1, 2, (2, mesh.n_elements))
    assert rel_max_diff(model.stiffness(2 * E1 + 3 * E2), 2 * model.stiffness(E1) + 3 * model.stiffness(E2)) <= 1e-14


def test_stiffness_with_wrong_modulus_shape_raises_value_error_naming_E():
    mesh = rectangle_mesh(2, 2, 1)
    model = ElasticModel.build(mesh, nu=0.3, density=1.0)
    with pytest.raises(ValueError, match=r"\bE\b"):
        model.stiffness(np.ones(mesh.n_elements + 1))
    with pytest.raises(ValueError, match=r"\bE\b"):
        model.stiffness(1.0)
    with pytest.raises(ValueError, match="U"):
        model.g_matrix(np.zeros(mesh.n_dofs - 1))
    with pytest.raises(ValueError, match="density"):
        ElasticModel.build(mesh, nu=0.3, density=0.0)


def test_assemble_sums_overlapping_entries_and_applies_weights():
    # two 1-dof-pair "elements" sharing dof 1
    Ke = np.array([[[1.0, 2.0], [3.0, 4.0]], [[10.0, 20.0], [30.0, 40.0]]])
    dofs = np.array([[0, 1], [1, 2]])
    A = assemble(Ke, dofs, 3, weights=np.array([1.0, 0.5])).toarray()
    np.testing.assert_array_equal(A, [[1, 2, 0], [3, 4 + 5, 10], [0, 15, 20]])


# ------------------------------------------------------------------------------- mass


@pytest.mark.parametrize("order", [1, 2])
@pytest.mark.parametrize("lumped", [False, True])
def test_mass_total_per_direction_equals_density_times_area(order, lumped):
    mesh = irregular_rectangle(seed=17)
    if order == 2:
        mesh = to_quadratic(mesh)
    rho = 1.7
    M = ElasticModel.build(mesh, nu=0.3, density=rho).mass(lumped=lumped)
    area = 3.0 * 2.0
    for c in range(2):
        t = np.zeros(mesh.n_dofs)
        t[c::2] = 1.0
        assert abs(t @ M @ t - rho * area) <= 1e-12 * rho * area
    ex, ey = np.zeros(mesh.n_dofs), np.zeros(mesh.n_dofs)
    ex[0::2] = 1
    ey[1::2] = 1
    assert abs(ex @ M @ ey) <= 1e-14  # no coupling between directions


@pytest.mark.parametrize("order", [1, 2])
def test_lumped_mass_is_diagonal_positive_hrz(order):
    mesh = irregular_rectangle(seed=18)
    if order == 2:
        mesh = to_quadratic(mesh)
    model = ElasticModel.build(mesh, nu=0.3, density=2.0)
    M = model.mass(lumped=True)
    assert sp.triu(M, 1).nnz == 0 or np.abs(sp.triu(M, 1)).max() == 0
    assert np.abs(M - sp.diags(M.diagonal())).max() == 0
    assert np.all(M.diagonal() > 0)
    # HRZ for a straight triangle of area A: P1 gives A/3 per vertex; P2 gives
    # A/19 per vertex and 16A/57 per midside node (consistent diagonal 1/30, 8/45 scaled).
    A = mesh.areas()[:, None] * 2.0
    diag = np.einsum("eii->ei", model.mass_lumped)[:, 0::2]
    expected = np.repeat(A / 3, 3, 1) if order == 1 else np.hstack([np.repeat(A / 19, 3, 1), np.repeat(16 * A / 57, 3, 1)])
    np.testing.assert_allclose(diag, expected, rtol=1e-13)


# ---------------------------------------------------------------------- pressure load


def _inner_forces(mesh, p):
    edges = edges_within(boundary_edges(mesh), mesh.boundary["inner"])
    return pressure_load(mesh, edges, p).reshape(-1, 2), edges


@pytest.mark.parametrize("n_circ", [8, 24])
def test_pressure_on_inner_polygon_sums_to_zero_and_gives_exact_polygon_radial_force(n_circ):
    a, b, p = 1.5, 3.0, 2.0
    f, edges = _inner_forces(annulus_mesh(a, b, 2, n_circ), p)
    assert len(edges) == n_circ
    assert np.abs(f.sum(axis=0)).max() <= 1e-13 * p * a
    # each chord of length L = 2 a sin(pi/n) carries p L; its end forces make the angle pi/n
    # with the radius, so the radial total is n p L cos(pi/n) = p n a sin(2 pi/n).
    mesh_nodes = annulus_mesh(a, b, 2, n_circ).nodes
    radial = np.sum(f * mesh_nodes / np.hypot(*mesh_nodes.T)[:, None])
    exact = p * n_circ * a * np.sin(2 * np.pi / n_circ)
    assert abs(radial - exact) <= 1e-13 * exact
    assert np.all(f[np.hypot(*mesh_nodes.T) > a + 1e-9] == 0)  # only inner nodes are loaded


def test_pressure_on_curved_six_node_inner_boundary_gives_radial_force_p_times_circumference():
    a, b, p, n = 1.5, 3.0, 2.0, 64
    mesh = to_quadratic(annulus_mesh(a, b, 2, n), project=ring_project(a, b))
    f, edges = _inner_forces(mesh, p)
    assert edges.shape == (n, 3)
    assert np.abs(f.sum(axis=0)).max() <= 1e-13 * p * a
    radial = np.sum(f * mesh.nodes / np.hypot(*mesh.nodes.T)[:, None])
    # measured: relative deficit 1.9e-7 at n = 64 (3.1e-6 at 32; O(n^-4))
    assert abs(radial / (2 * np.pi * a * p) - 1) <= 1e-6


@pytest.mark.parametrize("n_circ", [8, 32])
def test_pressure_on_curved_inner_boundary_matches_parabolic_segment_area_exactly(n_circ):
    # sum_k f_k . x_k = p * 2 * (area inside the quadratic contour) because sum_k N_k x_k = x.
    # The contour is n parabolic arcs through 3 circle points: area = polygon + n Archimedes
    # segments (2/3 chord * sagitta).
    a, b, p = 1.5, 3.0, 2.0
    mesh = to_quadratic(annulus_mesh(a, b, 2, n_circ), project=ring_project(a, b))
    f, _ = _inner_forces(mesh, p)
    t = np.pi / n_circ
    area = 0.5 * n_circ * a * a * np.sin(2 * t) + n_circ * (2 / 3) * (2 * a * np.sin(t)) * a * (1 - np.cos(t))
    assert abs(np.sum(f * mesh.nodes) - 2 * p * area) <= 1e-12 * p * area


@pytest.mark.parametrize("quadratic", [False, True])
def test_pressure_on_rectangle_top_pushes_down_with_total_p_times_width(quadratic):
    w, h, p = 4.0, 2.0, 3.0
    mesh = rectangle_mesh(w, h, 1)
    if quadratic:
        mesh = to_quadratic(mesh)
    f = pressure_load(mesh, edges_within(boundary_edges(mesh), mesh.boundary["top"]), p).reshape(-1, 2)
    np.testing.assert_allclose(f.sum(axis=0), [0.0, -p * w], atol=1e-13)
    top = mesh.boundary["top"]
    fy = f[top, 1]
    x = mesh.nodes[top, 0]
    if not quadratic:  # trapezoidal: p/2 at the corners, p at interior vertices
        np.testing.assert_allclose(fy, np.where(np.isclose(x, 0) | np.isclose(x, w), -p / 2, -p), rtol=1e-14)
    else:  # Simpson weights: vertices p/3 (p/6 at corners), midside 2p/3
        vertex = np.isclose(x, np.round(x))
        corner = np.isclose(x, 0) | np.isclose(x, w)
        exp = np.where(~vertex, -2 * p / 3, np.where(corner, -p / 6, -p / 3))
        np.testing.assert_allclose(fy, exp, rtol=1e-13)


# ----------------------------------------------------------------------- static solver


def test_solve_static_imposes_prescribed_values_and_solves_a_two_spring_chain():
    # springs k1 (ground-node 1), k2 (node 1 - node 2); node 0 = ground prescribed at 0.1,
    # force F on node 2: u1 = 0.1 + F / k1, u2 = u1 + F / k2.
    k1, k2, F = 3.0, 5.0, 0.6
    K = sp.csr_matrix(np.array([[k1, -k1, 0], [-k1, k1 + k2, -k2], [0, -k2, k2]]))
    u = solve_static(K, np.array([0.0, 0.0, F]), [0], [0.1])
    np.testing.assert_allclose(u, [0.1, 0.1 + F / k1, 0.1 + F / k1 + F / k2], rtol=1e-14)


@pytest.mark.parametrize("prescribed", [[], [0, 1]], ids=["no-support", "one-pinned-node"])
def test_solve_static_raises_when_rigid_motion_is_left_unconstrained(prescribed):
    # Without the pivot check the solver returned displacements of ~4e15 here (the
    # round-off pivot of a rigid mode is ~1e-16 of the largest, not exactly zero).
    mesh = rectangle_mesh(4, 2, 1)
    K = ElasticModel.build(mesh, nu=0.3, density=1.0).stiffness(np.ones(mesh.n_elements))
    f = np.random.default_rng(19).normal(size=mesh.n_dofs)
    with pytest.raises(np.linalg.LinAlgError, match="rigid"):
        solve_static(K, f, prescribed, 0.0)


def test_solve_static_accepts_well_posed_but_stiff_nearly_incompressible_problem():
    # measured smallest/largest LU pivot 6.9e-5 here (nu = 0.4999, E from 1 to 1000), far
    # above the singularity threshold 1e-11.
    mesh = to_quadratic(rectangle_mesh(8, 4, 1))
    E = np.random.default_rng(20).uniform(1.0, 1000.0, mesh.n_elements)
    K = ElasticModel.build(mesh, nu=0.4999, density=1.0).stiffness(E)
    bottom = mesh.boundary["bottom"]
    pres = np.concatenate([2 * bottom, 2 * bottom + 1])
    f = pressure_load(mesh, edges_within(boundary_edges(mesh), mesh.boundary["top"]), 1.0)
    u = solve_static(K, f, pres, 0.0)
    free = np.setdiff1d(np.arange(mesh.n_dofs), pres)
    assert np.abs((K @ u - f)[free]).max() <= 1e-10 * np.abs(f).max()
