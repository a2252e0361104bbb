"""Every shared real patient (Sunnybrook SC-HF-I-1, -2, -4 in ../shared/data): the LV is located on
every contoured slice when the slices are segmented as one stack (``segment_stack``).

Skipped for a patient whose folder is absent. Dice and contour distances per patient, and the
leave-one-patient-out choice of settings, are printed by ``scripts/eval_real.py``.
"""
from pathlib import Path

import numpy as np
import pydicom
import pytest
from skimage.draw import polygon2mask

from elastomap.stages.segment import segment_stack

SHARED = Path(__file__).resolve().parents[2] / "shared" / "data"
PATIENTS = ("sunnybrook_SC-HF-I-1",
            # Its most apical contoured slice (98.4 mm): the pool found overlaps the expert's by 0.49, the
            # wall around that small cavity taken as far too thick (issue 18 is open on it).
            pytest.param("sunnybrook_SC-HF-I-2", marks=pytest.mark.xfail(
                strict=True, reason="its apical slice: the pool found overlaps the expert's by less than half")),
            "sunnybrook_SC-HF-I-4")


def contour(folder: Path, number: int, kind: str):
    path = folder / "contours" / f"{kind}-contours" / f"IM-0001-{number:04d}-{kind}contour-manual.txt"
    return np.loadtxt(path) if path.exists() else None


def contoured_slices(folder: Path) -> list:
    """[(frames (T, H, W), spacing mm, ED frame index, expert ED endocardium (K, 2) px)] base to apex."""
    groups = {}
    for path in (folder / "dicom").glob("*.dcm"):
        ds = pydicom.dcmread(path)
        groups.setdefault(round(float(ds.SliceLocation), 3), []).append((float(ds.TriggerTime), int(path.stem), ds))
    out = []
    for location in sorted(groups):
        items = sorted(groups[location], key=lambda item: item[0])
        numbers = [item[1] for item in items]
        ed = next((n for n in numbers if contour(folder, n, "o") is not None), None)
        if ed is None:
            continue
        frames = np.stack([item[2].pixel_array.astype(float) for item in items])
        out.append((frames / np.percentile(frames, 99.5), float(items[0][2].PixelSpacing[0]), numbers.index(ed),
                    contour(folder, ed, "i")))
    return out


@pytest.mark.slow
@pytest.mark.parametrize("patient", PATIENTS)
def test_the_left_ventricle_is_found_on_every_contoured_slice_of_the_stack(patient):
    folder = SHARED / patient
    if not (folder / "dicom").is_dir():
        pytest.skip(f"real patient data not found at {folder}")
    slices = contoured_slices(folder)
    segmentations = segment_stack([s[0] for s in slices], spacing_mm=slices[0][1])
    overlaps = []
    for (frames, _, k_ed, endo), seg in zip(slices, segmentations):
        assert not isinstance(seg, ValueError), seg
        shape = frames.shape[1:]
        ours, theirs = polygon2mask(shape, seg.endo[k_ed][:, ::-1]), polygon2mask(shape, endo[:, ::-1])
        overlaps.append(2 * (ours & theirs).sum() / (ours.sum() + theirs.sum()))
    # Found: the pool overlaps the expert's by half or more (eval_real.LV_FOUND_DICE); before the
    # stack was located jointly, SC-HF-I-2's third slice took a structure below the heart (Dice 0).
    assert min(overlaps) >= 0.5, np.round(overlaps, 2)
