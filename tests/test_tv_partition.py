"""The TV estimate refitted on its own partition (``priors``, ``ls_regularised.refit_on_partition``).

TV pulls every region towards its neighbours with the constant force W delta across its rim, so a
small stiff disc comes out low; the refit cuts the jumps TV found, merges back the boundaries the
data do not support, and solves again with no force across the cuts.
"""
import numpy as np
import pytest

from elastomap.stages import rect_benchmark as rect
from elastomap.stages.identify import IdentifierSettings, identify, prepare_prior
from elastomap.stages.identify.priors import (
    JUMP_DELTAS,
    merge_unsupported_regions,
    neighbour_pairs,
    partition_regions,
    partition_weights,
    tv_weights,
)


def chain_pairs(n: int) -> np.ndarray:
    return np.column_stack([np.arange(n - 1), np.arange(1, n)])


def test_partition_cuts_exactly_the_differences_tv_treats_as_edges():
    pairs = chain_pairs(6)
    delta = 1.5
    edge = JUMP_DELTAS * delta
    theta = np.array([75.0, 75.5, 76.0, 105.0, 105.0 - 0.99 * edge, 105.0 - 0.99 * edge + 1.01 * edge])
    weights = partition_weights(theta, pairs, delta)
    d = np.abs(np.diff(theta))
    np.testing.assert_array_equal(weights, (d <= JUMP_DELTAS * delta).astype(float))
    assert np.all(tv_weights(theta, pairs, delta)[weights == 0] < 1.0 / JUMP_DELTAS)
    np.testing.assert_array_equal(partition_regions(weights, pairs, 6), [0, 0, 0, 1, 1, 2])


def test_a_boundary_the_data_do_not_support_is_merged_and_a_supported_one_kept():
    # A chain of 9 elements whose data estimate y has a real jump (10 -> 20 kPa, each element known to
    # 0.1 kPa) between elements 5 and 6, and elements 0-2 and 3-5 apart by 0.02 kPa only: the partition
    # {0-2}, {3-5}, {6-8} must lose its first boundary and keep the second. The quadratic of the data
    # is chi^2(theta) = (theta - y)^T F (theta - y), so at theta = y its gradient is zero.
    pairs = chain_pairs(9)
    y = np.array([10.0, 10.0, 10.0, 10.02, 10.02, 10.02, 20.0, 20.0, 20.0])
    F = np.diag(np.full(9, 100.0))
    regions = merge_unsupported_regions(np.array([0, 0, 0, 1, 1, 1, 2, 2, 2]), pairs, y, F, np.zeros(9), 10**5)
    np.testing.assert_array_equal(regions, [0, 0, 0, 0, 0, 0, 1, 1, 1])
    # The same jump seen a hundred times less precisely (std 10 kPa per element) is not supported.
    regions = merge_unsupported_regions(np.array([0, 0, 0, 1, 1, 1, 2, 2, 2]), pairs, y, F / 1e4, np.zeros(9), 10**5)
    np.testing.assert_array_equal(regions, np.zeros(9))


def test_of_two_unsupported_boundaries_the_one_between_alike_regions_goes_first():
    # Region 1 (two elements, poorly seen) sits between 0 (75 kPa) and 2 (also poorly seen, 110 kPa); its
    # estimate is 104: neither boundary is supported alone, so 1 joins 2 (the alike one), and the jump
    # 75 -> 107 that remains is supported.
    pairs = chain_pairs(6)
    y = np.array([75.0, 75.0, 104.0, 104.0, 110.0, 110.0])
    F = np.diag([100.0, 100.0, 0.05, 0.05, 0.05, 0.05])
    regions = merge_unsupported_regions(np.array([0, 0, 1, 1, 2, 2]), pairs, y, F, np.zeros(6), 10**5)
    np.testing.assert_array_equal(regions, [0, 0, 1, 1, 1, 1])


@pytest.fixture(scope="module")
def poisson_20db(small_rect):
    return rect.identification_problem(small_rect, *rect.noisy_measurements(small_rect, "poisson", 20.0, 1))


@pytest.mark.slow
def test_the_refit_finds_the_true_regions_and_removes_tvs_contrast_loss(small_rect, poisson_20db):
    # h = 4, 20 dB Poisson, seed 1: TV left the region RMSE at 3.3 / 5.3 / 5.0 kPa, its hard disc split
    # 9-10 kPa apart. The refit's partition is the truth's three regions, and every region RMSE falls.
    mesh = small_rect.model.mesh
    prepared = {refit: prepare_prior(poisson_20db, IdentifierSettings(prior="tv", tv_refit=refit)) for refit in (False, True)}
    choice = prepared[True].choice
    assert choice.edge_weights is not None and prepared[False].choice.edge_weights is None
    regions = partition_regions(choice.edge_weights, neighbour_pairs(mesh), mesh.n_elements)
    assert choice.diagnostics["partition_regions"] == 3
    # The same partition as the truth's, up to the labels.
    assert len({(a, b) for a, b in zip(regions, mesh.regions)}) == 3
    tv, _ = rect.region_scores(prepared[False].choice.estimate, mesh)
    refit, failed = rect.region_scores(choice.estimate, mesh)
    assert not failed
    for name in tv:
        assert refit[name]["rmse"] < tv[name]["rmse"], (name, tv[name], refit[name])
    assert choice.diagnostics["tv_prior_weight"] > 0 and choice.diagnostics["partition_constant"]


@pytest.mark.slow
def test_the_filters_run_two_passes_with_the_refitted_graph(small_rect, poisson_20db):
    settings = IdentifierSettings(prior="tv")
    prepared = prepare_prior(poisson_20db, settings)
    result = identify("npfsi", poisson_20db, settings, prepared=prepared)
    assert len(result.history) == 2 * poisson_20db.n_frames  # FIXED_GRAPH_PASSES: nothing is reweighted
    assert result.diagnostics["partition_regions"] == 3
    regions, failed = rect.region_scores(result.E, small_rect.model.mesh)
    assert not failed
    for name, r in regions.items():
        assert abs(r["mean"] / r["true"] - 1) < 0.03, (name, r)
