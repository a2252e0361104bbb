"""Segmentation and tracking on real patients (Sunnybrook) against the expert contours.

    python scripts/eval_real.py [--data DIR [DIR ...]] [--perturb] [--lopo [--workers N]]

Every patient under ``../shared/data`` (``sunnybrook_*``; or the study folders given), every
contoured slice: myocardium Dice at end-diastole (ED: the phase with an epicardial contour),
endocardium Dice at ED and at end-systole (ES), and the mean distance (mm) of the segmented endo-
and epicardial contours at ED from the expert's, fully automatic (the contoured slices are
segmented as one stack, the LV located jointly by ``stages.segment.segment_stack``); per patient
and pooled medians, the slices where the LV was found (``LV_FOUND_DICE``), and the segmentation
time per slice. Tracking: the ED endocardial contour carried to ES by the magnitude-only trackers
(these studies have no phase-contrast maps), Dice and mean contour distance against the expert ES
contour, beside the Dice of the ED contour left in place: ``flow`` on a band about the expert ED
endocardium, then ``flow`` and ``register`` (with the [torch] extra) as the product runs them, on every
frame's segmented wall (``flow seg``, ``register``), the beat from the expert's ED frame on. Targets (issue 18, per patient):
median myocardium Dice >= 0.80, endocardium Dice >= 0.90 at ED and >= 0.85 at ES, contour distance
<= 2 mm; tracked-contour Dice >= 0.85.

``--lopo`` chooses the segmenter's open settings (``LOPO_GRID``) leave-one-patient-out: for each
patient, the setting chosen on the other patients and this patient's figures with it (held out);
then the choice on all of them, which is the shipped default. Per-patient results are cached under
``results/segment_lopo`` (keyed by the settings and the segmenter's source).

``--perturb`` also scores the segmentation on altered copies of the study, which stand in for
other scanners and patients one cannot see here: resampled to 1.0 and 1.8 mm pixels (cubic,
the expert contours scaled with them), with Rician noise of 5 % of the 99.5th percentile added,
and with the intensities scaled by 0.3 and offset by 0.2 (medians over the slices).

The study is read directly with pydicom here (slices grouped by SliceLocation, phases ordered
by TriggerTime), so the script does not depend on the pipeline's DICOM loader.
"""
from __future__ import annotations

import argparse
import hashlib
import json
import os
import sys
import time
from dataclasses import asdict
from pathlib import Path

import numpy as np
import pydicom
from scipy import ndimage
from skimage.draw import polygon2mask

import elastomap.stages.segment as segment_module
from elastomap.stages.report import dice  # noqa: E402
from elastomap.stages.segment import SegmentSettings, segment, segment_stack  # noqa: E402
from elastomap.stages.track import track_flow  # noqa: E402
from elastomap.stages.track_windows import extend_nearest  # noqa: E402

DATA = Path(__file__).resolve().parents[2] / "shared" / "data"
# The LV counts as found on a slice when the segmented ED pool and the expert's overlap by at least
# half (endocardium Dice): below it the pool is mostly another structure or mostly missed.
LV_FOUND_DICE = 0.5


def read_slices(folder: Path) -> dict:
    """{slice location: (image numbers in phase order, frames (T, H, W), spacing mm, frame interval s)}."""
    groups: dict = {}
    for path in folder.glob("*.dcm"):
        ds = pydicom.dcmread(path)
        groups.setdefault(round(float(ds.SliceLocation), 3), []).append((float(ds.TriggerTime), int(path.stem), ds))
    out = {}
    for location, items in groups.items():
        items.sort(key=lambda item: item[0])
        frames = np.stack([item[2].pixel_array.astype(np.float64) for item in items])
        interval = float(np.median(np.diff([item[0] for item in items]))) / 1000.0 if len(items) > 1 else 1.0
        out[location] = ([item[1] for item in items], frames / np.percentile(frames, 99.5),
                         float(items[0][2].PixelSpacing[0]), interval)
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
        for numbers, frames, spacing, _ in (slices[k] for k in sorted(slices)):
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


def contoured_slices(data: Path, slices: dict) -> list:
    """(location, image numbers, frames, spacing mm, ED image number, ES image number, frame interval s) of
    every slice with an expert epicardium (ED) and a second endocardium (ES), base to apex as the locations
    sort."""
    out = []
    for location, (numbers, frames, spacing, interval) in sorted(slices.items()):
        ed = next((n for n in numbers if contour(data, n, "o") is not None), None)
        es = next((n for n in numbers if n != ed and contour(data, n, "i") is not None), None)
        if ed is not None and es is not None:
            out.append((location, numbers, frames, spacing, ed, es, interval))
    return out


def segmentation_scores(data: Path, seg, numbers: list, ed: int, es: int, spacing: float) -> list:
    """[myocardium Dice ED, endocardium Dice ED, endocardium Dice ES, mean contour distance ED mm]."""
    shape = seg.myocardium.shape[1:]
    masks = lambda n, kind: polygon2mask(shape, contour(data, n, kind)[:, ::-1])  # noqa: E731
    endo_ed, epi_ed, endo_es = masks(ed, "i"), masks(ed, "o"), masks(es, "i")
    k_ed, k_es = numbers.index(ed), numbers.index(es)
    pool = lambda k: polygon2mask(shape, seg.endo[k][:, ::-1])  # noqa: E731
    epi = polygon2mask(shape, seg.epi[k_ed][:, ::-1])
    distance = 0.5 * (mean_contour_distance(pool(k_ed), endo_ed) + mean_contour_distance(epi, epi_ed)) * spacing
    return [dice(seg.myocardium[k_ed], epi_ed & ~endo_ed), dice(pool(k_ed), endo_ed), dice(pool(k_es), endo_es), distance]


# Leave-one-patient-out: the segmenter's choices that anatomy bounds but does not fix, each candidate a
# plausible reading. The epicardium as each ray's exit from the wall's intensity band ("threshold") or
# the closed contour of least cost through those exits ("search"); how far the endocardium may move
# out from the pool's half-way edge over trabeculae (7 mm, or 12 mm: a papillary muscle's depth); the
# widest inward dent bridged as a papillary muscle (20 mm, or 30 mm: a muscle and its chordae seen
# obliquely); the wall's level re-measured over the wall found once or twice, as its median or its
# lower quartile (the compact wall rather than the trabeculae against it).
LOPO_GRID = [{"epicardium": epicardium, "endo_shift_mm": shift, "papillary_width_mm": width, "level_passes": passes,
              "wall_percentile": percentile}
             for epicardium in ("threshold", "search") for shift in (7.0, 12.0) for width in (20.0, 30.0)
             for passes in (1, 2) for percentile in (50.0, 25.0)]
LOPO_CACHE = Path("results") / "segment_lopo"
SEGMENTER_SOURCE = b"".join((Path(segment_module.__file__).parent / name).read_bytes() for name in ("segment.py", "ring_search.py"))
# Median myocardium Dice at ED with the rules before the leave-one-patient-out choice (commit 9006093,
# docs/real-data.md): issue 18 asks that no patient fall more than LOPO_TOLERANCE below these.
PREVIOUS_MYO_DICE = {"sunnybrook_SC-HF-I-1": 0.810, "sunnybrook_SC-HF-I-2": 0.394, "sunnybrook_SC-HF-I-4": 0.663}
LOPO_TOLERANCE = 0.02
# The phantom cases of tests/test_segment_stage.py (8 frames, seed 5): a setting is admissible only if
# its least Dice against the phantom truth over all of them and all frames stays >= PHANTOM_FLOOR
# (issue 18: the phantom figures no worse than before, 0.913).
PHANTOM_CASES = [{}, {"tags": True}, {"shape_irregularity": 0.08, "tags": True, "infarct_center_deg": 200.0},
                 {"snr_db": 15.0}, {"snr_db": 15.0, "tags": True, "shape_irregularity": 0.08}, {"realistic": True},
                 {"endo_radius_mm": 15.0, "epi_radius_mm": 33.0, "snr_db": 15.0},
                 {"endo_radius_mm": 15.0, "epi_radius_mm": 33.0, "realistic": True}]
PHANTOM_FLOOR = 0.91


def cache_key(overrides: dict) -> str:
    """Every setting of ``SegmentSettings(**overrides)`` and the segmenter's source as imported, hashed:
    a changed default or rule recomputes."""
    settings = json.dumps(asdict(SegmentSettings(**overrides)), sort_keys=True).encode()
    return hashlib.sha256(settings + SEGMENTER_SOURCE).hexdigest()[:16]


def patient_medians(patient: Path, overrides: dict) -> list:
    """[myo ED, endo ED, endo ES, distance mm, LV found, slices]: one patient's medians over its contoured
    slices with ``SegmentSettings(**overrides)``; cached under ``LOPO_CACHE`` by patient and settings."""
    cached = LOPO_CACHE / f"{patient.name}_{cache_key(overrides)}.json"
    if cached.exists():
        return json.loads(cached.read_text())
    slices = contoured_slices(patient, read_slices(patient / "dicom"))
    segs = segment_stack([item[2] for item in slices], SegmentSettings(**overrides), spacing_mm=slices[0][3])
    rows = np.array([[0.0, 0.0, 0.0, np.nan] if isinstance(seg, ValueError) else
                     segmentation_scores(patient, seg, item[1], item[4], item[5], item[3])
                     for item, seg in zip(slices, segs)])
    medians = [float(v) for v in np.nanmedian(rows, axis=0)] + [int(np.count_nonzero(rows[:, 1] >= LV_FOUND_DICE)), len(rows)]
    LOPO_CACHE.mkdir(parents=True, exist_ok=True)
    cached.write_text(json.dumps(medians))
    return medians


def phantom_min_dice(overrides: dict) -> float:
    """The least myocardium Dice over ``PHANTOM_CASES`` and their frames with ``SegmentSettings(**overrides)``
    (cached like ``patient_medians``)."""
    import tempfile

    import imageio.v3 as iio

    from elastomap.pipeline.phantom import make_phantom

    cached = LOPO_CACHE / f"phantoms_{cache_key(overrides)}.json"
    if cached.exists():
        return json.loads(cached.read_text())
    least = 1.0
    with tempfile.TemporaryDirectory() as folder:
        for index, options in enumerate(PHANTOM_CASES):
            study = Path(folder) / str(index)
            make_phantom(study, frames=8, seed=5, **options)
            magnitude = np.stack([iio.imread(p) for p in sorted((study / "magnitude").glob("*.png"))]).astype(float)
            truth = np.load(study / "truth" / "myocardium_mask.npy")
            try:
                seg = segment(magnitude, SegmentSettings(**overrides))
                least = min(least, min(dice(seg.myocardium[t], truth[t]) for t in range(len(truth))))
            except ValueError:
                least = 0.0
    LOPO_CACHE.mkdir(parents=True, exist_ok=True)
    cached.write_text(json.dumps(float(least)))
    return float(least)


def leave_one_patient_out(patients: list, workers: int) -> None:
    """For each patient: the ``LOPO_GRID`` setting chosen on the other patients (``choose``: the best mean
    median myocardium Dice at ED that keeps each within LOPO_TOLERANCE of its previous figure), and this
    patient's medians with it (held out); then the choice on all of them (the shipped default)."""
    from concurrent.futures import ProcessPoolExecutor

    tasks = [(index, patient) for index in range(len(LOPO_GRID)) for patient in patients]
    with ProcessPoolExecutor(workers) as pool:
        futures = {task: pool.submit(patient_medians, task[1], LOPO_GRID[task[0]]) for task in tasks}
        medians = {}
        for (index, patient), future in futures.items():
            medians[index, patient.name] = future.result()
            print(f"  setting {index:2d} {LOPO_GRID[index]}  {patient.name}: myo ED {medians[index, patient.name][0]:.3f}",
                  flush=True)
    names = [p.name for p in patients]

    def choose(training: list) -> int:
        """Best mean myocardium Dice over ``training`` among the settings that keep each of them within
        LOPO_TOLERANCE of its previous median and the phantoms above PHANTOM_FLOOR (the best-scoring
        setting regardless, marked, if none does)."""
        floor = lambda n: PREVIOUS_MYO_DICE.get(n, 0.0) - LOPO_TOLERANCE  # noqa: E731
        ranked = sorted(range(len(LOPO_GRID)), key=lambda i: -np.mean([medians[i, n][0] for n in training]))
        for i in ranked:
            if all(medians[i, n][0] >= floor(n) for n in training) and phantom_min_dice(LOPO_GRID[i]) >= PHANTOM_FLOOR:
                return i
        print(f"  no setting meets the constraints on {', '.join(training)}; taking the best-scoring one")
        return ranked[0]

    print(f"\n{'held out':<22} {'setting chosen on the others':<86} {'myo ED':>7} {'endo ED':>8} {'endo ES':>8} "
          f"{'dist mm':>8} {'LV found':>8}")
    for held in names:
        best = choose([n for n in names if n != held])
        m = medians[best, held]
        print(f"{held:<22} {str(LOPO_GRID[best]):<86} {m[0]:7.3f} {m[1]:8.3f} {m[2]:8.3f} {m[3]:8.2f} {m[4]:5d}/{m[5]}")
    best = choose(names)
    print(f"chosen on all {len(names)}: {LOPO_GRID[best]} (the shipped default should be this one); with it: " +
          ", ".join(f"{n} {medians[best, n][0]:.3f}" for n in names) + f"; phantoms' least Dice {phantom_min_dice(LOPO_GRID[best]):.3f}")

def register_available() -> bool:
    try:
        import kornia  # noqa: F401
        import torch  # noqa: F401
    except ImportError:
        print("note: torch/kornia not installed: the register tracker is skipped (pip install -e \".[torch]\")")
        return False
    return True


def carried_contour(points: np.ndarray, displacement: np.ndarray, wall: np.ndarray, spacing: float, shape) -> np.ndarray:
    """The mask (H, W) of the contour ``points`` (K, 2) px (x, y) moved by ``displacement`` (2, H, W) mm,
    which is read at the points from the nearest wall pixel where a point lies just off ``wall``."""
    field = extend_nearest(displacement, wall) / spacing
    u = [ndimage.map_coordinates(field[c], [points[:, 1], points[:, 0]], order=1) for c in (0, 1)]
    return polygon2mask(shape, np.column_stack([points[:, 1] + u[1], points[:, 0] + u[0]]))


def product_tracked(tracker: str, frames: np.ndarray, seg, k_ed: int, k_es: int, points: np.ndarray, spacing: float,
                    interval_s: float) -> np.ndarray:
    """The expert ED endocardium carried to ES by ``tracker`` as the product runs it: on every frame's segmented
    wall, the beat rolled to start at ED (closed over the cycle for the register tracker)."""
    from elastomap.stages.track import TrackSettings
    from elastomap.stages.trackers import track_sequence

    order = np.roll(np.arange(len(frames)), -k_ed)
    masks = np.asarray(seg.myocardium, bool)[order]
    times = interval_s * np.arange(len(frames))
    moved = track_sequence(frames[order], None, None, times, (spacing, spacing), masks, TrackSettings(tracker=tracker),
                           periodic=True)
    t_es = int(np.nonzero(order == k_es)[0][0])
    return carried_contour(points, moved.displacement[t_es], masks[0], spacing, frames.shape[1:])


def evaluate_patient(data: Path, with_register: bool = False) -> np.ndarray:
    """Print one patient's per-slice table and median; rows (location, myo ED, endo ED, endo ES, contour
    distance ED mm, tracked Dice, tracked distance mm, untracked Dice, then Dice and distance mm of the flow
    and the register tracker as the product runs them), zeros where segmentation failed (NaN for the
    product's trackers, which need it)."""
    slices = read_slices(data / "dicom")
    rows = []
    print(f"\n{data.name}")
    print(f"{'slice':>8} {'ED':>4} {'ES':>4} {'myo ED':>7} {'endo ED':>8} {'endo ES':>8} {'dist ED':>8} {'tracked':>8} "
          f"{'dist mm':>8} {'untracked':>9} {'flow seg':>9} {'dist mm':>8} {'register':>9} {'dist mm':>8}")
    contoured = contoured_slices(data, slices)
    started = time.perf_counter()
    segmentations = segment_stack([item[2] for item in contoured], spacing_mm=contoured[0][3])
    per_slice = (time.perf_counter() - started) / len(contoured)
    for (location, numbers, frames, spacing, ed, es, interval), seg in zip(contoured, segmentations):
        shape = frames.shape[1:]
        masks = lambda n, kind: polygon2mask(shape, contour(data, n, kind)[:, ::-1])  # noqa: E731
        endo_ed, endo_es = masks(ed, "i"), masks(es, "i")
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
        if isinstance(seg, ValueError):
            print(f"{location:8.2f} {ed:4d} {es:4d}  segmentation failed: {seg}")
            rows.append((location, 0.0, 0.0, 0.0, np.nan, *tracked, np.nan, np.nan, np.nan, np.nan))
            continue
        product = []
        for tracker in ("flow", "register"):
            if tracker == "register" and not with_register:
                product += [np.nan, np.nan]
                continue
            moved = product_tracked(tracker, frames, seg, k_ed, k_es, points, spacing, interval)
            product += [dice(moved, endo_es), mean_contour_distance(moved, endo_es) * spacing]
        scores = segmentation_scores(data, seg, numbers, ed, es, spacing)
        rows.append((location, *scores, *tracked, *product))
        print(f"{location:8.2f} {ed:4d} {es:4d} {scores[0]:7.3f} {scores[1]:8.3f} {scores[2]:8.3f} {scores[3]:8.2f} "
              f"{tracked[0]:8.3f} {tracked[1]:8.2f} {tracked[2]:9.3f} {product[0]:9.3f} {product[1]:8.2f} {product[2]:9.3f} "
              f"{product[3]:8.2f}", flush=True)
    table = np.array(rows)
    median = np.nanmedian(table[:, 1:], axis=0)
    print(f"{'median':>18} {median[0]:7.3f} {median[1]:8.3f} {median[2]:8.3f} {median[3]:8.2f} {median[4]:8.3f} "
          f"{median[5]:8.2f} {median[6]:9.3f} {median[7]:9.3f} {median[8]:8.2f} {median[9]:9.3f} {median[10]:8.2f}")
    frames = contoured[0][2]
    print(f"segmentation: {per_slice:.2f} s per slice of {frames.shape[0]} frames at {frames.shape[1]} x {frames.shape[2]} "
          f"({os.cpu_count()} cores; target <= 3 s at 256 x 256 on 2)")
    return table


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--data", type=Path, nargs="+", help="study folders (dicom/, contours/); default: every "
                        "sunnybrook_* folder under ../shared/data")
    parser.add_argument("--perturb", action="store_true", help="also score altered copies of each study (see the docstring)")
    parser.add_argument("--lopo", action="store_true", help="only the leave-one-patient-out choice of LOPO_GRID's settings")
    parser.add_argument("--workers", type=int, default=os.cpu_count(), help="processes for --lopo")
    args = parser.parse_args()
    patients = args.data or sorted(DATA.glob("sunnybrook_*"))
    patients = [p for p in patients if (p / "dicom").is_dir()]
    if not patients:
        print(f"no real data at {DATA}; nothing to evaluate")
        return 0
    if args.lopo:
        leave_one_patient_out(patients, args.workers)
        return 0
    with_register = register_available()
    tables = {p.name: evaluate_patient(p, with_register) for p in patients}
    print(f"\n{'patient':<22} {'slices':>6} {'LV found':>8} {'myo ED':>7} {'endo ED':>8} {'endo ES':>8} {'dist ED mm':>10} "
          f"{'flow':>8} {'flow seg':>9} {'register':>9}")
    for name, table in {**tables, "pooled": np.vstack(list(tables.values()))}.items():
        median = np.nanmedian(table[:, 1:], axis=0)
        found = int(np.count_nonzero(table[:, 2] >= LV_FOUND_DICE))
        print(f"{name:<22} {len(table):6d} {found:8d} {median[0]:7.3f} {median[1]:8.3f} {median[2]:8.3f} {median[3]:10.2f} "
              f"{median[4]:8.3f} {median[7]:9.3f} {median[9]:9.3f}")
    print("targets (issue 18, per patient, medians): myocardium ED >= 0.80, endocardium ED >= 0.90 and ES >= 0.85, "
          "contour distance <= 2 mm, the LV found on every contoured slice; tracked >= 0.85 (issue 20: register >= 0.94)")
    if args.perturb:
        for patient in patients:
            print(f"\n{patient.name}")
            perturbed_scores(patient, read_slices(patient / "dicom"))
    return 0


if __name__ == "__main__":
    sys.exit(main())
