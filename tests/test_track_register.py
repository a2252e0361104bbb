"""The register tracker: a known incompressible deformation of a textured image, the contour term
alone, the committed phantom against the flow tracker, and a clear message without torch."""
import sys
from pathlib import Path

import numpy as np
import pytest
from scipy import ndimage

from elastomap.stages.track import TrackSettings, track_flow
from elastomap.stages.trackers import track_sequence

SAMPLE = Path(__file__).resolve().parents[1] / "sample_data" / "phantom_default"
SIZE, CENTRE = 64, 31.5


def ring_mask(shift=(0.0, 0.0), inner=11.0, outer=19.0, size=SIZE):
    yy, xx = np.mgrid[:size, :size]
    r = np.hypot(xx - CENTRE - shift[0], yy - CENTRE - shift[1])
    return (r >= inner) & (r < outer)


def swirl(amplitude_px: float, size=SIZE, width=9.0):
    """(2, H, W) px, [dx, dy]: the curl of a Gaussian stream function about the centre, divergence-free."""
    yy, xx = np.mgrid[:size, :size].astype(float)
    psi = amplitude_px * width * np.exp(-((xx - CENTRE) ** 2 + (yy - CENTRE) ** 2) / (2 * (2 * width) ** 2))
    dpsi_dy, dpsi_dx = np.gradient(psi)
    return np.stack([dpsi_dy, -dpsi_dx])


def warped_forward(image, u):
    """The image a Lagrangian displacement u (2, H, W) px of the reference points makes: frame(x + u(x))
    = image(x), i.e. frame(y) = image(y - u(X)) with X = y - u(X) found by fixed-point iteration."""
    yy, xx = np.mgrid[:image.shape[0], :image.shape[1]].astype(float)
    back_x, back_y = xx.copy(), yy.copy()
    for _ in range(20):
        ux = ndimage.map_coordinates(u[0], [back_y, back_x], order=1, mode="nearest")
        uy = ndimage.map_coordinates(u[1], [back_y, back_x], order=1, mode="nearest")
        back_x, back_y = xx - ux, yy - uy
    return ndimage.map_coordinates(image, [back_y, back_x], order=3, mode="nearest")


def test_a_known_smooth_incompressible_deformation_of_a_textured_image_is_recovered():
    pytest.importorskip("kornia")
    from elastomap.stages.track_register import track_register

    rng = np.random.default_rng(3)
    texture = ndimage.gaussian_filter(rng.standard_normal((SIZE, SIZE)), 2.0)
    texture = 0.5 + 0.5 * texture / np.abs(texture).max()
    T, peak = 5, 3.0
    fields = [swirl(peak * t / (T - 1)) for t in range(T)]
    frames = np.stack([warped_forward(texture, u) for u in fields])
    wall = ring_mask()
    masks = np.stack([warped_forward(wall.astype(float), u) > 0.5 for u in fields])
    out = track_register(frames, masks, 0.04, (1.0, 1.0), tagged=False)
    truth = np.stack(fields)
    inside = ndimage.binary_erosion(wall, iterations=2)
    error = np.hypot(*(out.displacement - truth).transpose(1, 0, 2, 3))[:, inside]
    moved = np.hypot(*truth.transpose(1, 0, 2, 3))[:, inside]
    assert moved[-1].mean() > 0.8  # the swirl moves the wall by about a pixel on average
    assert error.mean() < 0.1 * moved.mean()  # measured 0.02 px against 0.59 px of motion
    assert np.all(out.displacement[:, :, ~wall] == 0)


def test_the_contour_term_alone_moves_a_ring_to_a_displaced_ring():
    pytest.importorskip("kornia")
    from elastomap.stages.track_register import track_register

    shift = np.array([1.6, -1.2])  # px, [dx, dy]
    masks = np.stack([ring_mask(s * shift) for s in (0.0, 0.5, 1.0)])
    flat = np.full((3, SIZE, SIZE), 0.5)  # no image information at all: the contours must carry it
    out = track_register(flat, masks, 0.04, (1.0, 1.0), tagged=False)
    wall = masks[0]
    for t, s in enumerate((0.0, 0.5, 1.0)):
        mean = out.displacement[t][:, wall].mean(axis=1)
        np.testing.assert_allclose(mean, s * shift, atol=0.15)  # measured within 0.03 px


@pytest.mark.skipif(not SAMPLE.exists(), reason="sample_data/phantom_default is not in this checkout")
def test_registration_beats_optical_flow_on_the_untagged_filling_phantom():
    pytest.importorskip("kornia")
    from elastomap.pipeline.load import load_study
    from elastomap.stages.track_register import track_register

    study = load_study(SAMPLE)
    mag, dt, spacing = study.magnitude, float(study.times[1]), study.spacing_mm
    truth_u = np.load(SAMPLE / "truth" / "displacement.npy").astype(float)
    masks = np.load(SAMPLE / "truth" / "myocardium_mask.npy")

    def mean_epe(displacement):
        d = displacement - truth_u
        return np.hypot(d[:, 0], d[:, 1])[:, masks[0]].mean()

    registered = mean_epe(track_register(mag, masks, dt, spacing).displacement)
    flow = mean_epe(track_flow(mag, masks, dt, spacing).displacement)
    assert registered < 0.12 and registered < 0.6 * flow  # measured 0.103 against 0.251 mm (0.107 with a 4 mm margin)


def test_without_torch_the_register_tracker_says_what_to_install(monkeypatch):
    monkeypatch.setitem(sys.modules, "torch", None)
    monkeypatch.setitem(sys.modules, "kornia", None)
    monkeypatch.setitem(sys.modules, "kornia.filters", None)
    masks = np.repeat(ring_mask()[None], 3, axis=0)
    with pytest.raises(ImportError, match=r"\[torch\]"):
        track_sequence(np.ones((3, SIZE, SIZE)), None, None, np.arange(3) * 0.04, (1.0, 1.0), masks,
                       TrackSettings(tracker="register"))


def test_a_mask_sequence_of_the_wrong_shape_is_refused():
    pytest.importorskip("kornia")
    from elastomap.stages.track_register import track_register

    with pytest.raises(ValueError, match="masks"):
        track_register(np.ones((3, SIZE, SIZE)), np.repeat(ring_mask()[None], 2, axis=0), 0.04)


def test_an_empty_reference_wall_is_refused():
    pytest.importorskip("kornia")
    from elastomap.stages.track_register import track_register

    masks = np.zeros((3, SIZE, SIZE), bool)
    with pytest.raises(ValueError, match="empty"):
        track_register(np.ones((3, SIZE, SIZE)), masks, 0.04)
