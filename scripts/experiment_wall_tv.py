"""Experiment (not in the product): an edge-preserving (TV) prior on the wall's filling window.

    python scripts/experiment_wall_tv.py [--work DIR] [--tracker velocity] [--weights 1 3 10 30 100 300]
                                         [--whiten]

The product's wall prior is Gaussian with a 6 mm kernel (``static.spatial_prior_precision``): it smooths the
infarct's rim, and whitened frames, whose information is honest and smaller, then lose half its contrast
(docs/cycle.md). Here, per cycle phantom of ``scripts/eval_cycle.py`` (its runs must exist), the output-error LS
of the filling window with the ``bench rect`` prior of ``priors.prior_information``: q0 (I / Ne + W L_w) on the
element graph, the TV weights refreshed at each Gauss-Newton step (IRLS), for each W on the grid, its log
evidence on the linearisation at its MAP; at the evidence's W, the TV estimate refitted on its partition
(``priors.partition_weights`` / ``merge_unsupported_regions``, the refit's W by the evidence again). Printed:
auc / ratio of the product's prior (same data), of TV at each W, and of the refit.
"""
from __future__ import annotations

import argparse
from dataclasses import replace
from pathlib import Path

import numpy as np
from experiment_filling_whitening import cycle_runs, map_scores  # the same folder: scripts/
from experiment_wall_prior_evidence import filling_problem

from elastomap.stages.identify import wall
from elastomap.stages.identify.ls_regularised import damped_step
from elastomap.stages.identify.priors import (
    TV_DELTA,
    log_evidence,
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

ITERATIONS = 12


def map_fit(problem, settings, sigma_u: float, prior, theta: np.ndarray) -> tuple[np.ndarray, float]:
    """(the output-error MAP (Ne,) under ``prior(theta) -> Q`` (IRLS: refreshed at every step), its log evidence)."""
    y, r_inv = measured_rows(problem), 1.0 / sigma_u**2
    theta0 = np.full(problem.n_elements, float(settings.theta0))
    bounds = (settings.bounds[0] * settings.theta0, settings.bounds[1] * settings.theta0)
    damping = 1e-3
    for _ in range(ITERATIONS):
        F, g, chi2 = output_misfit(problem, theta, y, r_inv, tangent=True)
        Q = prior(theta).toarray()
        criterion = lambda c: output_misfit(problem, c, y, r_inv, tangent=False)[2] + (c - theta0) @ Q @ (c - theta0)
        candidate, damping = damped_step(F + Q, g - Q @ (theta - theta0), theta, chi2 + (theta - theta0) @ Q @ (theta - theta0),
                                         criterion, damping, bounds, tries=8)
        if candidate is None:
            break
        moved = np.linalg.norm(candidate - theta)
        theta = candidate
        if moved < 1e-4 * np.linalg.norm(theta):
            break
    F, g, chi2 = output_misfit(problem, theta, y, r_inv, tangent=True)
    return theta, log_evidence(F, g, chi2, theta - theta0, prior(theta).toarray())[0]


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
            theta, evidence = map_fit(problem, settings, sigma_u,
                                      lambda t, w=weight: prior_information(mesh, "tv", w, q0, theta=t, delta=delta), theta)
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
            fit, evidence = map_fit(problem, settings, sigma_u,
                                    lambda t, w=w: prior_information(mesh, "smooth", w, q0, edge_weights=kept), tv_theta)
            if refit is None or evidence > refit[1]:
                refit = (w, evidence, fit)
        line(f"refit ({regions.max() + 1} regions)", refit[2], f"TV W={weight:g}, refit W={refit[0]:g}")
        # NPFSI on the refit's graph prior, as the rect benchmark's filters run it.
        Q = prior_information(mesh, "smooth", refit[0], q0, edge_weights=kept).toarray()
        line("NPFSI on the partition", npfsi_with_prior(problem, replace(settings, measurement_std=(sigma_u, 1.0)), Q))


def npfsi_with_prior(problem, settings, Q: np.ndarray) -> np.ndarray:
    """``identify_static("npfsi")`` with its prior information replaced by Q (Ne, Ne) kPa^-2."""
    import elastomap.stages.identify.static as static

    original = static.spatial_prior_precision
    q0 = (settings.prior_std * settings.theta0) ** -2
    static.spatial_prior_precision = lambda centroids, length, **_: Q / q0
    try:
        return identify_static("npfsi", problem, settings).E
    finally:
        static.spatial_prior_precision = original


if __name__ == "__main__":
    main()
