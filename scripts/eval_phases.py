"""End-diastole and end-systole found from the segmented cavity, against the expert's and the phantoms' frames.

    python scripts/eval_phases.py [--data DIR [DIR ...]] [--no-phantoms]

1. Real patients (``../shared/data``, every contoured slice segmented as one stack like ``scripts/eval_real.py``):
   the expert's ES frame (the contoured phase without an epicardium), each slice's own ES
   (``stages.phases.detect_phases`` on its cavity area) and the stack's (``stack_phases``: the slices' areas
   summed), with the error in frames. The expert's ED is the cine's last frame on these patients, the
   trigger's frame 0 a frame later on the same beat's cycle; both are end-diastole.
2. The cycle phantoms of ``scripts/eval_cycle.py`` (fresh renders): the truth's ES and the one found.
"""
from __future__ import annotations

import argparse
import json
import sys
import tempfile
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))

from eval_cycle import PHANTOMS  # noqa: E402
from eval_real import DATA, contoured_slices, read_slices  # noqa: E402

from elastomap.stages.phases import cavity_areas, detect_phases, stack_phases  # noqa: E402
from elastomap.stages.segment import SegmentSettings, segment, segment_stack  # noqa: E402


def patient(folder: Path) -> None:
    """Print one patient's slices' own ES and the stack's against the expert's."""
    slices = contoured_slices(folder, read_slices(folder / "dicom"))
    segs = segment_stack([item[2] for item in slices], SegmentSettings(), spacing_mm=slices[0][3])
    areas, own, expert = [], [], []
    for (location, numbers, frames, spacing, ed, es, interval), seg in zip(slices, segs):
        if isinstance(seg, ValueError):
            print(f"  {location:7.1f} mm: not segmented ({seg})")
            continue
        times = interval * np.arange(len(numbers))
        areas.append(cavity_areas(seg.myocardium, (spacing, spacing)))
        found = detect_phases(areas[-1], times)
        own.append(found.es)
        expert.append(numbers.index(es))
        print(f"  {location:7.1f} mm: expert ES {expert[-1]:2d}, own ES {found.es}")
    if not areas:
        print(f"  {folder.name}: no slice segmented")
        return
    stack = stack_phases(areas, times)
    errors = [abs(a - b) for a, b in zip(own, expert)]
    print(f"  {folder.name}: stack ED {stack.ed}, ES {stack.es}; slices' own ES off by {np.mean(errors):.2f} frames on "
          f"average (max {max(errors)}), the stack's by {np.mean([abs(stack.es - e) for e in expert]):.2f}")


def phantoms() -> None:
    import imageio.v3 as iio

    from elastomap.pipeline.phantom import make_phantom

    print("\ncycle phantoms (scripts/eval_cycle.py): truth ES, found ES")
    with tempfile.TemporaryDirectory() as work:
        for name, params in PHANTOMS.items():
            study = Path(work) / name
            make_phantom(study, cycle=True, **params)
            magnitude = np.stack([iio.imread(p) for p in sorted((study / "magnitude").glob("*.png"))]).astype(float)
            meta = json.loads((study / "meta.json").read_text())
            spacing = meta["pixel_spacing_mm"]
            truth = json.loads((study / "truth" / "phases.json").read_text())
            seg = segment(magnitude, spacing_mm=spacing[0])
            found = detect_phases(cavity_areas(seg.myocardium, spacing), meta["frame_interval_s"] * np.arange(len(magnitude)))
            print(f"  {name:<36} truth ES {truth['es']:2d}, found {found.es}")


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--data", type=Path, nargs="+", help="study folders (dicom/, contours/); default: every "
                        "sunnybrook_* folder under ../shared/data")
    parser.add_argument("--no-phantoms", action="store_true")
    args = parser.parse_args()
    folders = args.data or sorted(DATA.glob("sunnybrook_*"))
    for folder in folders:
        print(folder.name)
        patient(folder)
    if not args.no_phantoms:
        phantoms()
    return 0


if __name__ == "__main__":
    sys.exit(main())
