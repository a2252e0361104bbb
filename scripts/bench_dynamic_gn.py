"""The ``rect`` benchmark's TV-prior identification at scale: the matrix-free path beside the dense one, in one run.

    python scripts/bench_dynamic_gn.py [--h 2 1 0.5] [--dense-max-elements 224] [--method npfsi]
                                       [--noise gaussian] [--snr 30] [--seed 0]

For every spacing h, the command a user types, ``elastomap bench rect --method M --prior tv``, run in a fresh
process so that its peak memory is its own: the matrix-free path (``ls_matrix_free``: the level, W by the
evidence along the W path, TV, the partition's refit; what ``identify`` runs above
``MATRIX_FREE_ABOVE`` elements) and, up to ``--dense-max-elements``, the dense path as it was before it
(the filter with its prior chosen by the dense output-error LS). Printed per run: elements, wall seconds,
peak resident memory, each region's mean and RMSE (kPa, truth 75 / 105 / 45), the TV weight, the partition's
regions and the outer conjugate-gradient iterations of the final solve; then the fitted log-log slope of the
matrix-free time against elements. One BLAS thread per run (the 2-core box runs one at a time).
"""
from __future__ import annotations

import os

for _name in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_name, "1")

import argparse  # noqa: E402
import multiprocessing  # noqa: E402
import resource  # noqa: E402
import time  # noqa: E402

import numpy as np  # noqa: E402


def one_run(h: float, method: str, noise: str, snr: float, seed: int, path: str, queue) -> None:
    from elastomap.pipeline.bench import run_rect
    from elastomap.stages.identify import ls_matrix_free

    ls_matrix_free.MATRIX_FREE_ABOVE = 0 if path == "matrix-free" else 10**9
    start = time.perf_counter()
    record, _ = run_rect(method, noise, snr, seed, h=h, prior="tv")
    seconds = time.perf_counter() - start
    peak_mb = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0
    queue.put((record, seconds, peak_mb))


def measured(h: float, path: str, args) -> tuple[dict, float, float]:
    context = multiprocessing.get_context("spawn")
    queue = context.Queue()
    process = context.Process(target=one_run, args=(h, args.method, args.noise, args.snr, args.seed, path, queue))
    process.start()
    result = queue.get()
    process.join()
    return result


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--h", type=float, nargs="+", default=[2.0, 1.0, 0.5])
    parser.add_argument("--dense-max-elements", type=int, default=224)
    parser.add_argument("--method", default="npfsi", choices=["ls", "ekf", "npfsi"])
    parser.add_argument("--noise", default="gaussian")
    parser.add_argument("--snr", type=float, default=30.0)
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args(argv)
    from elastomap.stages import rect_benchmark as rect

    print(f"{args.method} --prior tv, {args.noise} {args.snr:g} dB, seed {args.seed}; one BLAS thread per run")
    print(f"{'h':>5} {'Ne':>6} {'path':>12} {'seconds':>8} {'peak MB':>8}  {'normal':>13} {'hard':>13} {'soft':>13}"
          f"  {'W (TV)':>7} {'regions':>7}  final CG")
    times = []
    for h in args.h:
        n_elements = rect.rect_mesh(h).n_elements
        paths = ["matrix-free"] + (["dense"] if n_elements <= args.dense_max_elements else [])
        for path in paths:
            record, seconds, peak = measured(h, path, args)
            d = record["diagnostics"]
            cells = "  ".join(f"{r['mean']:6.2f} {r['rmse']:5.2f}" for r in record["regions"].values())
            weight = d.get("tv_prior_weight", d.get("prior_weight", float("nan")))
            print(f"{h:5g} {n_elements:6d} {path:>12} {seconds:8.1f} {peak:8.0f}  {cells}  {weight:7.3g} "
                  f"{d.get('partition_regions', '-')!s:>7}  {d.get('cg_iterations', '-')}", flush=True)
            if path == "matrix-free":
                times.append((n_elements, seconds))
    if len(times) > 1:
        n, t = np.log(np.array(times)).T
        print(f"matrix-free: log-log slope of time against elements {np.polyfit(n, t, 1)[0]:.2f}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
