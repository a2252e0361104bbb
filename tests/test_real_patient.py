"""The real patient (Sunnybrook SC-HF-I-1, ../shared/data): the LV is found and tracked.

Skipped when the data folder is absent. Scores on every contoured slice are printed by
``scripts/eval_real.py``; these tests pin the mid-ventricular slice the pipeline reads by default,
and the issue's segmentation targets over every contoured slice.
"""
from pathlib import Path

import numpy as np
import pytest
from scipy import ndimage
from skimage.draw import polygon2mask

from elastomap.pipeline.load import load_study
from elastomap.stages.segment import segment
from elastomap.stages.track import track_flow

DATA = Path(__file__).resolve().parents[2] / "shared" / "data" / "sunnybrook_SC-HF-I-1"
pytestmark = pytest.mark.skipif(not (DATA / "dicom").is_dir(), reason=f"real patient data not found at {DATA}")
ED, ES = 119, 108  # the expert's end-diastolic and end-systolic images of the middle slice (101-120)


def expert(number, kind, shape):
    points = np.loadtxt(DATA / "contours" / f"{kind}-contours" / f"IM-0001-{number:04d}-{kind}contour-manual.txt")
    return points, polygon2mask(shape, points[:, ::-1])


@pytest.fixture(scope="module")
def mid_slice():
    sequence = load_study(DATA / "dicom")
    return sequence, segment(sequence.magnitude, spacing_mm=sequence.spacing_mm[0])


def dice(a, b):
    return 2 * (a & b).sum() / (a.sum() + b.sum())


def test_the_left_ventricle_is_found_without_a_click_inside_the_expert_endocardium(mid_slice):
    sequence, seg = mid_slice
    k_ed = ED - 101
    _, endo = expert(ED, "i", sequence.magnitude.shape[1:])
    cx, cy = seg.centers[k_ed]
    assert endo[int(round(cy)), int(round(cx))]
    pool = polygon2mask(endo.shape, seg.endo[k_ed][:, ::-1])
    assert dice(pool, endo) >= 0.85  # measured 0.90 on this slice (the target is a median >= 0.90)


def test_the_tracked_end_diastolic_endocardium_matches_the_expert_end_systolic_one(mid_slice):
    sequence, _ = mid_slice
    shape = sequence.magnitude.shape[1:]
    points, endo_ed = expert(ED, "i", shape)
    _, endo_es = expert(ES, "i", shape)
    k_ed, k_es = ED - 101, ES - 101
    order = [k_ed] + [k for k in range(len(sequence.magnitude)) if k != k_ed]
    band = ndimage.binary_dilation(endo_ed, iterations=3) & ~ndimage.binary_erosion(endo_ed, iterations=3)
    spacing = sequence.spacing_mm
    moved = track_flow(sequence.magnitude[order], np.repeat(band[None], len(order), axis=0), 1.0, spacing)
    t = order.index(k_es)
    u = [ndimage.map_coordinates(moved.displacement[t, c] / spacing[1 - c], [points[:, 1], points[:, 0]], order=1)
         for c in (0, 1)]
    carried = polygon2mask(shape, np.column_stack([points[:, 1] + u[1], points[:, 0] + u[0]]))
    tracked, static = dice(carried, endo_es), dice(endo_ed, endo_es)
    assert tracked >= 0.85  # the target; measured 0.94
    # The ED contour left where it is already scores 0.87 here, so the target alone proves
    # little: the tracked contour must also be clearly closer than the untracked one.
    assert tracked >= static + 0.04


def contoured_slices():
    """[(image numbers in phase order, frames (T, H, W), spacing mm)] of the slices with expert contours."""
    import pydicom

    groups = {}
    for path in (DATA / "dicom").glob("*.dcm"):
        ds = pydicom.dcmread(path)
        groups.setdefault(round(float(ds.SliceLocation), 3), []).append((float(ds.TriggerTime), int(path.stem), ds))
    out = []
    for items in groups.values():
        items.sort(key=lambda item: item[0])
        numbers = [item[1] for item in items]
        if any((DATA / "contours" / "o-contours" / f"IM-0001-{n:04d}-ocontour-manual.txt").exists() for n in numbers):
            frames = np.stack([item[2].pixel_array.astype(float) for item in items])
            out.append((numbers, frames, float(items[0][2].PixelSpacing[0])))
    return out


def _medians_over_every_contoured_slice():
    myocardium, endo_ed, endo_es = [], [], []
    for numbers, frames, spacing in contoured_slices():
        shape = frames.shape[1:]
        ed = next(n for n in numbers if (DATA / "contours" / "o-contours" / f"IM-0001-{n:04d}-ocontour-manual.txt").exists())
        es = next(n for n in numbers if n != ed
                  and (DATA / "contours" / "i-contours" / f"IM-0001-{n:04d}-icontour-manual.txt").exists())
        seg = segment(frames, spacing_mm=spacing)
        pool = lambda n: polygon2mask(shape, seg.endo[numbers.index(n)][:, ::-1])  # noqa: E731
        (_, inner), (_, outer), (_, inner_es) = expert(ed, "i", shape), expert(ed, "o", shape), expert(es, "i", shape)
        myocardium.append(dice(seg.myocardium[numbers.index(ed)], outer & ~inner))
        endo_ed.append(dice(pool(ed), inner))
        endo_es.append(dice(pool(es), inner_es))
    assert len(myocardium) == 9
    return np.median(myocardium), np.median(endo_ed), np.median(endo_es)


@pytest.fixture(scope="module")
def medians():
    return _medians_over_every_contoured_slice()


@pytest.mark.slow
def test_segmentation_holds_its_figures_on_the_patient_it_was_first_built_on(medians):
    myocardium, endo_ed, endo_es = medians
    # Issue 18: no patient worse than the rules before on this patient (myocardium 0.810) by more than
    # 0.02; the endocardium targets. Measured 0.794, 0.941 and 0.916 (scripts/eval_real.py).
    assert myocardium >= 0.810 - 0.02
    assert endo_ed >= 0.90 and endo_es >= 0.85, (endo_ed, endo_es)


@pytest.mark.slow
@pytest.mark.xfail(strict=True, reason="issue 18 open: median myocardium Dice 0.794 with the defaults chosen "
                                       "leave-one-patient-out, the target is 0.80")
def test_segmentation_meets_the_myocardium_target_over_every_contoured_slice(medians):
    assert medians[0] >= 0.80


@pytest.mark.slow
def test_the_left_ventricle_is_located_at_a_coarser_resolution_too():
    # Resampled to 1.8 mm pixels the thin inferior wall is bridged in several frames of a
    # mid slice, and its pool leaks; judged by its median roundness over the cycle (the rule
    # before) a fatty structure below it won there. At the base the pool is open to the
    # outflow tract and the location fails at this resolution: 8 of the 9 slices.
    from skimage.transform import rescale

    from elastomap.stages.segment import SegmentSettings, _prepare, locate_lv

    found = []
    for numbers, frames, spacing in contoured_slices():
        factor = spacing / 1.8
        coarse = np.stack([rescale(frame, factor, order=3, preserve_range=True, anti_aliasing=False) for frame in frames])
        center = locate_lv(np.stack([_prepare(frame, SegmentSettings(), 1.8) for frame in coarse]), spacing_mm=1.8)
        ed = next(n for n in numbers if (DATA / "contours" / "o-contours" / f"IM-0001-{n:04d}-ocontour-manual.txt").exists())
        points = np.loadtxt(DATA / "contours" / "i-contours" / f"IM-0001-{ed:04d}-icontour-manual.txt")
        found.append(bool(polygon2mask(coarse.shape[1:], ((points + 0.5) * factor - 0.5)[:, ::-1])[center]))
    assert sum(found) >= 8, found
