"""Experiment (not in the product): where the velocity tracker's stiffness ratio goes at 15-20 dB.

    python scripts/experiment_ratio_noise.py [--study anterolateral_70_tags_20dB] [--levels 0 0.035 0.07]
                                             [--draws 2] [--passes 1 2] [--work DIR]

On the cycle phantoms of ``scripts/eval_cycle.py`` the velocity tracker's stiffness auc is >= 0.98 but the
infarct's ratio falls short of its truth by 25-42 % at 15-20 dB (issue 19, docs/cycle.md), while the true
motion gives 3.01 of 3. Two readings: the tracker biases the filling window's strain (it flattens the radial
profile across the wall on those studies), or the identification loses contrast under any zero-mean error
of that size. This separates them: the phantom's *true* displacement (on its true wall, ``--use-mask``) plus a
synthetic tracking error with the make-up of the velocity tracker's -- per frame an independent Gaussian field
smoothed by a 4 mm Gaussian (the tracker's plane-fit scale on filling frames), summed along the frames (a
velocity integrated along the path) -- scaled so that its mean magnitude over the filling window's end, relative
to its first frame, is each of ``--levels`` mm (the velocity tracker's own error there: 0.073 mm on the tagged
study). Then the default identification (NPFSI, TV prior) and, with ``--passes 2``, a second pass from the
first's estimate under the same prior information: the quadratic form of a Bregman step (the prior centred at
the first estimate, so that its pull on the jumps is taken back; Osher et al. 2005, doi:10.1137/040605412).
Printed per level, draw and passes: the infarct auc and ratio, and the medians of the infarct and the remote
wall against their truth.
"""
from __future__ import annotations

import argparse
import json
import shutil
from pathlib import Path

import numpy as np
from eval_cycle import PHANTOMS  # the same folder: scripts/
from scipy import ndimage

from elastomap.pipeline.phantom import make_phantom
from elastomap.pipeline.run import run_pipeline

ERROR_SCALE_MM = 4.0  # the velocity tracker's plane-fit scale on the cycle phantoms' filling frames (track/stage.json)


def synthetic_error(shape: tuple, wall: np.ndarray, filling: tuple[int, int], level_mm: float, spacing_mm: float,
                    rng: np.random.Generator) -> np.ndarray:
    """(T, 2, H, W) mm: per frame an independent white field smoothed by ``ERROR_SCALE_MM``, summed along the
    frames from frame 0, scaled so that its mean magnitude over ``wall`` (H, W) between the ``filling`` window's
    first and last frames is ``level_mm``."""
    T, _, H, W = shape
    steps = np.stack([[ndimage.gaussian_filter(rng.standard_normal((H, W)), ERROR_SCALE_MM / spacing_mm)
                       for _ in range(2)] for _ in range(T)])
    walk = np.cumsum(steps, axis=0)
    walk -= walk[0]
    span = walk[filling[1]] - walk[filling[0]]
    size = float(np.hypot(span[0], span[1])[wall].mean())
    return walk * (level_mm / size if size > 0 else 0.0)


def medians(out: Path, study: Path) -> tuple[float, float, float, float]:
    """(infarct median, its truth, remote median, its truth) kPa of the stiffness map on the true wall."""
    estimate = np.load(out / "report" / "stiffness_map.npy")
    truth = np.load(study / "truth" / "youngs_modulus.npy")
    truth = truth[0] if truth.ndim == 3 else truth
    known = np.isfinite(estimate) & (truth > 0)
    remote_level = float(np.min(truth[known]))
    infarct, remote = known & (truth > 1.5 * remote_level), known & (truth <= remote_level * 1.0001)
    return (float(np.median(estimate[infarct])), float(np.median(truth[infarct])),
            float(np.median(estimate[remote])), float(np.median(truth[remote])))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--study", default="anterolateral_70_tags_20dB", choices=list(PHANTOMS))
    parser.add_argument("--levels", type=float, nargs="+", default=[0.0, 0.035, 0.07], help="error levels, mm")
    parser.add_argument("--draws", type=int, default=2, help="error draws per level")
    parser.add_argument("--passes", type=int, nargs="+", default=[1, 2], help="the filter's passes")
    parser.add_argument("--work", type=Path, default=Path("/tmp/elastomap_ratio_noise"))
    args = parser.parse_args()

    study = args.work / "study" / args.study
    if not (study / "meta.json").exists():
        make_phantom(study, cycle=True, **PHANTOMS[args.study])
    base = args.work / "runs" / "tracked"
    run_pipeline(study, base, log=None, tracker="velocity", use_mask=True, until="track")
    phases = json.loads((base / "segment" / "phases.json").read_text())
    filling = tuple(phases["filling"])
    truth = np.load(study / "truth" / "displacement.npy").astype(np.float64)
    wall = np.load(study / "truth" / "myocardium_mask.npy")[0].astype(bool)
    spacing = float(json.loads((study / "meta.json").read_text())["pixel_spacing_mm"][0])
    print(f"{args.study}: filling frames {filling[0]}-{filling[1]}; synthetic error of {ERROR_SCALE_MM:g} mm scale")
    print(f"{'error mm':>8} {'draw':>4} {'passes':>6} {'auc':>6} {'ratio':>6} {'infarct kPa':>14} {'remote kPa':>13}")
    for level in args.levels:
        for draw in range(args.draws if level > 0 else 1):
            error = synthetic_error(truth.shape, wall, filling, level, spacing, np.random.default_rng(draw))
            motion = truth + error
            motion[:, :, ~wall] = 0.0
            for passes in args.passes:
                out = args.work / "runs" / f"{level:g}_{draw}_{passes}"
                shutil.rmtree(out, ignore_errors=True)
                shutil.copytree(base, out)
                np.save(out / "track" / "displacement.npy", motion.astype(np.float32))
                run_pipeline(study, out, log=None, tracker="velocity", use_mask=True, passes=passes, from_stage="sample")
                infarct = json.loads((out / "report" / "report.json").read_text())["infarct"]
                m = medians(out, study)
                print(f"{level:8.3f} {draw:4d} {passes:6d} {infarct['auc']:6.3f} {infarct['ratio']:6.2f} "
                      f"{m[0]:6.0f} of {m[1]:<5.0f} {m[2]:5.0f} of {m[3]:<5.0f}", flush=True)


if __name__ == "__main__":
    main()
