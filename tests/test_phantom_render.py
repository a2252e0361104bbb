"""The phantom renderer (stages/phantom/render.py) on a ring with a known radial motion.

The motion is built here, not by the phantom physics: the 25-35 mm ring centred at
(56, 56) mm expands radially with u_r(R) = s(t) (A R + B / R), s(t) = (1 - cos(pi t / t_end)) / 2,
so the displacement (Lagrangian, on the reference) and the velocity are known in closed form.
The tolerances below were measured first; the measured values are in the comments.
"""
import time

import numpy as np
import pytest
from scipy import ndimage

from elastomap.stages.fem.mesh import annulus_mesh, circle_projection, signed_areas, to_quadratic
from elastomap.stages.phantom.render import (
    RenderSettings,
    default_venc,
    render_frames,
    sample_mesh,
    split_quadratic,
    wrap_phase,
)
from elastomap.stages.velocity_encoding import decode_velocity_png, encode_velocity_png

CENTER = (56.0, 56.0)
R_ENDO, R_EPI = 25.0, 35.0
A_COEF, B_COEF = 0.02, 50.0  # u_r = A R + B / R: 2.5 mm at the endocardium, 2.13 mm at the epicardium
FRAME_INTERVAL_S = 0.02


def ring_mesh():
    mesh = annulus_mesh(R_ENDO, R_EPI, 4, 64, center=CENTER)
    mesh = to_quadratic(mesh, project=circle_projection((R_ENDO, R_EPI), center=CENTER))

    def by_angle(ids):
        d = mesh.nodes[ids] - CENTER
        return ids[np.argsort(np.arctan2(d[:, 1], d[:, 0]))]

    return mesh, by_angle(mesh.boundary["inner"]), by_angle(mesh.boundary["outer"])


def radial_motion(nodes, n_frames):
    """U, V (T, 2N) and the time profile s(t) of the radial expansion."""
    t = np.arange(n_frames) * FRAME_INTERVAL_S
    t_end = max(n_frames - 1, 1) * FRAME_INTERVAL_S
    s = 0.5 * (1 - np.cos(np.pi * t / t_end))
    s_dot = 0.5 * np.pi / t_end * np.sin(np.pi * t / t_end)
    d = nodes - CENTER
    r = np.hypot(d[:, 0], d[:, 1])
    u_r = ((A_COEF * r + B_COEF / r) / r)[:, None] * d  # (N, 2)
    U = (s[:, None, None] * u_r).reshape(n_frames, -1)
    V = (s_dot[:, None, None] * u_r).reshape(n_frames, -1)
    return U, V, s


@pytest.fixture(scope="module")
def ring():
    return ring_mesh()


@pytest.fixture(scope="module")
def motion(ring):
    mesh, _, _ = ring
    return radial_motion(mesh.nodes, 20)


def render(ring, motion, settings=RenderSettings(), seed=0, n_frames=None, **kwargs):
    mesh, endo, epi = ring
    U, V, _ = motion
    if n_frames is not None:
        U, V = U[:n_frames], V[:n_frames]
    return render_frames(
        mesh.nodes, mesh.elements, endo, epi, U, V, settings, rng=np.random.default_rng(seed), **kwargs
    )


@pytest.fixture(scope="module")
def default_study(ring, motion):
    """The default render (112 x 112, 20 frames, supersample 4, 25 dB) and its wall time."""
    mesh = ring[0]
    start = time.perf_counter()
    study = render(ring, motion, E_element=np.full(mesh.n_elements, 75.0))
    return study, time.perf_counter() - start


def wall_values(study, array):
    """Entries of a (T, 2, H, W) array at pixels inside the frame's wall, shape (K,)."""
    return array[np.broadcast_to(study.myocardium_mask[:, None], array.shape)]


# ----------------------------------------------------------------------------- mesh helpers


def test_split_quadratic_gives_four_counter_clockwise_quarters():
    straight = to_quadratic(annulus_mesh(R_ENDO, R_EPI, 2, 16))  # midside nodes at edge midpoints
    sub = split_quadratic(straight.elements)
    assert sub.shape == (4 * straight.n_elements, 3)
    sub_areas = signed_areas(straight.nodes, sub).reshape(-1, 4)
    assert np.all(sub_areas > 0)
    # Straight sides: each sub-triangle is exactly a quarter of its parent.
    np.testing.assert_allclose(sub_areas, np.repeat(straight.areas()[:, None] / 4, 4, axis=1), rtol=1e-12)


def test_split_quadratic_rejects_linear_elements():
    with pytest.raises(ValueError, match="elements"):
        split_quadratic(np.zeros((3, 3), dtype=int))


def test_sample_mesh_reproduces_linear_fields_and_respects_the_hole(ring):
    mesh, _, _ = ring
    triangles = split_quadratic(mesh.elements)
    values = np.column_stack([2 * mesh.nodes[:, 0] - 3 * mesh.nodes[:, 1] + 1, mesh.nodes[:, 1]])
    rng = np.random.default_rng(5)
    radius = rng.uniform(0, 45, 2000)
    angle = rng.uniform(0, 2 * np.pi, 2000)
    query = np.asarray(CENTER) + np.column_stack([radius * np.cos(angle), radius * np.sin(angle)])
    got, inside = sample_mesh(mesh.nodes, triangles, values, query)
    assert got.shape == (2000, 2) and inside.shape == (2000,)
    # The polygonal ring (128 sides) lies between 24.98 and 25 mm inside, 34.97 and 35 outside.
    assert np.all(inside[(radius > R_ENDO + 0.1) & (radius < R_EPI - 0.1)])
    assert not np.any(inside[(radius < R_ENDO - 0.1) | (radius > R_EPI + 0.1)])  # cavity is a hole
    assert np.all(np.isnan(got[~inside]))
    expected = np.column_stack([2 * query[:, 0] - 3 * query[:, 1] + 1, query[:, 1]])
    np.testing.assert_allclose(got[inside], expected[inside], atol=1e-9)


# ----------------------------------------------------------------------------- geometry and truth


def test_default_render_shapes_types_and_time(default_study):
    study, seconds = default_study
    t, h, w = 20, 112, 112
    assert study.magnitude.shape == study.magnitude_clean.shape == (t, h, w)
    for name in ("velocity", "phase", "truth_velocity", "truth_displacement"):
        array = getattr(study, name)
        assert array.shape == (t, 2, h, w) and array.dtype == np.float32, name
    assert study.magnitude.dtype == np.float32
    assert study.myocardium_mask.dtype == study.blood_mask.dtype == bool
    assert not np.any(study.myocardium_mask & study.blood_mask)
    assert 0 <= study.magnitude.min() and study.magnitude.max() < 1.3  # measured 0.025 .. 1.10
    # Default VENC: 1.25 x 10.30 mm/s (max nodal |v|) = 12.9, rounded up to 15.
    assert study.venc_mm_s == 15.0
    # Measured 1.2-1.4 s on 2 cores; the budget is 10 s.
    assert seconds < 10.0


def test_wall_area_at_the_reference_frame(default_study):
    study, _ = default_study
    area = study.myocardium_mask[0].sum() * 1.0**2
    # Measured: 1902 pixels against pi (35^2 - 25^2) = 1885, +0.9 %.
    assert abs(area / (np.pi * (R_EPI**2 - R_ENDO**2)) - 1) < 0.02


def test_modulus_map_is_the_element_modulus_inside_the_reference_wall(default_study):
    study, _ = default_study
    assert study.modulus_map.shape == (112, 112) and study.modulus_map.dtype == np.float32
    np.testing.assert_array_equal(np.isnan(study.modulus_map), ~study.myocardium_mask[0])
    assert np.all(study.modulus_map[study.myocardium_mask[0]] == 75.0)


def test_truth_displacement_is_lagrangian_on_the_reference_grid(default_study, motion):
    study, _ = default_study
    _, _, s = motion
    rows, cols = np.nonzero(study.myocardium_mask[0])
    d = np.column_stack([cols, rows]) - np.asarray(CENTER)
    r = np.hypot(d[:, 0], d[:, 1])
    expected = s[:, None, None] * (((A_COEF * r + B_COEF / r) / r)[:, None] * d).T[None]  # (T, 2, K)
    got = study.truth_displacement[:, :, rows, cols]
    # Measured max error 0.0018 mm (piecewise-linear interpolation) for displacements up to 2.5 mm.
    np.testing.assert_allclose(got, expected, atol=0.01)
    outside = ~study.myocardium_mask[0]
    assert np.all(study.truth_displacement[:, :, outside] == 0)
    assert np.all(study.truth_velocity[np.broadcast_to(~study.myocardium_mask[:, None], study.truth_velocity.shape)] == 0)


def test_mask_moves_with_the_displacement(default_study):
    study, _ = default_study
    interior = ndimage.binary_erosion(study.myocardium_mask[0], iterations=2)
    rows, cols = np.nonzero(interior)
    for t in range(len(study.myocardium_mask)):
        x = cols + study.truth_displacement[t, 0, rows, cols]  # spacing 1 mm: mm = pixels
        y = rows + study.truth_displacement[t, 1, rows, cols]
        hit = study.myocardium_mask[t, np.rint(y).astype(int), np.rint(x).astype(int)]
        # Measured 100 % at every frame (94 % without the 2-pixel erosion: edge rounding).
        assert hit.mean() >= 0.98, t


def test_partial_volume_edges_need_supersampling(ring, motion):
    flat = dict(snr_db=None, background_texture=0.0)
    coarse = render(ring, motion, RenderSettings(supersample=1, **flat), n_frames=1).magnitude_clean
    fine = render(ring, motion, RenderSettings(supersample=4, **flat), n_frames=1).magnitude_clean
    classes = np.array([0.15, 0.45, 1.0])
    assert np.all(np.min(np.abs(coarse[..., None] - classes), axis=-1) < 1e-6)
    mixed = np.min(np.abs(fine[..., None] - classes), axis=-1) > 1e-3
    assert mixed.sum() > 100  # edge pixels between two classes
    assert np.all((fine >= 0.15 - 1e-6) & (fine <= 1.0 + 1e-6))


# ----------------------------------------------------------------------------- noise


def test_magnitude_snr_matches_the_setting(default_study):
    study, _ = default_study
    clean = study.magnitude_clean.astype(np.float64)
    noise = study.magnitude.astype(np.float64) - clean
    snr = 20 * np.log10(np.sqrt(np.mean(clean**2)) / np.sqrt(np.mean(noise**2)))
    assert abs(snr - 25.0) < 1.0  # measured 25.02 dB


def test_phase_is_wrapped_into_half_open_interval(default_study):
    study, _ = default_study
    assert np.all(study.phase >= -np.float32(np.pi)) and np.all(study.phase < np.float32(np.pi))
    assert np.all(np.abs(study.velocity) <= study.venc_mm_s)
    np.testing.assert_allclose(study.velocity, study.phase * study.venc_mm_s / np.pi, rtol=1e-6, atol=1e-6)
    edge = np.array([np.pi, -np.pi, 3 * np.pi, np.nextafter(np.pi, 0), -1e-20])
    wrapped = wrap_phase(edge)
    assert np.all(wrapped >= -np.float32(np.pi)) and np.all(wrapped < np.float32(np.pi))


def test_velocity_matches_truth_to_the_phase_noise_at_40_db(ring, motion):
    study = render(ring, motion, RenderSettings(snr_db=40.0), seed=1)
    residual = wall_values(study, study.velocity - study.truth_velocity).astype(np.float64)
    magnitude = np.broadcast_to(study.magnitude_clean[:, None], study.velocity.shape)
    expected_std = study.venc_mm_s / np.pi * study.noise_sigma / wall_values(study, magnitude)
    # Measured rms 0.050 mm/s (VENC 15 mm/s), max 0.27; normalised by sigma / m the rms is 0.998:
    # the phase noise is sigma / magnitude, as stated.
    assert np.sqrt(np.mean(residual**2)) < 0.1
    z = residual / expected_std
    assert 0.9 < np.sqrt(np.mean(z**2)) < 1.1


def test_phase_is_uniform_where_there_is_no_signal(ring, motion):
    study = render(ring, motion, RenderSettings(background=0.0), seed=3, n_frames=5)
    empty = np.broadcast_to((study.magnitude_clean == 0)[:, None], study.phase.shape)
    phase = study.phase[empty].astype(np.float64)
    assert phase.size > 50_000
    # Uniform on [-pi, pi): std pi / sqrt(3) = 1.814 (measured 1.813), mean 0.
    assert abs(phase.std() - np.pi / np.sqrt(3)) < 0.02
    assert abs(phase.mean()) < 0.02
    quarters = np.histogram(phase, bins=4, range=(-np.pi, np.pi))[0] / phase.size
    np.testing.assert_allclose(quarters, 0.25, atol=0.01)


def test_velocity_wraps_beyond_venc(ring, motion):
    venc = 7.0  # max |v| in the wall is 10.2 mm/s
    study = render(ring, motion, RenderSettings(snr_db=60.0, venc_mm_s=venc), seed=2)
    assert study.venc_mm_s == venc
    truth = wall_values(study, study.truth_velocity).astype(np.float64)
    measured = wall_values(study, study.velocity).astype(np.float64)
    high = np.abs(truth) > 1.02 * venc
    low = np.abs(truth) < 0.98 * venc
    assert high.sum() > 1000  # measured 11848 wall samples wrap
    # Measured max errors 0.011 mm/s on both sides at 60 dB.
    np.testing.assert_allclose(measured[high], truth[high] - 2 * venc * np.sign(truth[high]), atol=0.05)
    np.testing.assert_allclose(measured[low], truth[low], atol=0.05)


def test_default_venc_rounds_up_to_five():
    assert default_venc(np.array([[10.3, -2.0]])) == 15.0
    assert default_venc(np.array([[-12.0]])) == 15.0  # 1.25 x 12 = 15 exactly
    assert default_venc(np.zeros((2, 4))) == 5.0


# ----------------------------------------------------------------------------- PNG encoding


def test_velocity_png_round_trip():
    venc = 40.0
    velocity = np.random.default_rng(7).uniform(-venc, venc, (3, 2, 16, 16))
    images = encode_velocity_png(velocity, venc)
    assert images.dtype == np.uint16 and images.shape == velocity.shape
    back = decode_velocity_png(images, venc)
    assert np.max(np.abs(back - velocity)) <= 2 * venc / 65535  # rounding: at most half of that
    np.testing.assert_array_equal(encode_velocity_png(np.array([-venc, venc, -2 * venc, 2 * venc]), venc), [0, 65535, 0, 65535])
    np.testing.assert_allclose(decode_velocity_png(np.array([0, 255], dtype=np.uint8), venc), [-venc, venc])
    with pytest.raises(ValueError, match="venc"):
        encode_velocity_png(velocity, 0.0)
    with pytest.raises(ValueError, match="venc"):
        decode_velocity_png(images, -1.0)


# ----------------------------------------------------------------------------- determinism


def test_same_seed_same_study_other_seed_other_noise(ring, motion):
    first = render(ring, motion, seed=11, n_frames=3)
    again = render(ring, motion, seed=11, n_frames=3)
    other = render(ring, motion, seed=12, n_frames=3)
    for name in ("magnitude", "magnitude_clean", "velocity", "phase", "truth_velocity", "truth_displacement"):
        np.testing.assert_array_equal(getattr(first, name), getattr(again, name), err_msg=name)
    assert not np.array_equal(first.magnitude, other.magnitude)
    assert not np.array_equal(first.phase, other.phase)
    np.testing.assert_array_equal(first.truth_displacement, other.truth_displacement)
    np.testing.assert_array_equal(first.myocardium_mask, other.myocardium_mask)


# ----------------------------------------------------------------------------- tags


def test_tags_move_with_the_tissue(ring, motion):
    settings = RenderSettings(snr_db=None, tags=True)
    study = render(ring, motion, settings)
    depth = np.linspace(settings.tag_depth_start, settings.tag_depth_end, 20)
    rows, cols = np.nonzero(ndimage.binary_erosion(study.myocardium_mask[0], iterations=2))

    def tag_contrast(t, x, y):
        # 1 on a tag line, 0 between, whatever the fading depth.
        image = study.magnitude_clean[t].astype(np.float64)
        return (1 - ndimage.map_coordinates(image, [y, x], order=1) / settings.myocardium) / depth[t]

    reference = tag_contrast(0, cols, rows)
    assert reference.std() > 0.2  # the tags are there (measured 0.34)
    for t in (5, 10, 19):
        x = cols + study.truth_displacement[t, 0, rows, cols]
        y = rows + study.truth_displacement[t, 1, rows, cols]
        tracked = np.abs(tag_contrast(t, x, y) - reference).mean()
        static = np.abs(tag_contrast(t, cols, rows) - reference).mean()
        # Measured tracked 0.036 / 0.030 / 0.033 (bilinear sampling of 2 mm lines on 1 mm
        # pixels) against static 0.079 / 0.27 / 0.75 at frames 5 / 10 / 19.
        assert tracked < 0.05, t
        assert tracked < 0.6 * static, t
    # The tags fade: the wall's darkest pixels are lighter at the last frame.
    wall0, wall_end = study.myocardium_mask[0], study.myocardium_mask[-1]
    assert study.magnitude_clean[-1][wall_end].min() > study.magnitude_clean[0][wall0].min() + 0.1


# ----------------------------------------------------------------------------- errors


@pytest.mark.parametrize(
    "kwargs, name",
    [
        ({"size": 8}, "size"),
        ({"size": 15}, "size"),
        ({"size": 64.0}, "size"),
        ({"snr_db": float("nan")}, "snr_db"),
        ({"snr_db": float("inf")}, "snr_db"),
        ({"supersample": 0}, "supersample"),
        ({"supersample": 2.5}, "supersample"),
        ({"spacing_mm": 0.0}, "spacing_mm"),
        ({"venc_mm_s": -5.0}, "venc_mm_s"),
        ({"tag_depth_start": 1.5}, "tag_depth_start"),
        ({"tag_spacing_mm": float("nan")}, "tag_spacing_mm"),
        ({"blood": -1.0}, "blood"),
    ],
)
def test_bad_settings_raise_naming_the_argument(kwargs, name):
    with pytest.raises(ValueError, match=name):
        RenderSettings(**kwargs)


def test_bad_inputs_raise_naming_the_argument(ring, motion):
    mesh, endo, epi = ring
    U, V, _ = motion
    rng = np.random.default_rng(0)
    with pytest.raises(ValueError, match="U must have shape"):
        render_frames(mesh.nodes, mesh.elements, endo, epi, U[:, :-2], V, rng=rng)
    with pytest.raises(ValueError, match="U and V"):
        render_frames(mesh.nodes, mesh.elements, endo, epi, U, V[:3], rng=rng)
    with pytest.raises(ValueError, match="endo"):
        render_frames(mesh.nodes, mesh.elements, endo[:2], epi, U, V, rng=rng)
    with pytest.raises(ValueError, match="rng"):
        render_frames(mesh.nodes, mesh.elements, endo, epi, U, V, rng=0)
    with pytest.raises(ValueError, match="E_element"):
        render_frames(mesh.nodes, mesh.elements, endo, epi, U, V, rng=rng, E_element=np.ones(3))
    with pytest.raises(ValueError, match="counter-clockwise"):
        render_frames(mesh.nodes, mesh.elements[:, [0, 2, 1, 5, 4, 3]], endo, epi, U, V, rng=rng)
    crushed = U.copy()
    crushed[-1] *= -30.0  # pulls the inner ring through the outer one
    with pytest.raises(ValueError, match="frame 19"):
        render_frames(mesh.nodes, mesh.elements, endo, epi, crushed, V, rng=rng)
