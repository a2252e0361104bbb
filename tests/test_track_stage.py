"""The velocity tracker: exact on known flows, within the targets on the committed phantom."""
from pathlib import Path

import numpy as np
import pytest
from skimage.draw import disk

from elastomap.pipeline.load import load_study
from elastomap.stages.masked_fields import local_linear_fit
from elastomap.stages.segment import segment
from elastomap.stages.track import TrackSettings, smoothing_scale, track_velocity, velocity_noise_scale

SAMPLE = Path(__file__).resolve().parents[1] / "sample_data" / "phantom_default"


def ring(T=6, size=64):
    m = np.zeros((size, size), bool)
    m[disk((32, 32), 22)] = True
    m[disk((32, 32), 12)] = False
    return np.repeat(m[None], T, axis=0)


def test_zero_velocity_gives_zero_displacement():
    masks = ring()
    out = track_velocity(np.zeros((6, 2, 64, 64)), masks, 0.05)
    assert np.all(out.displacement == 0) and np.all(out.velocity == 0)


def test_a_uniform_velocity_is_integrated_exactly():
    masks = ring()
    v = np.zeros((6, 2, 64, 64))
    v[:, 0], v[:, 1] = 3.0, -2.0  # mm/s
    out = track_velocity(v, masks, 0.05, spacing_mm=(1.0, 1.0))
    t = 0.05 * np.arange(6)
    wall = masks[0]
    np.testing.assert_allclose(out.displacement[:, 0][:, wall], np.repeat(3.0 * t[:, None], wall.sum(), 1), rtol=1e-6)
    np.testing.assert_allclose(out.displacement[:, 1][:, wall], np.repeat(-2.0 * t[:, None], wall.sum(), 1), rtol=1e-6)
    assert np.all(out.displacement[:, :, ~wall] == 0)


def test_dark_pixels_weigh_as_little_as_their_phase_knows():
    # A tagged wall: the magnitude dips to 5 % on the tag lines, and a phase-contrast velocity's noise is
    # VENC s / (pi |M|) there (the phase of M exp(i phi) plus noise of std s). Truth: a uniform velocity.
    masks = ring()
    cols = np.arange(64)
    magnitude = np.broadcast_to(0.05 + 0.95 * np.cos(np.pi * cols / 6.0) ** 2, (6, 64, 64))
    rng = np.random.default_rng(0)
    v = 3.0 + 2.0 * rng.standard_normal((6, 2, 64, 64)) / magnitude[:, None]
    errors = []
    for given in (None, magnitude):
        out = track_velocity(v, masks, 0.05, magnitude=given)
        errors.append(np.abs(out.displacement[-1, :, masks[0]] - 3.0 * 0.25).mean())
    assert errors[1] < 0.5 * errors[0], errors  # measured 0.18 against 0.53 mm
    with pytest.raises(ValueError, match="magnitude"):
        track_velocity(v, masks, 0.05, magnitude=magnitude[:5])


def test_the_phase_contrast_noise_is_read_off_a_moving_frame():
    # A linear motion with noise of variance c / |M|^2 (c = 4 (mm/s)^2): the pseudo-residuals cancel the motion.
    wall = ring(T=1)[0]
    rows, cols = np.mgrid[:64, :64].astype(float)
    magnitude = 0.3 + 0.7 * np.random.default_rng(2).uniform(size=(64, 64))
    motion = np.stack([5.0 + 0.4 * rows, -3.0 + 0.2 * cols])
    noisy = motion + 2.0 * np.random.default_rng(3).standard_normal((2, 64, 64)) / magnitude
    c = velocity_noise_scale(noisy, wall * magnitude**2)
    assert 3.4 < c < 4.6, c


def test_each_frame_is_smoothed_at_the_scale_where_its_true_error_is_least():
    # The risk against the truth: on a smooth field under heavy noise the chosen scale is the largest that
    # helps, on a field varying over a few pixels under light noise a small one; either way the chosen
    # scale's true error is within 15 % of the best candidate's.
    wall = ring(T=1)[0]
    rows, cols = np.mgrid[:64, :64].astype(float)
    candidates = [0.5, 0.75, 1.0, 1.5, 2.0, 3.0, 4.0]
    rng = np.random.default_rng(4)
    cases = {"smooth, noisy": (np.stack([0.05 * rows, 0.03 * cols]), 3.0),
             "fine, clean": (np.stack([np.sin(rows / 1.5), np.cos(cols / 1.5)]), 0.05)}
    chosen = {}
    for name, (truth, noise) in cases.items():
        noisy = truth + noise * rng.standard_normal(truth.shape)
        sigma, smoothed = smoothing_scale(noisy, wall.astype(float), candidates)
        errors = {s: np.mean((smooth_at(noisy, wall, s) - truth)[:, wall] ** 2) for s in candidates}
        assert errors[sigma] <= 1.15 * min(errors.values()), (name, sigma, errors)
        np.testing.assert_allclose(smoothed, smooth_at(noisy, wall, sigma), atol=1e-12)
        chosen[name] = sigma
    assert chosen["smooth, noisy"] >= 3.0 and chosen["fine, clean"] <= 1.0, chosen


def smooth_at(field, wall, sigma):
    return local_linear_fit(field, wall.astype(float), sigma)[0]


def test_masks_of_the_wrong_shape_are_rejected():
    with pytest.raises(ValueError, match="masks"):
        track_velocity(np.zeros((6, 2, 64, 64)), ring(T=5), 0.05)


def test_unknown_tracker_is_rejected():
    with pytest.raises(ValueError, match="tracker"):
        TrackSettings(tracker="magic")


@pytest.mark.skipif(not SAMPLE.exists(), reason="sample_data/phantom_default is not in this checkout")
def test_velocity_tracking_on_the_default_phantom_meets_the_endpoint_error_targets():
    study = load_study(SAMPLE)
    v, mag, dt = study.velocity, study.magnitude, float(study.times[1])
    truth_u = np.load(SAMPLE / "truth" / "displacement.npy").astype(float)
    truth_wall = np.load(SAMPLE / "truth" / "myocardium_mask.npy")[0]
    masks = segment(mag).myocardium
    out = track_velocity(v, masks, dt)
    both = truth_wall & masks[0]
    d = out.displacement - truth_u
    epe = np.hypot(d[:, 0], d[:, 1])[:, both]
    # Targets: mean <= 0.25 mm, 95th percentile <= 0.6 mm; measured 0.011 and 0.032 mm.
    assert epe.mean() <= 0.25 and np.percentile(epe, 95) <= 0.6
    assert epe.mean() < 0.05


def test_flow_tracker_recovers_a_known_translation_of_a_textured_image():
    from scipy import ndimage

    from elastomap.stages.track import track_flow

    rng = np.random.default_rng(0)
    base = ndimage.gaussian_filter(rng.random((96, 96)), 2.0)
    frames = np.stack([ndimage.shift(base, (0.0, 0.0)), ndimage.shift(base, (-1.5, 2.0), mode="reflect")])
    masks = np.zeros((2, 96, 96), bool)
    masks[:, 30:66, 30:66] = True
    out = track_flow(frames, masks, 0.05)
    inner = masks[0]
    # measured: within 0.05 px of (dx, dy) = (2.0, -1.5) in the interior
    assert abs(np.median(out.displacement[1, 0][inner]) - 2.0) < 0.1
    assert abs(np.median(out.displacement[1, 1][inner]) + 1.5) < 0.1
    assert np.all(out.displacement[:, :, ~inner] == 0)


@pytest.mark.skipif(not SAMPLE.exists(), reason="sample_data/phantom_default is not in this checkout")
def test_pipeline_runs_the_flow_tracker_on_magnitude_alone(tmp_path):
    from elastomap.pipeline.run import run_pipeline

    status = run_pipeline(SAMPLE, tmp_path / "out", until="track", tracker="flow", log=None)
    assert status["track"] == "ran"


@pytest.mark.skipif(not SAMPLE.exists(), reason="sample_data/phantom_default is not in this checkout")
def test_fused_registration_is_no_worse_than_the_velocity_tracker_on_the_phantom():
    pytest.importorskip("kornia")
    from elastomap.stages.track_fused import track_fused

    study = load_study(SAMPLE)
    v, mag, dt = study.velocity, study.magnitude, float(study.times[1])
    truth_u = np.load(SAMPLE / "truth" / "displacement.npy").astype(float)
    masks = segment(mag).myocardium
    both = np.load(SAMPLE / "truth" / "myocardium_mask.npy")[0] & masks[0]

    def mean_epe(displacement):
        d = displacement - truth_u
        return np.hypot(d[:, 0], d[:, 1])[:, both].mean()

    fused = mean_epe(track_fused(mag, v, masks, dt, iterations=10).displacement)
    plain = mean_epe(track_velocity(v, masks, dt).displacement)
    assert fused <= 1.1 * plain  # measured 0.011 against 0.011 mm
