"""The phantom's mechanics: Lamé in the quasi-static limit, the infarct strains less, clear errors."""
import numpy as np
import pytest

from elastomap.stages.phantom.physics import (
    ENDO_RADIUS_MM,
    EPI_RADIUS_MM,
    NORMAL_KPA,
    POISSON,
    PhantomGeometry,
    ring_mesh,
    simulate_filling,
)

CENTER = np.array([55.5, 55.5])


def radial(motion, frame):
    X = motion.mesh.nodes - CENTER
    r = np.hypot(*X.T)
    u = motion.U[frame].reshape(-1, 2)
    return r, (u * X).sum(axis=1) / r, (u[:, 1] * X[:, 0] - u[:, 0] * X[:, 1]) / r


@pytest.mark.parametrize("a,b", [(ENDO_RADIUS_MM, EPI_RADIUS_MM), (15.0, 33.0)])  # the default, a hypertrophic wall
def test_homogeneous_circular_ring_matches_lame_within_2_percent(a, b):
    motion = simulate_filling(PhantomGeometry(infarct_ratio=1.0, endo_radius_mm=a, epi_radius_mm=b))
    assert np.allclose(np.hypot(*(motion.mesh.nodes[motion.mesh.boundary["endo"]] - CENTER).T), a)
    assert np.allclose(np.hypot(*(motion.mesh.nodes[motion.mesh.boundary["epi"]] - CENTER).T), b)
    p, E, nu = motion.pressure_kpa[-1], NORMAL_KPA, POISSON
    A = p * a * a * (1 + nu) * (1 - 2 * nu) / (E * (b * b - a * a))
    B = p * a * a * b * b * (1 + nu) / (E * (b * b - a * a))
    for frame in (len(motion.times) // 2, len(motion.times) - 1):
        r, ur, ut = radial(motion, frame)
        exact = (A * r + B / r) * motion.pressure_kpa[frame] / p
        # measured: 8.5e-5 of u_r(a) at the last frame (quasi-static, inertia negligible)
        assert np.abs(ur - exact).max() < 0.02 * exact.max()
        assert np.abs(ut).max() < 0.02 * exact.max()


def test_peak_endocardial_displacement_is_a_few_mm():
    motion = simulate_filling(PhantomGeometry())
    _, ur, _ = radial(motion, -1)
    assert 1.0 < ur[motion.mesh.boundary["endo"]].max() < 5.0


def test_the_stiff_infarct_moves_and_strains_less_than_remote_wall():
    motion = simulate_filling(PhantomGeometry(infarct_center_deg=45.0, infarct_width_deg=80.0, infarct_ratio=3.0))
    r, ur, _ = radial(motion, -1)
    X = motion.mesh.nodes - CENTER
    angle = np.degrees(np.arctan2(X[:, 1], X[:, 0]))
    endo, epi = motion.mesh.boundary["endo"], motion.mesh.boundary["epi"]

    def mean_near(ids, deg):
        return ur[ids][np.abs((angle[ids] - deg + 180) % 360 - 180) < 10].mean()

    # Wall thinning (endocardial minus epicardial radial motion), i.e. radial strain times
    # thickness: measured 0.18 mm in the infarct against 0.55 mm remote.
    thinning_infarct = mean_near(endo, 45) - mean_near(epi, 45)
    thinning_remote = mean_near(endo, 225) - mean_near(epi, 225)
    assert thinning_infarct < 0.5 * thinning_remote
    # Circumferential stretch of the endocardium (u_r / r): measured 1.55 against 2.17 mm.
    assert mean_near(endo, 45) < 0.8 * mean_near(endo, 225)


def test_frame_zero_is_at_rest_and_pressure_rises_smoothly():
    motion = simulate_filling(PhantomGeometry(), frames=12)
    assert np.allclose(motion.U[0], 0) and np.allclose(motion.V[0], 0)
    p = motion.pressure_kpa
    assert p[0] == 0 and p[-1] == pytest.approx(2.0) and np.all(np.diff(p) > 0)


def test_ring_mesh_regions_follow_the_infarct_sector_and_boundaries_are_ordered():
    mesh = ring_mesh(PhantomGeometry(center=(0.0, 0.0), infarct_center_deg=90.0, infarct_width_deg=60.0))
    c = mesh.centroids()
    angle = np.degrees(np.arctan2(c[:, 1], c[:, 0]))
    inside = np.abs(angle - 90) < 28
    outside = np.abs(angle - 90) > 32
    assert np.all(mesh.regions[inside] == 1) and np.all(mesh.regions[outside] == 0)
    endo = mesh.nodes[mesh.boundary["endo"]]
    step = np.diff(np.unwrap(np.arctan2(endo[:, 1], endo[:, 0])))
    assert np.all(step > 0)  # counter-clockwise, one turn
    assert np.allclose(np.hypot(*endo.T), ENDO_RADIUS_MM)


def test_irregular_ring_is_non_circular_but_close():
    mesh = ring_mesh(PhantomGeometry(center=(0.0, 0.0), irregularity=0.08))
    r = np.hypot(*mesh.nodes[mesh.boundary["endo"]].T)
    assert r.std() > 0.5 and np.abs(r / ENDO_RADIUS_MM - 1).max() < 0.1


@pytest.mark.parametrize(
    "kwargs,word",
    [({"infarct_ratio": 0.0}, "ratio"), ({"infarct_width_deg": 360.0}, "width"), ({"infarct_width_deg": 0.0}, "width"),
     ({"irregularity": 0.5}, "irregularity"), ({"endo_radius_mm": 30.0, "epi_radius_mm": 30.0}, "radii")],
)
def test_bad_phantom_geometry_raises_a_clear_error(kwargs, word):
    with pytest.raises(ValueError, match=word):
        PhantomGeometry(**kwargs)


def test_too_few_frames_raise_a_clear_error():
    with pytest.raises(ValueError, match="frames"):
        simulate_filling(PhantomGeometry(), frames=1)


def test_wall_motion_has_no_net_translation_or_rotation():
    from elastomap.stages.fem.assembly import ElasticModel

    motion = simulate_filling(PhantomGeometry(infarct_ratio=3.0), frames=6)
    mass = ElasticModel.build(motion.mesh, nu=POISSON, density=1.0).mass(lumped=True).diagonal()[0::2]
    w = mass / mass.sum()
    X = motion.mesh.nodes - w @ motion.mesh.nodes
    for field in (motion.U[-1], motion.V[-1]):
        u = field.reshape(-1, 2)
        scale = np.abs(u).max()
        assert np.abs(w @ u).max() < 1e-10 * scale
        assert abs(w @ (X[:, 0] * u[:, 1] - X[:, 1] * u[:, 0])) < 1e-10 * scale * 35
