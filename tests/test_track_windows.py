"""A beat's filling window tracked from its own first frame: the composition against an analytic motion,
and the magnitude trackers' use of it."""
import numpy as np
import pytest
from scipy import ndimage

from elastomap.stages import trackers
from elastomap.stages.track import Tracking, TrackSettings
from elastomap.stages.track_windows import compose_window, tracking_velocity

H = W = 48
SPACING = (0.8, 1.2)  # (row, col) mm: unequal, so a swapped axis shows


def ring(shape=(H, W)):
    rows, cols = np.mgrid[:shape[0], :shape[1]]
    radius = np.hypot((rows - 24) * SPACING[0], (cols - 24) * SPACING[1])
    return (radius > 10) & (radius < 20)


def window_motion(x_mm, y_mm, j):
    """A smooth motion (2, ...) mm of frame ``first + j`` from the window's first frame, at positions (mm)."""
    return np.stack([0.02 * j * np.sin(x_mm / 9.0), -0.015 * j * np.cos(y_mm / 7.0)])


def test_a_window_tracked_from_its_first_frame_is_carried_back_to_the_reference_points():
    T, first = 6, 3
    rows, cols = np.mgrid[:H, :W].astype(float)
    x, y = cols * SPACING[1], rows * SPACING[0]
    # Frame 0's points reach frame ``first`` by a shift and a shear (mm), the window moves them on.
    to_first = np.stack([1.3 + 0.02 * (y - 20), -0.7 + 0.01 * (x - 20)])
    U = np.zeros((T, 2, H, W))
    for k in range(T):
        U[k] = to_first * min(k, first) / first
    wall = ring()
    window = np.stack([window_motion(x, y, j) for j in range(T - first)])
    window[:, :, ~wall] = 0  # a tracker leaves nothing outside its reference wall
    composed = compose_window(U + 5.0 * (np.arange(T) > first)[:, None, None, None], window, first, SPACING, wall)
    inside = ndimage.binary_erosion(wall, iterations=3)  # points whose carried place stays inside the wall
    for j in range(1, T - first):
        expected = to_first + window_motion(x + to_first[0], y + to_first[1], j)
        assert np.abs(composed[first + j] - expected)[:, inside].max() < 5e-4  # bilinear sampling of a smooth field
    np.testing.assert_array_equal(composed[:first + 1], U[:first + 1])


def test_a_window_that_does_not_fit_the_sequence_is_refused():
    with pytest.raises(ValueError, match="does not fit"):
        compose_window(np.zeros((4, 2, H, W)), np.zeros((3, 2, H, W)), 2, SPACING, ring())


def test_the_velocity_of_a_beat_is_closed_over_the_cycle():
    t = np.arange(8) * 0.1
    displacement = np.sin(2 * np.pi * t / 0.8)[:, None, None, None] * np.ones((8, 2, 3, 3))
    velocity = tracking_velocity(displacement, 0.1, periodic=True)
    exact = 2 * np.pi / 0.8 * np.cos(2 * np.pi * t / 0.8) * np.sin(2 * np.pi * 0.1 / 0.8) / (2 * np.pi * 0.1 / 0.8)
    np.testing.assert_allclose(velocity[:, 0, 1, 1], exact, atol=1e-12)


def test_the_register_tracker_tracks_the_filling_window_again_from_its_first_frame_and_flow_does_not(monkeypatch):
    T, first, last = 7, 4, 6
    calls = []

    def fake_register(magnitude, masks, dt, spacing_mm, periodic=False, progress=None):
        calls.append(len(magnitude))
        # The whole sequence: 1 mm per frame along x; the window: 0.1 mm per frame from its start.
        step = 1.0 if len(magnitude) == T else 0.1
        displacement = np.zeros((len(magnitude), 2, H, W), np.float32)
        displacement[:, 0] = step * np.arange(len(magnitude))[:, None, None]
        return Tracking(displacement, np.zeros_like(displacement))

    import elastomap.stages.track_register as register

    monkeypatch.setattr(register, "track_register", fake_register)
    monkeypatch.setattr(trackers, "track_flow", fake_register)
    masks = np.repeat(ring()[None], T, axis=0)
    args = (np.zeros((T, H, W)), None, None, np.arange(T) * 0.04, SPACING, masks, TrackSettings(tracker="register"))
    tracked = trackers.track_sequence(*args, periodic=True, filling=(first, last))
    assert calls == [T, last - first + 1]
    wall = ring()
    assert np.allclose(tracked.displacement[:first + 1, 0][:, wall].mean(axis=1), np.arange(first + 1))
    assert np.allclose(tracked.displacement[first:, 0][:, wall].mean(axis=1), first + 0.1 * np.arange(last - first + 1))
    calls.clear()
    trackers.track_sequence(*args, periodic=False, filling=None)
    assert calls == [T]
    calls.clear()
    trackers.track_sequence(*args[:-1], TrackSettings(tracker="flow"), periodic=True, filling=(first, last))
    assert calls == [T]  # flow: its filling window is not tracked again (``trackers.FILLING_RETRACKED``)
