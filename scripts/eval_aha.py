"""The AHA segments end to end: RV insertions on realistic phantoms and the three shared patients' stacks, the
12-slice stack's time, and a phantom stack whose infarct lies in known segments.

    python scripts/eval_aha.py [--seeds 20 21 22 23 24 25] [--stack-seeds 30 31 32] [--no-patients]
                               [--magnitude-stack-seeds 3] [--no-phantom-stack] [--out DIR]

1. Phantoms: frame 0 of ``--realistic`` renders (25 dB), whose RV is drawn against the septum over 120-240
   degrees (``stages.phantom.render.surroundings``, tapering to its ends); printed: the RV arc's two ends
   and segment 1's start against 240 and 120 (target: within 15 degrees).
2. Patients (``../shared/data``): ``elastomap run STACK --all-slices --workers 2`` (reused from ``--out``
   when already run there), each slice's level and insertions, and over the mid slices where the RV was
   found the spread (largest pairwise difference) of the arc's anterior ends and of segment 1's start
   (target <= 20 degrees). The issue's check is on SC-HF-I-1; the rule was chosen there, and SC-HF-I-2 and
   SC-HF-I-4 are the held-out check.
3. Speed: SC-HF-I-1's 12 slices in a fresh folder with ``--workers 2`` (target <= 2 minutes on the 2-core
   machine).
4. Phantom stacks: ``elastomap phantom --stack 6 --seed S`` (base to apex, infarct at 45 +- 40 degrees; phase
   contrast DICOM) run with its ``--infarct-mask``: the segments the infarct covers for the most part
   (truth/segments.json) must have the highest stiffness medians and the lowest contractility medians of
   all segments the infarct does not touch. ``--magnitude-stack-seeds``: the same stacks' magnitude NIfTI,
   tracked by ``flow``. Each stack's slices also print their stiffness and contractility auc.
"""
from __future__ import annotations

import argparse
import json
import shutil
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
PATIENTS = ("sunnybrook_SC-HF-I-1", "sunnybrook_SC-HF-I-2", "sunnybrook_SC-HF-I-4")
DRAWN_ENDS_DEG = (240.0, 120.0)  # anterior, inferior ends of the phantom's RV crescent (180 +- 60 degrees)


def angle_error(a: float, b: float) -> float:
    return float(abs(np.degrees(np.angle(np.exp(1j * np.radians(a - b))))))


def spread(angles: list[float]) -> float:
    return max((angle_error(a, b) for a in angles for b in angles), default=0.0)


def phantoms(seeds) -> bool:
    from elastomap.stages.aha import rv_insertions
    from elastomap.stages.phantom.physics import PhantomGeometry, simulate_filling
    from elastomap.stages.phantom.render import RenderSettings, render_frames

    motion = simulate_filling(PhantomGeometry((55.5, 55.5)), frames=2)
    mesh = motion.mesh
    settings = RenderSettings(size=112, right_ventricle=True, fat=0.85, coil_shading=0.3, snr_db=25.0)
    worst = 0.0
    print(f"{'seed':>5} {'arc anterior end':>17} {'arc inferior end':>17} {'segment 1 start':>16}   errors (deg)")
    for seed in seeds:
        study = render_frames(mesh.nodes, mesh.elements, mesh.boundary["endo"], mesh.boundary["epi"], motion.U, motion.V,
                              settings, rng=np.random.default_rng(seed))
        found = rv_insertions(study.magnitude[0], study.myocardium_mask[0], (1.0, 1.0))
        if found is None:
            print(f"{seed:>5}  FAILED: no RV found")
            worst = float("inf")
            continue
        errors = (angle_error(found.anterior_end_deg, DRAWN_ENDS_DEG[0]), angle_error(found.inferior_deg, DRAWN_ENDS_DEG[1]),
                  angle_error(found.anterior_deg, DRAWN_ENDS_DEG[0]))
        worst = max(worst, *errors)
        print(f"{seed:>5} {found.anterior_end_deg:17.1f} {found.inferior_deg:17.1f} {found.anterior_deg:16.1f}   "
              + " / ".join(f"{e:.1f}" for e in errors))
    print(f"phantoms: worst error {worst:.1f} deg (target <= 15)")
    return worst <= 15


def patient(name: str, out: Path) -> bool:
    from elastomap.pipeline.aha import write_aha
    from elastomap.pipeline.batch import run_stack

    stack = ROOT.parent / "shared" / "data" / name / "dicom"
    if not stack.is_dir():
        print(f"no patient data at {stack}", file=sys.stderr)
        return False
    rows = run_stack(stack, out, workers=2, log=None)
    record = write_aha(out)
    print(f"\n{name}: {sum(r['status'] == 'ok' for r in rows)} of {len(rows)} slices ok")
    print(f"  {'slice':<9} {'level':<7} {'arc ends (ant / inf)':>21} {'segment 1':>10}  source")
    for s in record["slices"]:
        ends = (f"{s['rv_anterior_end_deg']:6.1f} / {s['inferior_insertion_deg']:6.1f}" if s["inferior_insertion_deg"]
                is not None and s["rv_anterior_end_deg"] is not None else "")
        print(f"  {s['slice']:<9} {s['level']:<7} {ends:>21} {s['anterior_insertion_deg']:10.1f}  {s['insertion_source']}")
    mid = [s for s in record["slices"] if s["level"] == "mid" and s["insertion_source"] == "image"]
    ends, starts = [s["rv_anterior_end_deg"] for s in mid], [s["anterior_insertion_deg"] for s in mid]
    print(f"  mid slices with the RV found: {len(mid)}; spread of the arc's anterior ends {spread(ends):.0f} deg, "
          f"of segment 1's start {spread(starts):.0f} deg (target <= 20)")
    print(f"  segments filled: {sum(row['n_elements'] > 0 for row in record['segments'])} of 16")
    return len(mid) > 1 and spread(starts) <= 20


def stack_time(name: str, out: Path) -> bool:
    from elastomap.pipeline.aha import write_aha
    from elastomap.pipeline.batch import run_stack

    shutil.rmtree(out, ignore_errors=True)
    start = time.perf_counter()
    rows = run_stack(ROOT.parent / "shared" / "data" / name / "dicom", out, workers=2, log=None)
    write_aha(out)
    seconds = time.perf_counter() - start
    print(f"\nspeed: {name}'s {len(rows)} slices in {seconds:.0f} s with --workers 2, from a fresh folder "
          "(target <= 120 s for 12 slices)")
    return seconds <= 120


def phantom_stack(out: Path, seed: int, *, magnitude: bool = False) -> bool:
    import csv

    from elastomap.pipeline.cli import main

    kind = "magnitude_stack" if magnitude else "phantom_stack"
    study, result = out / f"phantom_stack_{seed}", out / f"{kind}_{seed}_result"
    assert main(["phantom", str(study), "--stack", "6", "--seed", str(seed), "--force"]) == 0
    series = study / ("cine.nii.gz" if magnitude else "dicom")
    code = main(["run", str(series), "--all-slices", "--infarct-mask", str(study / "infarct_mask.nii.gz"),
                 "--out", str(result), "--workers", "2", "-q"])
    truth = json.loads((study / "truth" / "segments.json").read_text())["infarct_fraction"]
    record = json.loads((result / "aha" / "aha.json").read_text())
    with open(result / "slices.csv", newline="") as handle:
        slices = list(csv.DictReader(handle))
    number = lambda text: float(text) if text else float("nan")  # noqa: E731
    print(f"\n{kind.replace('_', ' ')} (seed {seed}, {series.name}, exit {code}): per slice (base to apex) the stiffness "
          "and contractility auc")
    levels = {s["slice"]: s["level"] for s in record["slices"]}  # "slice-KK"
    for row in slices:
        level = levels.get("slice-%02d" % int(row["slice"]), row["status"])
        print(f"  slice {row['slice']} {level:>7}: {number(row['auc']):.3f} {number(row['contractility_auc']):.3f}")
    print("  segment, truth infarct fraction, found fraction, stiffness and contractility medians")
    missing = lambda value: float("nan") if value is None else value  # noqa: E731 (a median of 0 is a median)
    for row in record["segments"]:
        print(f"  {row['segment']:>2} {truth[str(row['segment'])]:5.2f} {missing(row['infarct_fraction']):5.2f} "
              f"{missing(row['stiffness_median']):8.1f} {missing(row['contractility_median']):8.2f}")
    scar = [r for r in record["segments"] if truth[str(r["segment"])] >= 0.5]
    remote = [r for r in record["segments"] if truth[str(r["segment"])] == 0]
    stiff = min(r["stiffness_median"] for r in scar) > max(r["stiffness_median"] for r in remote)
    weak = (max(r["contractility_median"] for r in scar) < min(r["contractility_median"] for r in remote)
            if all(r["contractility_median"] is not None for r in scar + remote) else False)
    print(f"  infarct segments {[r['segment'] for r in scar]}: stiffest of all untouched segments: {stiff}; "
          f"least contractile: {weak}")
    return code == 0 and stiff and weak


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seeds", type=int, nargs="+", default=[20, 21, 22, 23, 24, 25])
    parser.add_argument("--no-patients", action="store_true", help="skip the patients' stacks and the timing")
    parser.add_argument("--no-phantom-stack", action="store_true")
    parser.add_argument("--stack-seeds", type=int, nargs="+", default=[30, 31, 32])
    parser.add_argument("--magnitude-stack-seeds", type=int, nargs="*", default=[],
                        help="also run these stacks' magnitude NIfTI (the flow tracker, no velocity)")
    parser.add_argument("--out", default="/tmp/elastomap_eval_aha")
    args = parser.parse_args()
    out = Path(args.out)
    results = {"phantoms": phantoms(args.seeds)}
    if not args.no_patients:
        for name in PATIENTS:
            results[name] = patient(name, out / name)
        results["speed"] = stack_time(PATIENTS[0], out / "timed")
    if not args.no_phantom_stack:
        for seed in args.stack_seeds:
            results[f"phantom_stack_seed_{seed}"] = phantom_stack(out, seed)
        for seed in args.magnitude_stack_seeds:
            results[f"magnitude_stack_seed_{seed}"] = phantom_stack(out, seed, magnitude=True)
    print(json.dumps({"targets_met": results}))
    return 0 if all(results.values()) else 1


if __name__ == "__main__":
    sys.exit(main())
