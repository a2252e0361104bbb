"""Experiment (not in the product): an edge-preserving (TV) prior on the wall's filling window.

    python scripts/experiment_wall_tv.py [--work DIR] [--tracker velocity] [--weights 1 3 10 30 100 300]
                                         [--whiten]

What led to the product's TV prior (``stages/identify/wall_prior.py``). The Gaussian kernel of 6 mm
(``static.spatial_prior_precision``, ``--wall-prior gaussian``) smooths the infarct's rim, and whitened
frames, whose information is honest and smaller, then lose half its contrast (docs/cycle.md). Here, per
cycle phantom of ``scripts/eval_cycle.py`` (its runs must exist), the output-error LS of the filling window
with the ``bench rect`` prior of ``priors.prior_information``: q0 (I / Ne + W L_w) on the element graph, the
TV weights refreshed at each Gauss-Newton step (IRLS), for each W on the grid, with its log evidence on the
linearisation at its MAP; at the evidence's W, the TV estimate refitted on its partition
(``priors.partition_weights`` / ``merge_unsupported_regions``, the refit's W by the evidence again), and
NPFSI on that partition's prior. Printed: auc / ratio of the Gaussian kernel's NPFSI (same data), of TV at
each W, and of the refit. (The product's TV path, ``wall_prior.choose_tv_prior``, walks its own W path.)
"""
from __future__ import annotations

import argparse
from dataclasses import replace
from pathlib import Path

import numpy as np
from experiment_filling_whitening import cycle_runs, map_scores  # the same folder: scripts/
from experiment_wall_prior_evidence import filling_problem

from elastomap.stages.identify import wall
from elastomap.stages.identify.priors import (
    TV_DELTA,
    merge_unsupported_regions,
    neighbour_pairs,
    partition_regions,
    partition_weights,
    prior_information,
)
from elastomap.stages.identify.static import (
    MISFIT_LIMIT,
    displacement_noise_std,
    identify_static,
    measured_rows,
    output_misfit,
    rms_misfit,
)
from elastomap.stages.identify.wall_prior import output_map, tv_map

ITERATIONS = 12  # Gauss-Newton steps per MAP (the product's final solve: TV_ITERATIONS)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--work", default="/tmp/elastomap_eval_cycle", help="eval_cycle.py's work folder")
    parser.add_argument("--tracker", default="velocity", help="which eval_cycle run's motion")
    parser.add_argument("--weights", type=float, nargs="+", default=[1.0, 3.0, 10.0, 30.0, 100.0, 300.0])
    parser.add_argument("--whiten", action="store_true", help="the filling frames whitened in time first")
    args = parser.parse_args()
    work = Path(args.work)
    for run in cycle_runs(work, args.tracker):
        mesh, problem, run_settings, meta = filling_problem(run, work / "studies" / run.parent.name, args.whiten)
        settings = wall.identifier_settings(run_settings)
        product = identify_static("npfsi", problem, settings).E
        sigma_u = displacement_noise_std(problem, settings)
        misfit = rms_misfit(problem, product)
        if misfit > MISFIT_LIMIT * sigma_u:
            sigma_u = misfit  # the product's discrepancy refit
        name = run.parent.name
        line = lambda label, E, extra="": print(f"{name:<36} {label:<22} auc {map_scores(run, mesh, E, meta)['auc']:.3f} "
                                                f"ratio {map_scores(run, mesh, E, meta)['ratio']:.2f} {extra}", flush=True)
        line("product NPFSI", product, f"(noise {sigma_u:.4f} mm)")
        q0 = (settings.prior_std * settings.theta0) ** -2
        delta = TV_DELTA * settings.theta0
        best = None
        theta = np.full(problem.n_elements, float(settings.theta0))
        for weight in sorted(args.weights, reverse=True):  # strong to weak, each warm-started from the last
            fit = tv_map(problem, settings, sigma_u, weight, theta, iterations=ITERATIONS, tolerance=1e-4)
            theta, evidence = fit.theta, fit.log_evidence
            line(f"TV W={weight:g}", theta, f"log evidence {evidence:.1f}")
            if best is None or evidence > best[1]:
                best = (weight, evidence, theta.copy())
        weight, _, tv_theta = best
        pairs = neighbour_pairs(mesh)
        cut = partition_weights(tv_theta, pairs, delta)
        y, r_inv = measured_rows(problem), 1.0 / sigma_u**2
        F, g, _ = output_misfit(problem, tv_theta, y, r_inv, tangent=True)
        regions = partition_regions(cut, pairs, problem.n_elements)
        regions = merge_unsupported_regions(regions, pairs, tv_theta, F, g, y.size)
        kept = (regions[pairs[:, 0]] == regions[pairs[:, 1]]).astype(float)
        refit = None
        for w in sorted(args.weights + [1000.0, 3000.0], reverse=True):
            Q = prior_information(mesh, "smooth", w, q0, edge_weights=kept).toarray()
            fit = output_map(problem, settings, sigma_u, lambda t, Q=Q: Q, tv_theta, iterations=ITERATIONS, tolerance=1e-4)
            if refit is None or fit.log_evidence > refit[1]:
                refit = (w, fit.log_evidence, fit.theta)
        line(f"refit ({regions.max() + 1} regions)", refit[2], f"TV W={weight:g}, refit W={refit[0]:g}")
        # NPFSI on the refit's graph prior, linearised about the refit, as the product's filters run under the TV prior.
        Q = prior_information(mesh, "smooth", refit[0], q0, edge_weights=kept).toarray()
        npfsi = identify_static("npfsi", problem, replace(settings, measurement_std=(sigma_u, 1.0)), prior_information=Q,
                                reference=refit[2]).E
        line("NPFSI on the partition", npfsi)


if __name__ == "__main__":
    main()
