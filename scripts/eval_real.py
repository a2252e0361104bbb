"""Segmentation and tracking on real patients (Sunnybrook) against the expert contours.

    python scripts/eval_real.py [--data DIR [DIR ...]] [--perturb]

Every patient under ``../shared/data`` (``sunnybrook_*``; or the study folders given), every
contoured slice: myocardium Dice at end-diastole (ED: the phase with an epicardial contour),
endocardium Dice at ED and at end-systole (ES), and the mean distance (mm) of the segmented endo-
and epicardial contours at ED from the expert's, fully automatic (the LV centre is located by
``stages.segment.locate_lv``); per patient and pooled medians, and the slices where the LV was
found (``LV_FOUND_DICE``). Tracking: the ED endocardial contour carried to ES by
the image-motion tracker (``flow``: this study has no phase-contrast maps), Dice and mean contour
distance against the expert ES contour, beside the Dice of the ED contour left in place. Targets (issue 6): median myocardium Dice >= 0.80,
endocardium Dice >= 0.90, tracked-contour Dice >= 0.85.

``--perturb`` also scores the segmentation on altered copies of the study, which stand in for
other scanners and patients one cannot see here: resampled to 1.0 and 1.8 mm pixels (cubic,
the expert contours scaled with them), with Rician noise of 5 % of the 99.5th percentile added,
and with the intensities scaled by 0.3 and offset by 0.2 (medians over the slices).

The study is read directly with pydicom here (slices grouped by SliceLocation, phases ordered
by TriggerTime), so the script does not depend on the pipeline's DICOM loader.
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np
import pydicom
from scipy import ndimage
from skimage.draw import polygon2mask

from elastomap.stages.report import dice  # noqa: E402
from elastomap.stages.segment import segment  # noqa: E402
from elastomap.stages.track import track_flow  # noqa: E402

DATA = Path(__file__).resolve().parents[2] / "shared" / "data"
# The LV counts as found on a slice when the segmented ED pool and the expert's overlap by at least
# half (endocardium Dice): below it the pool is mostly another structure or mostly missed.
LV_FOUND_DICE = 0.5


def read_slices(folder: Path) -> dict:
    """{slice location: (image numbers in phase order, frames (T, H, W), spacing mm)}."""
    groups: dict = {}
    for path in folder.glob("*.dcm"):
        ds = pydicom.dcmread(path)
        groups.setdefault(round(float(ds.SliceLocation), 3), []).append((float(ds.TriggerTime), int(path.stem), ds))
    out = {}
    for location, items in groups.items():
        items.sort(key=lambda item: item[0])
        frames = np.stack([item[2].pixel_array.astype(np.float64) for item in items])
        out[location] = ([item[1] for item in items], frames / np.percentile(frames, 99.5),
                         float(items[0][2].PixelSpacing[0]))
    return out


def contour(data: Path, number: int, kind: str) -> np.ndarray | None:
    path = data / "contours" / f"{kind}-contours" / f"IM-0001-{number:04d}-{kind}contour-manual.txt"
    return np.loadtxt(path) if path.exists() else None



def mean_contour_distance(a: np.ndarray, b: np.ndarray) -> float:
    """Symmetric mean distance (px) between the boundaries of two masks."""
    edge = lambda m: m & ~ndimage.binary_erosion(m)  # noqa: E731
    da = ndimage.distance_transform_edt(~edge(b))[edge(a)]
    db = ndimage.distance_transform_edt(~edge(a))[edge(b)]
    return float(np.concatenate([da, db]).mean())


PERTURBATIONS = {  # label: (zoom factor, Rician noise std, (gain, offset))
    "as acquired": (1.0, 0.0, (1.0, 0.0)),
    "resampled to 1.0 mm": (None, 0.0, (1.0, 0.0)),
    "resampled to 1.8 mm": (None, 0.0, (1.0, 0.0)),
    "Rician noise 5 %": (1.0, 0.05, (1.0, 0.0)),
    "gain 0.3, offset 0.2": (1.0, 0.0, (0.3, 0.2)),
}


def perturbed_scores(data: Path, slices: dict) -> None:
    """Median segmentation Dice over the contoured slices for each of ``PERTURBATIONS``."""
    rng = np.random.default_rng(0)
    print(f"\n{'segmentation of altered copies':<28} {'myo ED':>7} {'endo ED':>8} {'endo ES':>8} {'failed':>7}")
    for label, (zoom, noise, (gain, offset)) in PERTURBATIONS.items():
        rows, failed = [], 0
        for numbers, frames, spacing in (slices[k] for k in sorted(slices)):
            ed = next((n for n in numbers if contour(data, n, "o") is not None), None)
            es = next((n for n in numbers if n != ed and contour(data, n, "i") is not None), None)
            if ed is None or es is None:
                continue
            factor = zoom if zoom is not None else spacing / float(label.split()[-2])
            images = np.stack([ndimage.zoom(f, factor, order=3) for f in frames]) if factor != 1 else frames
            if noise > 0:
                images = np.hypot(images + noise * rng.standard_normal(images.shape), noise * rng.standard_normal(images.shape))
            images = gain * images + offset
            shape = images.shape[1:]
            # Pixel centres scale about -0.5 (the corner of the first pixel stays put).
            masks = lambda n, kind: polygon2mask(shape, ((contour(data, n, kind) + 0.5) * factor - 0.5)[:, ::-1])  # noqa: E731
            try:
                seg = segment(images, spacing_mm=spacing / factor)
            except ValueError:
                rows.append((0.0, 0.0, 0.0))
                failed += 1
                continue
            pool = lambda k: polygon2mask(shape, seg.endo[k][:, ::-1])  # noqa: E731
            k_ed, k_es = numbers.index(ed), numbers.index(es)
            rows.append((dice(seg.myocardium[k_ed], masks(ed, "o") & ~masks(ed, "i")), dice(pool(k_ed), masks(ed, "i")),
                         dice(pool(k_es), masks(es, "i"))))
        median = np.median(np.array(rows), axis=0)
        print(f"{label:<28} {median[0]:7.3f} {median[1]:8.3f} {median[2]:8.3f} {failed:7d}", flush=True)


def evaluate_patient(data: Path) -> np.ndarray:
    """Print one patient's per-slice table and median; rows (location, myo ED, endo ED, endo ES, contour
    distance ED mm, tracked Dice, tracked distance mm, untracked Dice), zeros where segmentation failed."""
    slices = read_slices(data / "dicom")
    rows = []
    print(f"\n{data.name}")
    print(f"{'slice':>8} {'ED':>4} {'ES':>4} {'myo ED':>7} {'endo ED':>8} {'endo ES':>8} {'dist ED':>8} {'tracked':>8} "
          f"{'dist mm':>8} {'untracked':>9}")
    for location, (numbers, frames, spacing) in sorted(slices.items()):
        ed = next((n for n in numbers if contour(data, n, "o") is not None), None)
        es = next((n for n in numbers if n != ed and contour(data, n, "i") is not None), None)
        if ed is None or es is None:
            continue
        shape = frames.shape[1:]
        masks = lambda n, kind: polygon2mask(shape, contour(data, n, kind)[:, ::-1])  # noqa: E731
        endo_ed, epi_ed, endo_es = masks(ed, "i"), masks(ed, "o"), masks(es, "i")
        # Tracking: the expert ED endocardium, moved by the flow from ED to ES.
        k_ed, k_es = numbers.index(ed), numbers.index(es)
        order = [k_ed] + [k for k in range(len(numbers)) if k != k_ed]
        wall = ndimage.binary_dilation(endo_ed, iterations=3) & ~ndimage.binary_erosion(endo_ed, iterations=3)
        moved = track_flow(frames[order], np.repeat(wall[None], len(order), axis=0), 1.0, (spacing, spacing))
        t_es = order.index(k_es)
        points = contour(data, ed, "i")
        u = [ndimage.map_coordinates(moved.displacement[t_es, c] / spacing, [points[:, 1], points[:, 0]], order=1)
             for c in (0, 1)]
        carried = polygon2mask(shape, np.column_stack([points[:, 1] + u[1], points[:, 0] + u[0]]))
        tracked = [dice(carried, endo_es), mean_contour_distance(carried, endo_es) * spacing, dice(endo_ed, endo_es)]
        try:
            seg = segment(frames, spacing_mm=spacing)
        except ValueError as error:
            print(f"{location:8.2f} {ed:4d} {es:4d}  segmentation failed: {error}")
            rows.append((location, 0.0, 0.0, 0.0, np.nan, *tracked))
            continue
        pool = lambda k: polygon2mask(shape, seg.endo[k][:, ::-1])  # noqa: E731
        epi = polygon2mask(shape, seg.epi[k_ed][:, ::-1])
        distance = 0.5 * (mean_contour_distance(pool(k_ed), endo_ed) + mean_contour_distance(epi, epi_ed)) * spacing
        scores = [dice(seg.myocardium[k_ed], epi_ed & ~endo_ed), dice(pool(k_ed), endo_ed), dice(pool(k_es), endo_es), distance]
        rows.append((location, *scores, *tracked))
        print(f"{location:8.2f} {ed:4d} {es:4d} {scores[0]:7.3f} {scores[1]:8.3f} {scores[2]:8.3f} {scores[3]:8.2f} "
              f"{tracked[0]:8.3f} {tracked[1]:8.2f} {tracked[2]:9.3f}")
    table = np.array(rows)
    median = np.nanmedian(table[:, 1:], axis=0)
    print(f"{'median':>18} {median[0]:7.3f} {median[1]:8.3f} {median[2]:8.3f} {median[3]:8.2f} {median[4]:8.3f} "
          f"{median[5]:8.2f} {median[6]:9.3f}")
    return table


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--data", type=Path, nargs="+", help="study folders (dicom/, contours/); default: every "
                        "sunnybrook_* folder under ../shared/data")
    parser.add_argument("--perturb", action="store_true", help="also score altered copies of each study (see the docstring)")
    args = parser.parse_args()
    patients = args.data or sorted(DATA.glob("sunnybrook_*"))
    patients = [p for p in patients if (p / "dicom").is_dir()]
    if not patients:
        print(f"no real data at {DATA}; nothing to evaluate")
        return 0
    tables = {p.name: evaluate_patient(p) for p in patients}
    print(f"\n{'patient':<22} {'slices':>6} {'LV found':>8} {'myo ED':>7} {'endo ED':>8} {'endo ES':>8} {'dist ED mm':>10} "
          f"{'tracked':>8}")
    for name, table in {**tables, "pooled": np.vstack(list(tables.values()))}.items():
        median = np.nanmedian(table[:, 1:], axis=0)
        found = int(np.count_nonzero(table[:, 2] >= LV_FOUND_DICE))
        print(f"{name:<22} {len(table):6d} {found:8d} {median[0]:7.3f} {median[1]:8.3f} {median[2]:8.3f} {median[3]:10.2f} "
              f"{median[4]:8.3f}")
    print("targets (issue 18, per patient, medians): myocardium ED >= 0.80, endocardium ED >= 0.90 and ES >= 0.85, "
          "contour distance <= 2 mm, the LV found on every contoured slice; tracked >= 0.85")
    if args.perturb:
        for patient in patients:
            print(f"\n{patient.name}")
            perturbed_scores(patient, read_slices(patient / "dicom"))
    return 0


if __name__ == "__main__":
    sys.exit(main())
