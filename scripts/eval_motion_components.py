"""Which part of a magnitude-only tracker's motion the maps miss on a beat: its radial or its along-wall part.

    python scripts/eval_motion_components.py [--study inferolateral_80_25dB] [--tracker register] [--out DIR]

One cycle phantom of ``eval_cycle.PHANTOMS`` runs with the magnitude-only ``--tracker``; its tracked motion is
then split about the ring's centre into the radial and the along-wall (tangential) component, and three
motions run through the rest of the pipeline as ``--truth-motion`` (the reference mask, as eval_cycle's
true-motion run): the tracked motion itself, the true radial part with the tracked along-wall part, and
the tracked radial part with the true along-wall part. Printed: both maps' auc and ratio for each, and the
true motion's for scale.
"""
from __future__ import annotations

import argparse
import json
import shutil
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from eval_cycle import PHANTOMS  # noqa: E402

from elastomap.pipeline.phantom import make_phantom  # noqa: E402
from elastomap.pipeline.run import run_pipeline  # noqa: E402


def scores(out: Path) -> str:
    report = json.loads((out / "report" / "report.json").read_text())
    active = report.get("infarct_contractility") or {}
    return (f"stiffness auc {report['infarct']['auc']:.3f} ratio {report['infarct']['ratio']:.2f}   "
            f"contractility auc {active.get('auc', float('nan')):.3f} ratio {active.get('ratio', float('nan')):.2f}")


def components(displacement: np.ndarray, centre_px: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(radial, tangential) parts (T, 2, H, W) mm of a displacement (T, 2, H, W) about ``centre_px`` (x, y)."""
    rows, cols = np.mgrid[:displacement.shape[2], :displacement.shape[3]]
    angle = np.arctan2(rows - centre_px[1], cols - centre_px[0])
    radial = np.stack([np.cos(angle), np.sin(angle)])
    tangential = np.stack([-np.sin(angle), np.cos(angle)])
    part = lambda e: (displacement * e[None]).sum(axis=1, keepdims=True) * e[None]  # noqa: E731
    return part(radial), part(tangential)


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--study", default="inferolateral_80_25dB", choices=sorted(PHANTOMS))
    parser.add_argument("--tracker", default="register", choices=("flow", "register"))
    parser.add_argument("--out", type=Path, default=Path("/tmp/elastomap_motion_components"))
    args = parser.parse_args()
    study = args.out / "studies" / args.study
    if not (study / "meta.json").exists():
        make_phantom(study, cycle=True, **PHANTOMS[args.study])
    tracked_run = args.out / "runs" / args.study / args.tracker
    run_pipeline(study, tracked_run, log=None, tracker=args.tracker)
    print(f"{args.study}, {args.tracker} tracker (the normal run):      {scores(tracked_run)}", flush=True)
    truth = np.load(study / "truth" / "displacement.npy").astype(np.float64)
    tracked = np.load(tracked_run / "track" / "displacement.npy").astype(np.float64)
    params = json.loads((study / "truth" / "params.json").read_text())
    centre = np.array(params["center_mm"]) / params["spacing_mm"]
    (true_radial, true_tangential), (tracked_radial, tracked_tangential) = components(truth, centre), components(tracked, centre)
    motions = {"truth": truth, "tracked": tracked, "true radial + tracked along-wall": true_radial + tracked_tangential,
               "tracked radial + true along-wall": tracked_radial + true_tangential}
    for label, motion in motions.items():
        copy = args.out / "studies" / f"{args.study}_{label.replace(' ', '_').replace('+', 'and')}"
        if copy.exists():
            shutil.rmtree(copy)
        shutil.copytree(study, copy)
        np.save(copy / "truth" / "displacement.npy", motion.astype(np.float32))
        out = args.out / "runs" / copy.name
        run_pipeline(copy, out, log=None, tracker="velocity", truth_motion=True, use_mask=True, force=True)
        print(f"{label:<34} as the motion: {scores(out)}", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
