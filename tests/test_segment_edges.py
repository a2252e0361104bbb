"""Where the segment stage puts the contours on rendered rings whose edges are known exactly.

Each image is drawn from an intensity given as a function of radius (mm, 1 mm pixels) and
partial-volumed on the pixel grid, so the true edges are known to sub-pixel accuracy.
"""
from pathlib import Path

import imageio.v3 as iio
import numpy as np
import pytest

from elastomap.pipeline.phantom import make_phantom
from elastomap.stages.segment import SegmentSettings, segment, tag_peak

CENTRE = 64


def render(intensity, size: int = 128, sub: int = 4) -> np.ndarray:
    """(size, size) image: ``intensity(r_mm, angle_rad)`` at sub-pixel centres, block-averaged."""
    yy, xx = np.mgrid[: size * sub, : size * sub]
    x = (xx + 0.5) / sub - 0.5 - CENTRE
    y = (yy + 0.5) / sub - 0.5 - CENTRE
    values = intensity(np.hypot(x, y), np.mod(np.arctan2(y, x), 2 * np.pi))
    return values.reshape(size, sub, size, sub).mean(axis=(1, 3))


def contours(image, settings=SegmentSettings()):
    """(endo radii, epi radii) (180,) px about the known centre, of a static three-frame sequence."""
    result = segment(np.repeat(image[None], 3, axis=0), settings, lv_center=(CENTRE, CENTRE))
    radius = lambda contour: np.hypot(*(contour - CENTRE).T)  # noqa: E731
    return radius(result.endo[0]), radius(result.epi[0])


def sharp_ring(r, angle):
    return np.select([r < 20, r < 28], [1.0, 0.4], 0.1)


def trabeculated_ring(r, angle):
    """The pool's brightness falls linearly over 4 mm (18 to 22 mm) before the compact wall:
    a trabecular zone, which expert contours leave in the pool (their endocardium at 22 mm)."""
    return np.select([r < 18, r < 22, r < 28], [1.0, 1.0 - 0.6 * (r - 18) / 4, 0.4], 0.1)


def test_a_sharp_edge_is_found_where_it_is():
    endo, epi = contours(render(sharp_ring))
    assert abs(np.median(endo) - 20) < 0.35 and abs(np.median(epi) - 28) < 0.5


def test_a_broad_trabeculated_fall_is_left_in_the_pool():
    # Its half-way point is 20 mm; the end of the fall, where the compact wall starts, 22 mm.
    # Taking back the full blur of our own smoothing (the rule before) gave 21.3 mm.
    endo, _ = contours(render(trabeculated_ring))
    assert abs(np.median(endo) - 22) < 0.35, np.median(endo)


def test_a_papillary_muscle_attached_to_the_wall_does_not_dent_the_endocardium():
    def with_papillary(r, angle):
        x, y = r * np.cos(angle), r * np.sin(angle)
        return np.where(np.hypot(x - 17, y) < 5, 0.4, trabeculated_ring(r, angle))  # 1 cm across, at 0 deg

    image = render(with_papillary)
    at_muscle = np.r_[0:6, 175:180]  # rays within 10 degrees of it
    endo, _ = contours(image)
    assert abs(endo[at_muscle].min() - np.median(endo)) < 0.4, endo[at_muscle]
    # Without the closing the contour follows the muscle's edge inward (measured 2.8 px).
    endo_open, _ = contours(image, SegmentSettings(papillary_width_mm=0.0))
    assert np.median(endo_open) - endo_open[at_muscle].min() > 2.0


def test_a_hypertrophic_wall_in_a_dark_surrounding_is_found():
    # A 16 mm cavity in a 22 mm wall, nothing but background around: the window's threshold
    # takes the wall in with the pool (the rule before: "nothing but background around the
    # blood pool"), and a wall beyond 15 mm was not searched for.
    endo, epi = contours(render(lambda r, angle: np.select([r < 16, r < 38], [1.0, 0.4], 0.1)))
    assert abs(np.median(endo) - 16) < 0.35 and abs(np.median(epi) - 38) < 0.5, (np.median(endo), np.median(epi))


def test_a_dark_wall_beside_a_bright_uneven_pool_is_not_read_as_a_thick_wall():
    # High contrast: a wall at 0.2 of the pool, which brightens towards its centre (inflow), in a
    # dark surrounding; as little stands above the floor around the pool as around a thick wall.
    def uneven_pool(r, angle):
        return np.select([r < 12, r < 20, r < 28], [1.0, 1.0 - 0.5 * (r - 12) / 8, 0.2], 0.05)

    image = render(uneven_pool)
    endo, epi = contours(image)
    assert abs(np.median(endo) - 20) < 0.5 and abs(np.median(epi) - 28) < 0.5, (np.median(endo), np.median(epi))
    # Without the area test (the pool's brighter class is most of it, not a cavity inside a wall)
    # the pool shrank to that class and the wall ended at 22 px.
    _, epi_unguarded = contours(image, SegmentSettings(thick_wall_area_ratio=1.0))
    assert np.median(epi_unguarded) < 25


def test_the_dark_line_before_epicardial_fat_is_the_epicardium():
    def with_fat(r, angle):
        upper = angle < np.pi  # fat over half the ring, beyond a 1.5 mm dark chemical-shift line
        line = upper & (r >= 28) & (r < 29.5)
        fat = upper & (r >= 29.5) & (r < 34)
        return np.where(line, 0.05, np.where(fat, 0.9, sharp_ring(r, angle)))

    _, epi = contours(render(with_fat))
    assert abs(np.median(epi[10:80]) - 28) < 0.5, np.median(epi[10:80])  # the rule before: 29.5, past the line
    assert abs(np.median(epi[100:170]) - 28) < 0.5


@pytest.mark.parametrize("tags", [False, True])
def test_tagged_sequences_are_told_from_untagged_ones(tmp_path, tags):
    make_phantom(tmp_path / "s", frames=2, seed=3, tags=tags)
    first = iio.imread(sorted(Path(tmp_path / "s" / "magnitude").glob("*.png"))[0]).astype(float)
    ratio = SegmentSettings().tag_peak_ratio
    peak = tag_peak(first, 1.0)  # measured 7 untagged, 3200 tagged; 14-43 on the real patient's slices
    assert peak > 10 * ratio if tags else peak < ratio / 5, peak


def test_ray_levels_equal_numpys_nanpercentile():
    import warnings

    from elastomap.stages.segment import ray_level

    rng = np.random.default_rng(0)
    profiles, radii = rng.random((180, 300)), np.arange(300) * 0.25
    inner = rng.uniform(0, 40, 180)
    outer = inner + rng.uniform(-2, 30, 180)  # some rays with nothing between: NaN
    between = (radii[None] >= inner[:, None]) & (radii[None] <= outer[:, None])
    for percentile in (0, 5, 50, 75, 100):
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", RuntimeWarning)
            expected = np.nanpercentile(np.where(between, profiles, np.nan), percentile, axis=1)
        np.testing.assert_allclose(ray_level(profiles, radii, inner, outer, percentile), expected, atol=1e-15)
