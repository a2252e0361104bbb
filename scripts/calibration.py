"""Calibration of the reported std on the ``rect`` benchmark over noise seeds.

    python scripts/calibration.py [--seeds 20] [--noise gaussian] [--snr 30] [--prior tv] [--no-tv-refit]
                                  [--methods ls,npfsi] [--h 2] [--workers 2] [--out results/calibration]

For each seed, the methods as ``elastomap bench rect --prior`` runs them (``run_rect_methods``: the
output-error LS's W from its evidence and, with TV, its partition refit, shared by the filters; start at
rest, the prior's companions). ``--no-tv-refit``: the TV estimate itself. Coverage: the fraction of elements whose error lies within
+-2 reported std (``priors.error_std``: the rms error, spread plus estimated bias; 0.954
for a calibrated Gaussian error), per seed and pooled over the
seeds; also the rms of error / std (1 when calibrated). Writes calibration.json and prints
the table.
"""
from __future__ import annotations

import argparse
import json
import os
import time
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path


def run_seed(args):
    seed, methods, noise, snr, h, prior, tv_refit = args
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    import numpy as np

    from elastomap.pipeline.bench import run_rect_methods
    from elastomap.stages import rect_benchmark as rect

    truth = rect.true_modulus(rect.rect_mesh(h))
    out = {}
    runs = run_rect_methods(methods, noise, snr, seed, h=h, prior=prior, initial_state="rest", ls_residual="output",
                            tv_refit=tv_refit)
    for method, (record, history) in zip(methods, runs):
        error = history[-1] - truth
        z = error / np.asarray(record["std"])
        out[method] = {
            "coverage": float(np.mean(np.abs(z) <= 2)),
            "z_rms": float(np.sqrt(np.mean(z**2))),
            "median_std": float(np.median(record["std"])),
            "median_abs_error": float(np.median(np.abs(error))),
            "rmse": {name: r["rmse"] for name, r in record["regions"].items()},
            "prior_weight": record["options"]["prior_weight"],
            "seconds": record["seconds"],
            "n_elements": len(truth),
            "within": int(np.count_nonzero(np.abs(z) <= 2)),
        }
    return seed, out


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--seeds", type=int, default=20)
    parser.add_argument("--noise", default="gaussian", choices=("gaussian", "poisson"))
    parser.add_argument("--snr", type=float, default=30.0)
    parser.add_argument("--prior", default="tv", choices=("smooth", "tv"))
    parser.add_argument("--methods", default="ls,npfsi", help="comma-separated, of ls, ekf, npfsi")
    parser.add_argument("--h", type=float, default=2.0)
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--no-tv-refit", dest="tv_refit", action="store_false",
                        help="the TV estimate itself, not its partition refit (the default)")
    parser.add_argument("--out", default="results/calibration")
    args = parser.parse_args(argv)
    methods = [m for m in args.methods.split(",") if m]
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    os.environ["OMP_NUM_THREADS"] = "1"
    start = time.perf_counter()
    results = {}
    jobs = [(seed, methods, args.noise, args.snr, args.h, args.prior, args.tv_refit) for seed in range(args.seeds)]
    with ProcessPoolExecutor(max_workers=args.workers) as pool:
        for seed, per_method in pool.map(run_seed, jobs):
            results[seed] = per_method
            print(f"  seed {seed:2d}: " + "  ".join(
                f"{m} {r['coverage']:.1%} (z rms {r['z_rms']:.2f}, W {r['prior_weight']:g})" for m, r in per_method.items()),
                flush=True)
    lines = [f"Coverage of +-2 std (the rms error estimate of priors.error_std), {args.noise} {args.snr:g} dB, prior {args.prior}, h = {args.h:g}, "
             f"{args.seeds} seeds (target 90-98 %):", ""]
    summary = {}
    for m in methods:
        rows = [results[s][m] for s in sorted(results)]
        pooled = sum(r["within"] for r in rows) / sum(r["n_elements"] for r in rows)
        cover = [r["coverage"] for r in rows]
        summary[m] = {"pooled_coverage": pooled, "min_seed_coverage": min(cover), "max_seed_coverage": max(cover),
                      "median_z_rms": sorted(r["z_rms"] for r in rows)[len(rows) // 2]}
        lines.append(f"{m.upper():6s} pooled {pooled:.1%}, per seed {min(cover):.1%} .. {max(cover):.1%}, "
                     f"median z rms {summary[m]['median_z_rms']:.2f}")
    elapsed = time.perf_counter() - start
    lines.append(f"\ntotal {elapsed:.0f} s with {args.workers} workers")
    (out / "calibration.json").write_text(json.dumps({"settings": vars(args), "summary": summary,
                                                      "seeds": results, "seconds": elapsed}, indent=2))
    print("\n".join(lines))


if __name__ == "__main__":
    main()
