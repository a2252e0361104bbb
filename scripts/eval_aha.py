"""The AHA segments' RV insertions: on realistic phantoms (the RV at a known place) and on the shared patient's stack.

    python scripts/eval_aha.py [--seeds 20 21 22 23 24 25] [--patient sunnybrook_SC-HF-I-1 | --no-patient] [--out DIR]

Phantoms: frame 0 of ``--realistic`` renders (25 dB), whose RV is drawn against the septum over 120-240 degrees
(``stages.phantom.render.surroundings``, tapering to its ends); printed: the insertions found and their errors
against 120 and 240 (target <= 15 degrees). Patient: ``elastomap run STACK --all-slices --workers 2`` timed
(target <= 2 minutes for 12 slices on the 2-core machine), each slice's insertions, level and source, and the
spread of the anterior insertions over the mid slices (target <= 20 degrees).
"""
from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
DRAWN_ENDS_DEG = (240.0, 120.0)  # anterior, inferior ends of the phantom's RV crescent (180 +- 60 degrees)


def angle_error(a: float, b: float) -> float:
    return float(abs(np.degrees(np.angle(np.exp(1j * np.radians(a - b))))))


def phantoms(seeds) -> bool:
    from elastomap.stages.aha import rv_insertions
    from elastomap.stages.phantom.physics import PhantomGeometry, simulate_filling
    from elastomap.stages.phantom.render import RenderSettings, render_frames

    motion = simulate_filling(PhantomGeometry((55.5, 55.5)), frames=2)
    mesh = motion.mesh
    settings = RenderSettings(size=112, right_ventricle=True, fat=0.85, coil_shading=0.3, snr_db=25.0)
    worst = 0.0
    print(f"{'seed':>5} {'anterior':>9} {'inferior':>9} {'errors (deg)':>14}")
    for seed in seeds:
        study = render_frames(mesh.nodes, mesh.elements, mesh.boundary["endo"], mesh.boundary["epi"], motion.U, motion.V,
                              settings, rng=np.random.default_rng(seed))
        found = rv_insertions(study.magnitude[0], study.myocardium_mask[0], (1.0, 1.0))
        if found is None:
            print(f"{seed:>5}  FAILED: no RV found")
            worst = float("inf")
            continue
        errors = (angle_error(found.anterior_deg, DRAWN_ENDS_DEG[0]), angle_error(found.inferior_deg, DRAWN_ENDS_DEG[1]))
        worst = max(worst, *errors)
        print(f"{seed:>5} {found.anterior_deg:9.1f} {found.inferior_deg:9.1f} {errors[0]:7.1f} {errors[1]:6.1f}")
    print(f"worst error {worst:.1f} deg (target <= 15)")
    return worst <= 15


def patient(name: str, out: Path) -> bool:
    from elastomap.pipeline.aha import write_aha
    from elastomap.pipeline.batch import run_stack

    stack = ROOT.parent / "shared" / "data" / name / "dicom"
    if not stack.is_dir():
        print(f"no patient data at {stack}", file=sys.stderr)
        return False
    start = time.perf_counter()
    rows = run_stack(stack, out, workers=2, log=None)
    record = write_aha(out)
    seconds = time.perf_counter() - start
    print(f"\n{name}: {sum(r['status'] == 'ok' for r in rows)} of {len(rows)} slices ok in {seconds:.0f} s "
          f"(target <= 120 s for 12 slices)")
    for s in record["slices"]:
        print(f"  {s['slice']:<9} {s['level']:<7} anterior {s['anterior_insertion_deg']:6.1f}  ({s['insertion_source']})")
    mid = [s["anterior_insertion_deg"] for s in record["slices"] if s["level"] == "mid" and s["insertion_source"] == "image"]
    spread = max(angle_error(a, b) for a in mid for b in mid) if len(mid) > 1 else 0.0
    print(f"mid slices' anterior insertions spread {spread:.0f} deg over {len(mid)} slices (target <= 20)")
    print(f"segments filled: {sum(row['n_elements'] > 0 for row in record['segments'])} of 16")
    return spread <= 20 and seconds <= 120


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seeds", type=int, nargs="+", default=[20, 21, 22, 23, 24, 25])
    parser.add_argument("--patient", default="sunnybrook_SC-HF-I-1")
    parser.add_argument("--no-patient", action="store_true", help="the phantoms only")
    parser.add_argument("--out", default="/tmp/elastomap_eval_aha")
    args = parser.parse_args()
    ok = phantoms(args.seeds)
    if not args.no_patient:
        ok = patient(args.patient, Path(args.out) / args.patient) and ok
    print(json.dumps({"targets_met": ok}))
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
