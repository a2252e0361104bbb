"""First-order normalised convolution: linear fields exact up to and past the mask's edge."""
import numpy as np
import pytest
from scipy import ndimage

from elastomap.stages.masked_fields import extend_beyond_mask, fit_with_leverage, local_linear_fit


def ring(size=96, inner=20.0, outer=32.0):
    rows, cols = np.mgrid[:size, :size].astype(float)
    radius = np.hypot(rows - size / 2, cols - size / 2)
    return rows, cols, (radius > inner) & (radius < outer)


def test_a_linear_field_is_reproduced_inside_and_up_to_two_pixels_beyond_the_mask():
    rows, cols, mask = ring()
    field = np.stack([0.3 * rows - 0.1 * cols + 2.0, 0.05 * cols])
    values, support = local_linear_fit(field, mask, 1.5)
    band = (ndimage.distance_transform_edt(~mask) <= 2.0) & support
    assert band.sum() > mask.sum() * 0.3
    assert np.abs(values - field)[:, band | mask].max() < 1e-4


def test_the_zeroth_order_masked_average_is_biased_at_the_edge_and_the_first_order_fit_is_not():
    rows, cols, mask = ring()
    field = (0.2 * rows)[None]
    edge = mask & ~ndimage.binary_erosion(mask)
    weights = ndimage.gaussian_filter(mask.astype(float), 1.5)
    zeroth = ndimage.gaussian_filter(field[0] * mask, 1.5) / np.maximum(weights, 1e-12)
    assert np.abs(zeroth - field[0])[edge].max() > 0.05  # pulled towards the interior
    first, _ = local_linear_fit(field, mask, 1.5)
    assert np.abs(first[0] - field[0])[edge].max() < 1e-5


def test_noise_is_averaged_and_the_field_kept_inside_when_extending():
    rows, cols, mask = ring()
    rng = np.random.default_rng(0)
    noisy = (0.1 * cols + rng.normal(0, 1.0, cols.shape))[None]
    smoothed, _ = local_linear_fit(noisy, mask, 2.0)
    assert np.std((smoothed - 0.1 * cols)[0][mask]) < 0.35
    extended = extend_beyond_mask(noisy, mask)
    np.testing.assert_array_equal(extended[:, mask], noisy[:, mask])


def test_a_non_positive_scale_is_refused():
    _, _, mask = ring()
    with pytest.raises(ValueError, match="sigma_px"):
        local_linear_fit(np.zeros((1,) + mask.shape), mask, 0.0)


def test_the_leverage_is_each_pixels_own_weight_in_its_fit():
    # Against the fit itself: a unit change of one pixel changes its own fitted value by its leverage.
    rows, cols, mask = ring(size=48, inner=8.0, outer=15.0)
    rng = np.random.default_rng(1)
    certainty = mask * rng.uniform(0.5, 2.0, mask.shape)
    field = rng.standard_normal((1,) + mask.shape)
    for sigma in (0.7, 2.0):
        values, leverage = fit_with_leverage(field, certainty, sigma)
        np.testing.assert_allclose(values, local_linear_fit(field, certainty, sigma)[0], atol=1e-12)
        for r, c in np.argwhere(mask)[rng.choice(mask.sum(), 8, replace=False)]:
            moved = field.copy()
            moved[0, r, c] += 1.0
            change = local_linear_fit(moved, certainty, sigma)[0][0, r, c] - values[0, r, c]
            assert abs(change - leverage[r, c]) < 1e-10
