"""The heart cycle on the shared real cine patient: phases, both maps and their spread on every contoured slice.

    python scripts/eval_real_cycle.py [--patient sunnybrook_SC-HF-I-1] [--out DIR] [--all-slices]

For each slice with expert contours (selected by its slice location, ``--slice-location``): the default
command (NPFSI, magnitude only, so the flow tracker and a nominal pressure), with the phases it found
(ED, ES, the filling window), the stiffness map's p95 / p05 (target <= 10; 50 when the whole cine was
read as passive filling), the contractility's spread, and the seconds per slice (target < 30 s).
``--all-slices``: the stack as ``elastomap run DICOM --all-slices --workers 2`` runs it (every slice, the
stack's ED and ES shared), the contoured slices' rows read from its slice folders; the seconds are the
stack's wall time over its slices.
"""
from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

from elastomap.pipeline.run import run_pipeline

ROOT = Path(__file__).resolve().parents[1]
DATA = ROOT.parent / "shared" / "data"


def contoured_locations(patient: Path) -> list[float]:
    """Slice locations (mm) of the slices that hold an expert epicardial contour."""
    import pydicom

    contoured = {int(p.name.split("-")[2]) for p in (patient / "contours" / "o-contours").glob("*.txt")}
    locations = set()
    for path in (patient / "dicom").glob("*.dcm"):
        if int(path.stem.split("-")[-1]) in contoured:
            locations.add(round(float(pydicom.dcmread(path, stop_before_pixels=True).SliceLocation), 3))
    return sorted(locations)


def stack_run(patient: Path, out: Path, from_stage) -> dict:
    """``elastomap run DICOM --all-slices --workers 2`` into ``out``: {"folders": {SliceLocation tag: slice
    folder}, "seconds_per_slice": the stack's wall time over its slices}."""
    from elastomap.pipeline.batch import run_stack

    start = time.perf_counter()
    rows = run_stack(patient / "dicom", out, workers=2, settings={"from_stage": from_stage}, log=None)
    folders = {}
    for row in rows:
        if row["status"] == "ok":
            tag = json.loads((Path(row["out"]) / "load" / "study.json").read_text())["slice"]["slice_location_tag"]
            folders[round(float(tag), 3)] = Path(row["out"])
    return {"folders": folders, "seconds_per_slice": (time.perf_counter() - start) / len(rows)}


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--patient", default="sunnybrook_SC-HF-I-1")
    parser.add_argument("--out", default="/tmp/elastomap_eval_real_cycle")
    parser.add_argument("--from", dest="from_stage", help="recompute from this stage on (the others are reused when current)")
    parser.add_argument("--all-slices", action="store_true", help="run the stack as one --all-slices run")
    args = parser.parse_args()
    patient = DATA / args.patient
    if not (patient / "dicom").is_dir():
        print(f"no patient data at {patient}", file=sys.stderr)
        return 2
    stack = stack_run(patient, Path(args.out) / args.patient / "stack", args.from_stage) if args.all_slices else None
    print(f"{'location mm':>12} {'ED':>3} {'ES':>3} {'filling':>8} {'E p95/p05':>10} {'a p05':>7} {'a p95':>7} {'s':>6}  outcome")
    failures, spreads, seconds = 0, [], []
    for location in contoured_locations(patient):
        out = Path(args.out) / args.patient / f"{location:+.1f}"
        start = time.perf_counter()
        try:
            if stack is None:
                run_pipeline(patient / "dicom", out, log=None, slice_location_mm=location, from_stage=args.from_stage)
            else:
                out = stack["folders"][location]
        except Exception as error:  # noqa: BLE001 -- every slice is tried and its failure reported
            failures += 1
            print(f"{location:12.1f}  FAILED: {error}")
            continue
        elapsed = time.perf_counter() - start if stack is None else stack["seconds_per_slice"]
        phases = json.loads((out / "segment" / "phases.json").read_text())
        E = np.load(out / "identify" / "youngs_modulus.npy")
        spread = float(np.percentile(E, 95) / np.percentile(E, 5))
        tension_path = out / "identify" / "active_tension.npy"
        tension = np.load(tension_path) if tension_path.exists() else np.full(1, np.nan)
        spreads.append(spread)
        seconds.append(elapsed)
        filling = "-" if phases["filling"] is None else f"{phases['filling'][0]}-{phases['filling'][1]}"
        print(f"{location:12.1f} {phases['ed'] if phases['ed'] is not None else '-':>3} "
              f"{phases['es'] if phases['es'] is not None else '-':>3} {filling:>8} {spread:10.1f} "
              f"{np.percentile(tension, 5):7.2f} {np.percentile(tension, 95):7.2f} {elapsed:6.1f}  "
              f"{'ok' if spread <= 10 else 'spread > 10'}", flush=True)
    if spreads:
        print(f"\nmedian stiffness p95/p05 {np.median(spreads):.1f} (worst {max(spreads):.1f}; target <= 10), "
              f"median {np.median(seconds):.1f} s per slice (worst {max(seconds):.1f}; target < 30), "
              f"{failures} slice(s) failed")
    return 1 if failures or not spreads or max(spreads) > 10 or max(seconds) >= 30 else 0


if __name__ == "__main__":
    sys.exit(main())
