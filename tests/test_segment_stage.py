"""The segment stage against the phantoms' truth masks, and its errors."""
import imageio.v3 as iio
import numpy as np
import pytest
from skimage.draw import disk

from elastomap.pipeline.phantom import make_phantom
from elastomap.stages.segment import segment


def dice(a, b):
    return 2 * (a & b).sum() / (a.sum() + b.sum())


@pytest.mark.parametrize(
    "options,minimum",
    [
        ({}, 0.90),
        ({"tags": True}, 0.90),
        ({"shape_irregularity": 0.08, "tags": True, "infarct_center_deg": 200.0}, 0.90),
        ({"snr_db": 15.0}, 0.85),
        ({"snr_db": 15.0, "tags": True, "shape_irregularity": 0.08}, 0.85),
        ({"realistic": True}, 0.90),
        ({"endo_radius_mm": 15.0, "epi_radius_mm": 33.0, "snr_db": 15.0}, 0.90),
        ({"endo_radius_mm": 15.0, "epi_radius_mm": 33.0, "realistic": True}, 0.90),
    ],
)
def test_segmentation_dice_against_the_phantom_truth_in_every_frame(tmp_path, options, minimum):
    # measured on these cases (8 frames, seed 5; min Dice): 0.973 (25 dB), 0.931 (tags), 0.922 (irregular,
    # tags), 0.974 (15 dB), 0.913 (15 dB, tags, irregular); realistic surroundings (RV, fat, shading) 0.969;
    # an 18 mm (hypertrophic) wall at 15 dB 0.982 and in realistic surroundings 0.988 (0.006 and a
    # located RV before the thick-wall reading of surround_contrast and the 25 mm thickness range)
    make_phantom(tmp_path / "s", frames=8, seed=5, **options)
    mag = np.stack([iio.imread(p) for p in sorted((tmp_path / "s" / "magnitude").glob("*.png"))]).astype(float)
    truth = np.load(tmp_path / "s" / "truth" / "myocardium_mask.npy")
    result = segment(mag)
    scores = [dice(result.myocardium[t], truth[t]) for t in range(len(truth))]
    assert min(scores) >= minimum, scores
    assert result.endo.shape == result.epi.shape == (8, 180, 2)
    # Read as a cavity inside a thick wall on the thick walls only.
    assert result.thick_wall == ("endo_radius_mm" in options)


def test_a_constant_frame_is_a_clear_error_naming_the_frame():
    frames = np.random.default_rng(0).random((3, 64, 64))
    frames[2] = 0.5
    ring = np.zeros((64, 64))
    ring[disk((32, 32), 22)] = 0.5
    ring[disk((32, 32), 14)] = 1.0
    frames[:2] = ring
    with pytest.raises(ValueError, match="frame 2"):
        segment(frames)


def test_an_image_without_a_wall_ring_is_rejected():
    image = np.full((1, 64, 64), 0.1)
    image[0][disk((32, 32), 14)] = 1.0  # a bright pool with nothing around it but background
    image[0][disk((10, 10), 4)] = 0.5
    with pytest.raises(ValueError, match="frame 0"):
        segment(image)


def leaking_sequence():
    """Six frames of a contracting pool (radius 14 px down to 11) in a wall ring; in frame 3 the
    pool opens through the wall into a bright neighbour (a chamber), by a bridge wider than the
    opening cuts. Returns the frames (6, 96, 96) and the true pool radii (6,)."""
    yy, xx = np.mgrid[:96, :96]
    r = np.hypot(yy - 48, xx - 40)
    radii = np.array([14.0, 13.0, 12.0, 11.0, 12.0, 13.0])
    frames = np.full((6, 96, 96), 0.1)
    for t, radius in enumerate(radii):
        frames[t][r < radius + 8] = 0.4
        frames[t][r < radius] = 1.0
    frames[3][np.hypot(yy - 48, xx - 76) < 12] = 1.0
    frames[3][(np.abs(yy - 48) < 5) & (xx > 40) & (xx < 76)] = 1.0
    return frames, radii


def test_a_pool_leaking_into_a_neighbour_in_one_frame_is_bounded_by_the_cycle():
    from elastomap.stages.segment import SegmentSettings

    frames, radii = leaking_sequence()
    result = segment(frames, lv_center=(48, 40))
    # Bounded by the roundest pool (frame 0, radius 14 px) dilated by leak_margin_mm (3 px):
    # the neighbour at 36 px (its edge at 24 px) stays outside.
    reach = np.hypot(*(result.endo[3] - [40, 48]).T)
    assert reach.max() <= radii.max() + 3 + 1, reach.max()
    assert result.filled == {}
    # leak_roundness 0 disables the test: the pool takes in the bridge and the neighbour, and
    # no wall is found around it (so the test above can fail). One frame of six without a ring
    # takes its neighbours' contours, interpolated in time, and says so.
    unbounded = segment(frames, SegmentSettings(leak_roundness=0.0), lv_center=(48, 40))
    assert list(unbounded.filled) == [3] and "frame 3" in unbounded.filled[3]
    np.testing.assert_allclose(unbounded.endo[3], 0.5 * (unbounded.endo[2] + unbounded.endo[4]), atol=1e-9)
    # With none allowed to fail, it is the error that names the frame.
    with pytest.raises(ValueError, match="frame 3"):
        segment(frames, SegmentSettings(leak_roundness=0.0, max_failed_fraction=0.0), lv_center=(48, 40))


def test_a_bright_blob_that_vanishes_in_some_frames_is_not_taken_for_a_contracting_ventricle():
    """A round ventricle that contracts by a fifth in area, beside a rounder bright disc that drops
    below the threshold in half the frames (a flow void, an artefact): frames where nothing grew
    once counted as full contraction, and the disc won."""
    from elastomap.stages.segment import SegmentSettings, _prepare, locate_lv

    yy, xx = np.mgrid[:128, :128]
    frames = np.full((8, 128, 128), 0.1)
    for t in range(8):
        radius = 14.0 - 1.5 * np.sin(np.pi * t / 7)  # area down to 80 %
        r = np.hypot(yy - 64, xx - 40)
        frames[t][r < radius + 8] = 0.4
        frames[t][r < radius] = 1.0
        frames[t][np.hypot(yy - 64, xx - 96) < 12] = 1.0 if t % 2 == 0 else 0.12
    prepared = np.stack([_prepare(frame, SegmentSettings(), 1.0) for frame in frames])
    row, col = locate_lv(prepared)
    assert abs(row - 64) <= 3 and abs(col - 40) <= 3, (row, col)
