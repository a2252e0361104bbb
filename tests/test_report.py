"""The report stage: rasterisation of element values, the infarct metrics of SPEC section 8, the figures.

Ground truth is computed here independently: a hand-worked pixel table, matplotlib's trapezoid-map
triangle finder, brute-force pairwise ROC counts, brute-force distances in mm.
"""
import imageio.v3 as iio
import numpy as np
import pytest
from matplotlib.tri import Triangulation

from elastomap.pipeline import figures
from elastomap.stages import report
from tests.conftest import grid_wall_mesh

NAN = np.nan

# Unit square split along its diagonal y = x: element 0 below it (y < x), element 1 above it.
SQUARE_NODES = np.array([[0.0, 0.0], [1.0, 0.0], [1.0, 1.0], [0.0, 1.0]])
SQUARE_TRIANGLES = np.array([[0, 1, 2], [0, 2, 3]])
SQUARE_SPACING = (0.5, 0.25)  # (row, column) mm: pixel (r, c) is at x = 0.25 c, y = 0.5 r
# By hand, on a 4 x 6 grid (x = 0 ... 1.25 mm, y = 0 ... 1.5 mm): 1 where y < x, 2 where y > x,
# 1 on the diagonal (shared edge: the lower element index wins), NaN for x > 1 or y > 1.
SQUARE_EXPECTED = np.array([
    [1, 1, 1, 1, 1, NAN],  # y = 0: (0, 0) is a corner on the diagonal
    [2, 2, 1, 1, 1, NAN],  # y = 0.5: x = 0.5 is on the diagonal
    [2, 2, 2, 2, 1, NAN],  # y = 1: x = 1 is the corner (1, 1) on the diagonal
    [NAN] * 6,
])


def test_rasterize_unit_square_matches_hand_computation():
    image = report.rasterize_elements(SQUARE_NODES, SQUARE_TRIANGLES, np.array([1.0, 2.0]), (4, 6), SQUARE_SPACING)
    assert image.dtype == np.float32 and image.shape == (4, 6)
    np.testing.assert_array_equal(image, SQUARE_EXPECTED)


def test_rasterize_six_node_triangles_use_their_vertices():
    midpoints = np.array([[0.5, 0.0], [1.0, 0.5], [0.5, 0.5], [0.5, 1.0], [0.0, 0.5]])
    nodes = np.vstack([SQUARE_NODES, midpoints])
    # [v0, v1, v2, m01, m12, m20]
    quadratic = np.array([[0, 1, 2, 4, 5, 6], [0, 2, 3, 6, 7, 8]])
    image = report.rasterize_elements(nodes, quadratic, np.array([1.0, 2.0]), (4, 6), SQUARE_SPACING)
    np.testing.assert_array_equal(image, SQUARE_EXPECTED)


def test_rasterize_agrees_with_matplotlib_trifinder_on_a_perturbed_grid():
    """1500 elements on a 112 x 112 px grid, a hole in the middle, anisotropic pixels."""
    rng = np.random.default_rng(3)
    nx, ny = 31, 26  # 30 x 25 cells, two triangles each
    x, y = np.meshgrid(np.linspace(5.0, 95.0, nx), np.linspace(8.0, 70.0, ny))
    nodes = np.column_stack([x.ravel(), y.ravel()]) + rng.uniform(-0.6, 0.6, (nx * ny, 2))
    i, j = np.meshgrid(np.arange(nx - 1), np.arange(ny - 1))
    n00 = (j * nx + i).ravel()
    cells = np.column_stack([n00, n00 + 1, n00 + nx + 1, n00 + nx])
    triangles = np.vstack([cells[:, [0, 1, 2]], cells[:, [0, 2, 3]]])
    triangles = triangles[np.linalg.norm(nodes[triangles].mean(axis=1) - [50.0, 40.0], axis=1) > 12.0]
    values = rng.uniform(10.0, 100.0, len(triangles))
    spacing = (0.7, 0.9)

    image = report.rasterize_elements(nodes, triangles, values, (112, 112), spacing)

    rows, cols = np.mgrid[0:112, 0:112]
    finder = Triangulation(nodes[:, 0], nodes[:, 1], triangles).get_trifinder()
    found = finder(cols.ravel() * spacing[1], rows.ravel() * spacing[0]).reshape(112, 112)
    expected = np.where(found >= 0, values[np.maximum(found, 0)], np.nan)
    assert np.isnan(image).sum() > 0 and np.isfinite(image).sum() > 5000
    np.testing.assert_allclose(image, expected.astype(np.float32), rtol=0, atol=0)


def brute_force_auc(scores, positive):
    """Fraction of (infarct, non-infarct) pairs ranked correctly, ties counted 1/2."""
    pos, neg = scores[positive], scores[~positive]
    diff = pos[:, None] - neg[None, :]
    return (np.sum(diff > 0) + 0.5 * np.sum(diff == 0)) / diff.size


def test_auc_equals_brute_force_pair_count_with_ties():
    rng = np.random.default_rng(7)
    stiffness = rng.integers(1, 6, (9, 11)).astype(float)  # 5 levels: many ties
    stiffness[rng.random((9, 11)) < 0.3] = np.nan  # outside the wall
    mask = rng.random((9, 11)) < 0.35
    mask[0, 0] = True  # the mask may extend outside the wall: those pixels are ignored
    stiffness[0, 0] = np.nan
    wall = np.isfinite(stiffness)

    metrics = report.infarct_metrics(stiffness, mask, (1.0, 1.0), remote_distance_mm=0.0)

    assert metrics["auc"] == pytest.approx(brute_force_auc(stiffness[wall], mask[wall]), abs=1e-12)
    assert metrics["n_infarct_px"] == np.sum(mask & wall)


def test_auc_is_one_for_a_separating_map_and_one_half_for_a_constant_map():
    mask = np.zeros((20, 20), dtype=bool)
    mask[2:8, 3:15] = True
    separating = np.where(mask, 3.0, 1.0)
    constant = np.full((20, 20), 42.0)
    assert report.infarct_metrics(separating, mask, 1.0)["auc"] == 1.0
    assert report.infarct_metrics(constant, mask, 1.0)["auc"] == 0.5


def test_dice_is_one_when_the_high_mode_is_exactly_the_infarct():
    rng = np.random.default_rng(1)
    mask = np.zeros((30, 30), dtype=bool)
    mask[5:15, 5:20] = True
    stiffness = np.where(mask, 90.0, 30.0) + rng.normal(0.0, 3.0, mask.shape)
    stiffness[25:, :] = np.nan
    assert report.infarct_metrics(stiffness, mask, (1.0, 1.0))["dice"] == 1.0


def test_dice_counts_high_pixels_outside_the_infarct():
    mask = np.zeros((30, 30), dtype=bool)
    mask[5:15, 5:20] = True  # 150 px
    stiffness = np.where(mask, 90.0, 30.0)
    stiffness[25, :10] = 90.0  # 10 false positives, far from the infarct
    assert report.infarct_metrics(stiffness, mask, 1.0)["dice"] == pytest.approx(2 * 150 / (150 + 160), abs=1e-12)


def brute_force_distance_mm(mask, spacing):
    """Euclidean distance (mm) from each pixel centre to the nearest pixel centre of ``mask``."""
    rows, cols = np.mgrid[0:mask.shape[0], 0:mask.shape[1]]
    points = np.column_stack([rows.ravel() * spacing[0], cols.ravel() * spacing[1]])
    infarct = points[mask.ravel()]
    return np.min(np.linalg.norm(points[:, None, :] - infarct[None, :, :], axis=2), axis=1).reshape(mask.shape)


def test_ratio_excludes_the_five_mm_band_with_anisotropic_spacing():
    spacing = (0.7, 1.3)  # (row, column) mm
    shape = (26, 18)
    mask = np.zeros(shape, dtype=bool)
    mask[8:14, 3:7] = True
    distance = brute_force_distance_mm(mask, spacing)
    stiffness = np.where(mask, 3.0, np.where(distance > 5.0, 1.0, 50.0))
    stiffness[:, 10:] = np.nan  # the wall ends before the remote region becomes large
    wall = np.isfinite(stiffness)
    band = wall & ~mask & (distance <= 5.0)
    remote = wall & (distance > 5.0)
    # The construction makes the band outweigh the remote wall: including it would move the median to 50.
    assert band.sum() > remote.sum() > 0
    # With the spacings swapped, or in pixel units, the remote set differs: the test sees anisotropy.
    for other in (spacing[::-1], (1.0, 1.0)):
        assert np.sum(wall & (brute_force_distance_mm(mask, other) > 5.0)) != remote.sum()

    metrics = report.infarct_metrics(stiffness, mask, spacing)

    assert metrics["ratio"] == pytest.approx(3.0, abs=1e-12)
    assert metrics["n_remote_px"] == remote.sum()
    assert metrics["n_infarct_px"] == mask.sum()
    assert report.true_ratio(stiffness, mask, spacing) == pytest.approx(3.0, abs=1e-12)


def test_metrics_reject_a_mask_on_another_grid_and_empty_groups():
    stiffness = np.ones((10, 10))
    with pytest.raises(ValueError, match="infarct_mask has shape"):
        report.infarct_metrics(stiffness, np.zeros((10, 11), dtype=bool), 1.0)
    with pytest.raises(ValueError, match="no infarct pixel"):
        report.infarct_metrics(stiffness, np.zeros((10, 10), dtype=bool), 1.0)
    mask = np.zeros((10, 10), dtype=bool)
    mask[3:7, 3:7] = True
    with pytest.raises(ValueError, match="no remote pixel"):
        report.infarct_metrics(stiffness, mask, 1.0)  # every pixel is within sqrt(18) mm
    with pytest.raises(ValueError, match="no remote pixel"):
        report.true_ratio(stiffness, mask, 1.0)


def test_modulus_summary_on_known_percentiles():
    summary = report.modulus_summary(np.arange(101.0)[::-1])
    assert summary == {"median": 50.0, "p05": 5.0, "p95": 95.0}
    assert all(type(v) is float for v in summary.values())
    with pytest.raises(ValueError, match="non-finite"):
        report.modulus_summary(np.array([1.0, np.nan]))


@pytest.fixture(scope="module")
def small_case():
    """A rectangular 'wall' frame around a cavity on a 40 x 48 grid, meshed with grid triangles."""
    rng = np.random.default_rng(0)
    spacing = (0.8, 1.0)
    shape = (40, 48)
    nodes, triangles = grid_wall_mesh()
    centroids = nodes[triangles].mean(axis=1)
    labels = (centroids[:, 0] > 30.0).astype(int)
    E = np.where(labels == 1, 90.0, 30.0) * rng.uniform(0.9, 1.1, len(triangles))
    stiffness = report.rasterize_elements(nodes, triangles, E, shape, spacing)
    wall = np.isfinite(stiffness)
    rows, cols = np.mgrid[0:shape[0], 0:shape[1]]
    infarct = wall & (cols * spacing[1] > 30.0)
    displacement = np.stack([0.05 * (cols - 24.0), 0.03 * (rows - 20.0)]) * wall
    history = 50.0 + (E - 50.0) * (1.0 - np.exp(-np.arange(20)[:, None] / 5.0))
    return {
        "magnitude": rng.random(shape) + wall,
        "spacing_mm": spacing,
        "endo_mm": np.array([[14.0, 10.0], [34.0, 10.0], [34.0, 22.0], [14.0, 22.0]]),
        "epi_mm": np.array([[8.0, 6.0], [40.0, 6.0], [40.0, 26.0], [8.0, 26.0]]),
        "displacement": displacement,
        "wall": wall,
        "nodes": nodes,
        "triangles": triangles,
        "stiffness_map": stiffness,
        "infarct_mask": infarct,
        "history": history,
        "labels": labels,
    }


def png_shape(figsize, dpi):
    return (round(figsize[1] * dpi), round(figsize[0] * dpi))


def assert_nonblank_png(path, shape):
    assert path.stat().st_size > 0
    image = iio.imread(path)
    assert image.shape[:2] == shape
    assert image[..., :3].std() > 10  # not a blank page


@pytest.mark.parametrize("with_mask, scale", [(True, "absolute"), (False, "relative")])
def test_overlay_png_has_the_expected_size(tmp_path, small_case, with_mask, scale):
    c = small_case
    path = figures.write_overlay(
        tmp_path / "overlay.png", c["magnitude"], c["spacing_mm"], c["stiffness_map"],
        infarct_mask=c["infarct_mask"] if with_mask else None, nodes=c["nodes"], triangles=c["triangles"], scale=scale,
    )
    assert_nonblank_png(path, png_shape(figures.OVERLAY_FIGSIZE, figures.OVERLAY_DPI))


@pytest.mark.parametrize("with_mask", [True, False])
def test_summary_png_has_the_expected_size(tmp_path, small_case, with_mask):
    c = small_case
    path = figures.write_summary(
        tmp_path / "summary.png", magnitude=c["magnitude"], spacing_mm=c["spacing_mm"], endo_mm=c["endo_mm"],
        epi_mm=c["epi_mm"], displacement=c["displacement"], wall=c["wall"], nodes=c["nodes"],
        triangles=c["triangles"], stiffness_map=c["stiffness_map"],
        infarct_mask=c["infarct_mask"] if with_mask else None, history=c["history"],
        element_labels=c["labels"] if with_mask else None, title="small case",
    )
    assert_nonblank_png(path, png_shape(figures.SUMMARY_FIGSIZE, figures.SUMMARY_DPI))


def test_figures_leave_no_pyplot_figures(tmp_path, small_case):
    import matplotlib.pyplot as plt

    before = plt.get_fignums()
    c = small_case
    figures.write_overlay(tmp_path / "o.png", c["magnitude"], c["spacing_mm"], c["stiffness_map"])
    assert plt.get_fignums() == before


def test_overlay_rejects_a_map_on_another_grid(tmp_path, small_case):
    c = small_case
    with pytest.raises(ValueError, match="stiffness_map has shape"):
        figures.write_overlay(tmp_path / "o.png", c["magnitude"], c["spacing_mm"], c["stiffness_map"][:, :-1])


def test_scores_are_skipped_without_a_mask_or_with_an_empty_one_but_not_for_a_mask_off_the_wall():
    assert report.skipped_scores_reason(None) == "no infarct mask"
    assert report.skipped_scores_reason(np.zeros((5, 5), dtype=np.uint8)) == "infarct mask is empty (a healthy control)"
    off_wall = np.zeros((5, 5), dtype=bool)
    off_wall[0, 0] = True
    assert report.skipped_scores_reason(off_wall) is None
    with pytest.raises(ValueError, match="no infarct pixel"):
        report.infarct_metrics(np.where(off_wall, np.nan, 1.0), off_wall, 1.0)


def test_infarct_in_wall_is_the_count_the_metrics_report():
    rng = np.random.default_rng(5)
    stiffness = rng.uniform(10.0, 90.0, (30, 30))
    stiffness[:, 20:] = np.nan
    mask = np.zeros((30, 30), dtype=bool)
    mask[2:10, 15:25] = True  # 5 of its 10 columns outside the wall
    in_wall = report.infarct_in_wall(stiffness, mask)
    assert in_wall.sum() == 8 * 5 and in_wall.sum() < mask.sum()
    assert report.infarct_metrics(stiffness, mask, 1.0)["n_infarct_px"] == in_wall.sum()


def test_true_group_moduli_are_the_medians_of_the_metric_groups_and_the_whole_wall_without_infarct():
    spacing = (0.7, 1.3)
    mask = np.zeros((26, 18), dtype=bool)
    mask[8:14, 3:7] = True
    distance = brute_force_distance_mm(mask, spacing)
    # 200 in the infarct, 50 in the 5 mm band (in neither group), 75 in the remote wall.
    truth = np.where(mask, 200.0, np.where(distance > 5.0, 75.0, 50.0))
    assert report.true_group_moduli(truth, mask, spacing) == {"infarct": 200.0, "remote": 75.0}
    healthy = np.full((10, 10), 75.0)
    healthy[0] = np.nan
    assert report.true_group_moduli(healthy, np.zeros((10, 10)), 1.0) == {"infarct": None, "remote": 75.0}


def test_relative_std_summary_counts_elements_above_the_threshold():
    E = np.array([10.0, 20.0, 40.0, 80.0])
    std = np.array([1.0, 4.0, 24.0, 8.0])  # 10 %, 20 %, 60 %, 10 %
    assert report.relative_std_summary(E, std) == {"median_relative_std": pytest.approx(0.15),
                                                   "poorly_identified_fraction": 0.25}
    with pytest.raises(ValueError, match="shape"):
        report.relative_std_summary(E, std[:3])
