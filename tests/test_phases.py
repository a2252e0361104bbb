"""Phase detection (``stages.phases``) on synthetic cavity-area curves, and the nominal pressure."""
import numpy as np
import pytest

from elastomap.stages.phases import (
    MIN_AREA_CHANGE,
    RELAXATION_S,
    cavity_areas,
    detect_phases,
    nominal_pressure,
    stack_phases,
    wiggers_pressure,
)

DT = 0.034
TIMES = DT * np.arange(25)


def cine_area(es_frame=9, ed_area=2000.0, es_area=1300.0, frames=25):
    """An ED-triggered cine: a plateau (isovolumic contraction), ejection to ES, relaxation and refilling."""
    k = np.arange(frames, dtype=float)
    down = np.clip((k - 1) / (es_frame - 1), 0, 1)
    area = ed_area - (ed_area - es_area) * 0.5 * (1 - np.cos(np.pi * down))
    up = np.clip((k - es_frame - 1) / 4, 0, 1)
    refill = (ed_area - es_area) * 0.5 * (1 - np.cos(np.pi * up)) * 0.92 + (ed_area - es_area) * 0.08 * (k - es_frame) / (frames - es_frame)
    return np.where(k <= es_frame, area, es_area + np.clip(refill, 0, None))


def test_an_ed_triggered_cine_gives_ed_0_es_at_the_smallest_cavity_and_filling_after_relaxation():
    phases = detect_phases(cine_area(), TIMES)
    assert (phases.ed, phases.es, phases.source) == (0, 9, "cavity area")
    assert phases.systole == (0, 9)
    first = phases.filling[0]
    assert TIMES[first] >= TIMES[9] + RELAXATION_S - 1e-9 > TIMES[first - 1]
    assert phases.filling[1] == 24 and phases.has_systole
    assert "ED 0, ES 9" in phases.describe() and "filling" in phases.describe()


def test_a_filling_only_sequence_keeps_the_whole_sequence_for_stiffness():
    area = np.linspace(1500.0, 1700.0, 20)
    phases = detect_phases(area, DT * np.arange(20))
    assert not phases.has_systole and phases.filling == (0, 19) and phases.source == "filling only"
    declared = detect_phases(cine_area(), TIMES, phase="filling")
    assert not declared.has_systole and declared.filling == (0, 24) and declared.source == "meta.json"


def test_one_frame_of_segmentation_slip_is_not_read_as_end_systole():
    area = cine_area()
    area[16] = 1000.0  # one frame's ring lost part of the cavity
    assert detect_phases(area, TIMES).es == 9


def test_meta_json_frames_override_the_detection_and_are_checked():
    phases = detect_phases(cine_area(), TIMES, ed_frame=0, es_frame=8)
    assert (phases.ed, phases.es, phases.source) == (0, 8, "meta.json")
    with pytest.raises(ValueError, match="es_frame is 30, outside the sequence's frames 0..24"):
        detect_phases(cine_area(), TIMES, es_frame=30)
    with pytest.raises(ValueError, match='"phase" must be one of'):
        detect_phases(cine_area(), TIMES, phase="systole")


def test_a_declared_cycle_without_a_systole_is_an_error_not_a_silent_map():
    flat = np.full(25, 1800.0) + np.random.default_rng(0).normal(0, 5, 25)
    assert not detect_phases(flat, TIMES).has_systole  # undeclared: read as filling only
    with pytest.raises(ValueError, match="no systole found"):
        detect_phases(flat, TIMES, phase="cycle")


def test_a_contraction_just_above_the_threshold_is_a_systole_and_below_it_is_not():
    assert detect_phases(cine_area(es_area=2000.0 * (1 - 2 * MIN_AREA_CHANGE)), TIMES).has_systole
    assert not detect_phases(cine_area(es_area=2000.0 * (1 - 0.5 * MIN_AREA_CHANGE)), TIMES).has_systole


def test_a_late_end_systole_leaves_no_filling_window_and_says_so():
    phases = detect_phases(cine_area(es_frame=22), TIMES)
    assert phases.es >= 21 and phases.filling is None
    assert any("no filling window" in w for w in phases.warnings)


def test_cavity_areas_count_the_hole_inside_the_ring():
    yy, xx = np.mgrid[:40, :40]
    r = np.hypot(yy - 20, xx - 20)
    ring = (r >= 8) & (r < 12)
    masks = np.stack([ring, ring & (xx > 5)])
    areas = cavity_areas(masks, (0.5, 2.0))
    assert areas[0] == pytest.approx(np.count_nonzero(r < 8) * 1.0)
    broken = (r >= 8) & (r < 12) & ~((np.abs(yy - 20) < 2) & (xx > 20))  # the ring opened: no closed cavity
    assert cavity_areas(broken[None], (1.0, 1.0))[0] == 0


def test_the_nominal_pressure_puts_the_wiggers_beat_on_the_detected_phases():
    phases = detect_phases(cine_area(es_frame=11), TIMES)
    p = nominal_pressure(TIMES, phases)
    assert p[0] == pytest.approx(1.3) and p[11] == pytest.approx(13.0)
    assert p.max() == pytest.approx(16.0, abs=0.2) and 0 < p.argmax() < 11
    assert p[12:].min() >= 0.5 - 1e-9
    filling = nominal_pressure(DT * np.arange(20), detect_phases(np.linspace(1500, 1700, 20), DT * np.arange(20)))
    assert filling[0] == pytest.approx(0.5) and filling[-1] == pytest.approx(1.3) and np.all(np.diff(filling) >= 0)
    p, dp = wiggers_pressure(np.linspace(0, 0.85, 500))
    assert p.min() >= 0.5 - 1e-9 and np.isclose(np.trapezoid(dp, np.linspace(0, 0.85, 500)), p[-1] - p[0], atol=0.05)


def test_a_stack_takes_ed_and_es_from_its_summed_cavity_area_where_an_apical_slice_alone_misreads_them():
    """A small apical cavity (250 mm^2, 4 mm^2 a pixel) whose area curve slips by a few pixels over two frames
    finds its own ES at frame 4; the stack's summed area, which the large slices dominate, keeps the beat's."""
    rng = np.random.default_rng(0)
    apical = cine_area(es_frame=9, ed_area=250.0, es_area=190.0) + rng.normal(0.0, 2.0, 25)
    apical[3:6] -= 80.0  # three frames' ring took in part of the wall
    assert detect_phases(apical, TIMES).es == 4
    slices = [cine_area(es_frame=9, ed_area=a, es_area=0.65 * a) for a in (2600.0, 2200.0, 1500.0)] + [apical]
    phases = stack_phases(slices, TIMES)
    assert (phases.ed, phases.es) == (0, 9) and phases.has_systole
    np.testing.assert_allclose(phases.cavity_area_mm2, np.sum(slices, axis=0))
    # A slice of another frame count is left out, not broadcast; the user's ES is kept.
    assert stack_phases([*slices, np.ones(20)], TIMES).es == 9
    given = stack_phases(slices, TIMES, es_frame=8)
    assert (given.ed, given.es) == (0, 8)
    with pytest.raises(ValueError, match="no slice's cavity area has the stack's 25 frames"):
        stack_phases([np.ones(20)], TIMES)
