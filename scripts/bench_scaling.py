"""Cost of the identifiers against the mesh size on the ``rect`` benchmark.

    python scripts/bench_scaling.py [--h 2 1 0.5 0.25] [--frames 200] [--dense-frames 6] [--dense-max-n 3000]
                                    [--noise gaussian] [--snr 30] [--seed 0]

For every spacing h: the elements, the augmented state n = 2 nf + Ne, and the median seconds per
frame of

* the sparse NPFSI (``npfsi_sparse``, measured regressor) over ``--frames`` frames, with the
  whole run's seconds (filter, then the posterior std from the last factor);
* the dense NPFSI on the same settings (``npfsi_path="dense"``: the dense information form)
  and the EKF (its current implementation, with the model's Newmark motion and tangent),
  each over its first ``--dense-frames`` frames, only where n <= ``--dense-max-n``.

And the seconds of the whole Hermite least squares (``ls`` with ``quadrature="hermite"``: sparse
normal equations above ``ls_sparse.SPARSE_ELEMENTS`` elements, dense below), a batch method.

Then the log-log slope of the sparse NPFSI's seconds per frame against n (least squares over
the spacings run), the sparse NPFSI's median relative element error (the measured regressor
is exact on noise-free data and collapses under noise: errors in variables, see ``npfsi``),
and the peak resident memory of the process (``ru_maxrss``), which the
last (largest) mesh sets: the simulation, the data and the NPFSI together.
Per-frame times are the gaps between the identifiers' progress calls, so each includes the
prediction and the update of one frame.
"""
from __future__ import annotations

import argparse
import dataclasses
import os
import resource
import time

import numpy as np

from elastomap.stages import rect_benchmark as rect  # noqa: E402
from elastomap.stages.identify.ekf import identify_ekf  # noqa: E402
from elastomap.stages.identify.ls import identify_ls  # noqa: E402
from elastomap.stages.identify.npfsi import identify_npfsi  # noqa: E402
from elastomap.stages.identify.problem import IdentificationProblem  # noqa: E402
from elastomap.stages.identify.settings import IdentifierSettings, measurement_noise  # noqa: E402

SPARSE = IdentifierSettings(npfsi_regressor="measured", npfsi_path="sparse")


def first_frames(problem: IdentificationProblem, n: int) -> IdentificationProblem:
    """The same problem on its first n frames."""
    return dataclasses.replace(problem, times=problem.times[:n], U=problem.U[:n], V=problem.V[:n])


def timed_run(identifier, problem, settings):
    """(median seconds per frame, total seconds, result) from the progress calls."""
    stamps = []
    start = time.perf_counter()
    result = identifier(problem, settings, progress=lambda done, total: stamps.append(time.perf_counter()))
    total = time.perf_counter() - start
    gaps = np.diff(stamps)
    return (float(np.median(gaps)) if len(gaps) else float("nan")), total, result


def bench(h: float, frames: int, dense_frames: int, dense_max_n: int, noise: tuple) -> dict:
    data = rect.simulate(h, n_frames=frames)
    U, V = rect.noisy_measurements(data, *noise)
    problem = rect.identification_problem(data, U, V)
    n = 2 * problem.n_free + problem.n_elements
    row = {"h": h, "elements": problem.n_elements, "n": n}
    row["sparse"], row["sparse_total"], result = timed_run(identify_npfsi, problem, SPARSE)
    row["sparse_failed"] = bool(result.diagnostics["diverged"])
    row["error"] = float(np.median(np.abs(result.E / data.E - 1)))
    start = time.perf_counter()
    identify_ls(problem, IdentifierSettings(quadrature="hermite"))
    row["ls"] = time.perf_counter() - start
    if n <= dense_max_n:
        # The noise std of the whole sequence, which the first frames alone cannot estimate.
        noise = measurement_noise(problem, SPARSE)
        short = first_frames(problem, dense_frames + 1)
        dense = dataclasses.replace(SPARSE, npfsi_path="dense", measurement_std=noise)
        row["dense"], _, _ = timed_run(identify_npfsi, short, dense)
        row["ekf"], _, _ = timed_run(identify_ekf, short, IdentifierSettings(measurement_std=noise))
    return row


def slope(ns, seconds) -> float:
    return float(np.polyfit(np.log(ns), np.log(seconds), 1)[0])


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--h", type=float, nargs="+", default=[2.0, 1.0, 0.5, 0.25])
    parser.add_argument("--frames", type=int, default=rect.N_FRAMES, help="frame intervals of the sparse NPFSI run")
    parser.add_argument("--dense-frames", type=int, default=6, help="frames timed for the dense NPFSI and the EKF")
    parser.add_argument("--dense-max-n", type=int, default=3000, help="largest augmented state for the dense ones")
    parser.add_argument("--noise", choices=("none", "gaussian", "poisson"), default="gaussian")
    parser.add_argument("--snr", type=float, default=30.0, metavar="DB")
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args(argv)
    noise = (args.noise, float("inf") if args.noise == "none" else args.snr, args.seed)
    condition = "noise-free" if args.noise == "none" else f"{args.snr:g} dB {args.noise}"
    threads = os.environ.get("OPENBLAS_NUM_THREADS") or os.environ.get("OMP_NUM_THREADS") or "default"
    print(f"{os.cpu_count()} cores, BLAS threads {threads}, load average {os.getloadavg()[0]:.1f}; "
          f"rect {condition}, {args.frames} frames; seconds per frame (median)")
    print(f"{'h':>5}{'elements':>10}{'n':>8}{'sparse NPFSI':>14}{'dense NPFSI':>13}{'ratio':>8}{'EKF':>10}"
          f"{'sparse run (s)':>16}{'median rel err':>16}{'LS Hermite (s)':>16}")
    rows = []
    for h in args.h:
        row = bench(h, args.frames, args.dense_frames, args.dense_max_n, noise)
        rows.append(row)
        dense = f"{row['dense']:>13.4f}{row['dense'] / row['sparse']:>8.0f}" if "dense" in row else f"{'-':>13}{'-':>8}"
        ekf = f"{row['ekf']:>10.3f}" if "ekf" in row else f"{'-':>10}"
        failed = "  (existence failed)" if row["sparse_failed"] else ""
        sparse = f"{row['sparse']:>14.4f}"
        run = f"{row['sparse_total']:>16.1f}{row['error']:>16.2e}{row['ls']:>16.1f}{failed}"
        print(f"{h:>5g}{row['elements']:>10}{row['n']:>8}{sparse}{dense}{ekf}{run}", flush=True)
    if len(rows) > 1:
        print(f"log-log slope of the sparse NPFSI seconds per frame against n: "
              f"{slope([r['n'] for r in rows], [r['sparse'] for r in rows]):.2f}")
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024  # KiB on Linux
    print(f"peak resident memory of the process (largest mesh h = {min(args.h):g}): {peak:.0f} MiB")


if __name__ == "__main__":
    main()
