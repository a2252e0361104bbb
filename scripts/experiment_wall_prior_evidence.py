"""Experiment (not in the product): the wall's prior weight chosen by the evidence, on the filling window.

    python scripts/experiment_wall_prior_evidence.py [--work DIR] [--tracker velocity] [--prior-stds 0.25 0.5 1 2 4]
                                                     [--whiten]

The filling window's stiffness is identified with a fixed prior (``prior_std`` 0.5 of theta0, the Gaussian
kernel of ``prior_length``). Whitened in time (``experiment_filling_whitening.py``) the frames carry their
honest, smaller information and that fixed prior halves the infarct's contrast. Here, per cycle phantom of
``scripts/eval_cycle.py`` (its runs must exist): for each relative prior std on the grid, the dense output-error
LS MAP (``static.identify_static_output_ls``) and its log evidence on the Gauss-Newton linearisation there
(``priors.log_evidence``: MacKay's type-II likelihood of the prior's scale), then NPFSI at the same prior; printed,
auc / ratio of both and the evidence, the evidence's choice marked. The noise level is the product's
(``static.displacement_noise_std`` on the frames fed in).
"""
from __future__ import annotations

import argparse
from dataclasses import replace
from pathlib import Path

import numpy as np
from experiment_filling_whitening import cycle_runs, filling_window, map_scores  # the same folder: scripts/

from elastomap.pipeline.config import RUN_DEFAULTS
from elastomap.pipeline.stage_steps import IDENTIFY_KEYS
from elastomap.stages.fem.assembly import ElasticModel
from elastomap.stages.identify import wall
from elastomap.stages.identify.priors import log_evidence
from elastomap.stages.identify.static import (
    displacement_noise_std,
    gaussian_prior_information,
    identify_static,
    identify_static_output_ls,
    measured_rows,
    output_misfit,
    pressure_problem,
)


def filling_problem(run: Path, study: Path, whiten: bool):
    """(mesh, the StaticProblem of the run's filling window, the run settings, meta) of one eval_cycle run."""
    mesh, U, pressure, meta = filling_window(run, study, whiten)
    settings = {key: RUN_DEFAULTS[key] for key in IDENTIFY_KEYS} | {"ls_residual": "output"}
    model = ElasticModel.build(mesh, nu=settings["poisson"], density=wall.MYOCARDIUM_DENSITY_KG_MM3)
    return mesh, pressure_problem(model, U, pressure), settings, meta


def scores(run: Path, mesh, E: np.ndarray, meta: dict) -> tuple[float, float]:
    metrics = map_scores(run, mesh, E, meta)
    return metrics["auc"], metrics["ratio"]


def evidence_at(problem, settings) -> tuple[np.ndarray, float]:
    """(the output-error LS MAP (Ne,), its log evidence) at ``settings``' prior."""
    result = identify_static_output_ls(problem, settings)
    sigma_u = displacement_noise_std(problem, settings)
    F, g, chi2 = output_misfit(problem, result.E, measured_rows(problem), 1.0 / sigma_u**2, tangent=True)
    Q = gaussian_prior_information(problem, settings)
    return result.E, log_evidence(F, g, chi2, result.E - settings.theta0, Q)[0]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--work", default="/tmp/elastomap_eval_cycle", help="eval_cycle.py's work folder")
    parser.add_argument("--tracker", default="velocity", help="which eval_cycle run's motion")
    parser.add_argument("--prior-stds", type=float, nargs="+", default=[0.25, 0.5, 1.0, 2.0, 4.0])
    parser.add_argument("--whiten", action="store_true", help="the filling frames whitened in time first")
    args = parser.parse_args()
    work = Path(args.work)
    runs = cycle_runs(work, args.tracker)
    print(f"{'study':<36} {'prior std':>9} {'log evidence':>13} {'LS auc / ratio':>16} {'NPFSI auc / ratio':>18}")
    for run in runs:
        mesh, problem, run_settings, meta = filling_problem(run, work / "studies" / run.parent.name, args.whiten)
        base = wall.identifier_settings(run_settings)
        rows = []
        for prior_std in args.prior_stds:
            settings = replace(base, prior_std=prior_std)
            E_ls, evidence = evidence_at(problem, replace(settings, ls_residual="output"))
            E_npfsi = identify_static("npfsi", problem, settings).E
            rows.append((prior_std, evidence, scores(run, mesh, E_ls, meta), scores(run, mesh, E_npfsi, meta)))
        best = max(range(len(rows)), key=lambda i: rows[i][1])
        for i, (prior_std, evidence, (auc_ls, ratio_ls), (auc_f, ratio_f)) in enumerate(rows):
            mark = " <- evidence" if i == best else ""
            print(f"{run.parent.name:<36} {prior_std:9.2f} {evidence:13.1f} {auc_ls:9.3f} / {ratio_ls:.2f} "
                  f"{auc_f:11.3f} / {ratio_f:.2f}{mark}", flush=True)


if __name__ == "__main__":
    main()
