"""What an image tracker sees of the wall's motion (``stages.identify.aperture``): the structure tensor of a
uniform wall points across it, tags fill it in along it; and the per-node weights that follow."""
import numpy as np
import pytest

from elastomap.stages.fem.active import circumferential_directions
from elastomap.stages.fem.assembly import ElasticModel
from elastomap.stages.identify.active import identify_contractility
from elastomap.stages.identify.aperture import along_wall_std_ratio, wall_frame_weights
from elastomap.stages.phantom.cycle import simulate_cycle
from elastomap.stages.phantom.physics import DENSITY_KG_MM3, POISSON, PhantomGeometry
from elastomap.stages.report import roc_auc
from elastomap.stages.wall_settings import WallSettings

CENTER = np.array([48.0, 48.0])  # mm, 1 mm pixels


def ring_image(tags: bool, rng, noise: float = 0.02) -> tuple[np.ndarray, np.ndarray]:
    """Two frames (2, H, W) of a still ring (the wall 20-30 mm about CENTER) with fresh noise each, and its wall."""
    rows, cols = np.mgrid[:96, :96].astype(float)
    r = np.hypot(cols - CENTER[0], rows - CENTER[1])
    wall = (r >= 20) & (r <= 30)
    image = np.where(r < 20, 1.0, np.where(wall, 0.35, 0.1))
    if tags:
        image = image * (1 - 0.7 * np.cos(np.pi * cols / 7.0) ** 8) * (1 - 0.7 * np.cos(np.pi * rows / 7.0) ** 8)
    return image + noise * rng.standard_normal((2,) + image.shape), wall


def test_a_uniform_wall_is_seen_across_and_a_tagged_one_along_it_too():
    rng = np.random.default_rng(0)
    plain = along_wall_std_ratio(*ring_image(False, rng), CENTER, (1.0, 1.0))
    tagged = along_wall_std_ratio(*ring_image(True, rng), CENTER, (1.0, 1.0))
    noisier = along_wall_std_ratio(*ring_image(False, rng, noise=0.06), CENTER, (1.0, 1.0))
    assert plain > 5 and tagged < 2, (plain, tagged)  # measured 7.2 and 1.6
    # The noise's own gradients are no along-wall structure: they are taken off (3x the noise: 6.7; 4.7 if kept).
    assert noisier > 0.85 * plain, (noisier, plain)
    assert along_wall_std_ratio(np.zeros((2, 96, 96)), ring_image(False, rng)[1], CENTER, (1.0, 1.0)) == 1.0


def test_the_weights_turn_a_node_displacement_into_its_across_and_scaled_along_parts():
    nodes = np.array([[58.0, 48.0], [48.0, 20.0], [30.0, 66.0]])
    along = circumferential_directions(nodes, CENTER)
    across = np.column_stack([along[:, 1], -along[:, 0]])
    W = wall_frame_weights(nodes, CENTER, 4.0)
    u = (2.0 * across + 3.0 * along).ravel()  # interleaved
    np.testing.assert_allclose((W @ u).reshape(-1, 2), np.tile([2.0, 0.75], (3, 1)), atol=1e-12)


@pytest.fixture(scope="module")
def coarse_beat():
    return simulate_cycle(PhantomGeometry(), n_circumferential=48)


def test_an_along_wall_tracking_error_is_kept_out_of_the_tensions_by_the_aperture_weights(coarse_beat):
    beat, motion = coarse_beat, coarse_beat.motion
    window = slice(0, beat.es + 1)
    model = ElasticModel.build(motion.mesh, nu=POISSON, density=DENSITY_KG_MM3)
    rise = motion.pressure_kpa[window] - motion.pressure_kpa[0]
    nodes = motion.mesh.nodes
    along = circumferential_directions(nodes, nodes[motion.mesh.boundary["endo"]].mean(axis=0))
    # The aperture problem at its extreme: the tracker sees the radial motion and none of the along-wall motion.
    nodal = motion.U[window].reshape(len(rise), -1, 2)
    seen = nodal - np.sum(nodal * along, axis=2, keepdims=True) * along
    U = seen.reshape(len(rise), -1) + np.random.default_rng(0).normal(0, 0.05, motion.U[window].shape)
    infarct = motion.mesh.regions == 1
    scores = [roc_auc(-identify_contractility("npfsi", model, motion.E, U, rise, WallSettings(),
                                              along_wall_std_ratio=ratio).tension, infarct) for ratio in (1.0, 10.0)]
    # measured 0.547 unweighted, 0.729 at a ratio of 10 (the cycle phantoms' untagged walls read 6.7-24.4)
    assert scores[1] > scores[0] + 0.1, scores
