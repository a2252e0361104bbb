"""Experiment (not in the product): the filling window's stiffness with its frames whitened in time.

    python scripts/experiment_filling_whitening.py [--work DIR] [--tracker velocity] [--methods npfsi ls]

The systolic window's tensions are identified on frames mixed so that they err independently
(``stages.identify.temporal_noise``). This applies the same mixing to the filling window before
``identify_wall`` and prints, per cycle phantom of ``scripts/eval_cycle.py`` (its runs must exist: run it
first), the stiffness auc / ratio as the product computes it (frames as they are) and whitened, for each
method (LS on the output error, the batch fit, beside the filters). docs/cycle.md says why the product does
not do it yet: auc up, ratio down.
"""
from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

from elastomap.pipeline.config import RUN_DEFAULTS
from elastomap.pipeline.stage_steps import IDENTIFY_KEYS, load_mesh
from elastomap.stages.fem.assembly import ElasticModel
from elastomap.stages.identify import wall
from elastomap.stages.identify.static import load_course, measured_rows, pressure_problem
from elastomap.stages.identify.temporal_noise import whitening_in_time
from elastomap.stages.report import infarct_metrics, rasterize_elements


def filling_window(run: Path, study: Path, whiten: bool) -> tuple:
    """(mesh, U (T, 2N) mm, pressure (T,) kPa, meta) of one eval_cycle run's filling window, relative to its first
    frame, its frames whitened in time (``temporal_noise.whitening_in_time``) with ``whiten``."""
    mesh = load_mesh(run / "mesh" / "mesh.npz")
    U = np.load(run / "sample" / "kinematics.npz")["U"]
    phases = json.loads((run / "segment" / "phases.json").read_text())
    meta = json.loads((study / "meta.json").read_text())
    pressure = np.asarray(meta["pressure_kpa"], dtype=np.float64)
    first, last = phases["filling"]
    U, pressure = U[first:last + 1] - U[first], pressure[first:last + 1] - pressure[first]
    if whiten:
        model = ElasticModel.build(mesh, nu=RUN_DEFAULTS["poisson"], density=wall.MYOCARDIUM_DENSITY_KG_MM3)
        problem = pressure_problem(model, U, pressure)
        frames = problem.frames
        M, _ = whitening_in_time(measured_rows(problem)[frames], load_course(problem), frames)
        U, pressure = U.copy(), pressure.copy()
        U[frames], pressure[frames] = M @ U[frames], M @ pressure[frames]
    return mesh, U, pressure, meta


def map_scores(run: Path, mesh, E: np.ndarray, meta: dict) -> dict:
    """``infarct_metrics`` of the element moduli E (Ne,) against the run's infarct mask."""
    mask = np.load(run / "load" / "infarct_mask.npy")
    spacing = meta["pixel_spacing_mm"]
    return infarct_metrics(rasterize_elements(mesh.nodes, mesh.elements, E, mask.shape[-2:], spacing), mask, spacing)


def filling_scores(run: Path, study: Path, method: str, whiten: bool, overrides: dict | None = None) -> dict:
    """The filling window's stiffness auc / ratio of one eval_cycle run (its mesh and sampled motion)."""
    mesh, U, pressure, meta = filling_window(run, study, whiten)
    settings = {key: RUN_DEFAULTS[key] for key in IDENTIFY_KEYS} | {"method": method, "ls_residual": "output"} | (overrides or {})
    return map_scores(run, mesh, wall.identify_wall(mesh, U, pressure, settings).E, meta)


def cycle_runs(work: Path, tracker: str) -> list:
    """The run folders of ``tracker`` under eval_cycle.py's work folder that hold sampled motion, or exit saying so."""
    runs = sorted(p for p in (work / "runs").glob(f"*/{tracker}") if (p / "sample" / "kinematics.npz").exists())
    if not runs:
        raise SystemExit(f"no {tracker} runs under {work / 'runs'}: run scripts/eval_cycle.py first")
    return runs


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--work", default="/tmp/elastomap_eval_cycle", help="eval_cycle.py's work folder")
    parser.add_argument("--tracker", default="velocity", help="which eval_cycle run's motion")
    parser.add_argument("--methods", nargs="+", default=["npfsi", "ls"])
    parser.add_argument("--prior-std", type=float, help="the prior's relative std (default the product's)")
    parser.add_argument("--passes", type=int, help="the filters' passes (default the method's own)")
    args = parser.parse_args()
    work = Path(args.work)
    runs = cycle_runs(work, args.tracker)
    print(f"{'study':<36} {'method':<6} {'as is: auc / ratio':>20} {'whitened: auc / ratio':>22}")
    for run in runs:
        study = work / "studies" / run.parent.name
        for method in args.methods:
            overrides = {k: v for k, v in (("prior_std", args.prior_std), ("passes", args.passes)) if v is not None}
            cells = [filling_scores(run, study, method, whiten, overrides) for whiten in (False, True)]
            print(f"{run.parent.name:<36} {method:<6} " + "".join(
                f"{c['auc']:>13.3f} / {c['ratio']:.2f}" for c in cells), flush=True)


if __name__ == "__main__":
    main()
