"""Wall time of ``elastomap batch`` on a cohort of small phantoms with 1 and with 2 local workers.

    python scripts/bench_batch.py [--studies 8] [--workers 1 2] [--root DIR]

Renders ``--studies`` phantoms (72 px at 1.4 mm, 10 frames, one seed each), then runs the whole
cohort once per worker count into a fresh folder (nothing cached), each worker with one BLAS thread,
and prints the wall times (cluster start included) side by side with the speed-up over the first.
On a machine with as many free cores as workers the speed-up approaches the worker count; the
cluster's start (about a second) and the last task's tail keep it below.
"""
from __future__ import annotations

import argparse
import shutil
import sys
import tempfile
import time
from pathlib import Path

from elastomap.pipeline.batch import run_batch  # noqa: E402
from elastomap.pipeline.phantom import make_phantom  # noqa: E402


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--studies", type=int, default=8, help="phantoms in the cohort")
    parser.add_argument("--workers", type=int, nargs="+", default=[1, 2], help="worker counts to compare")
    parser.add_argument("--root", help="folder for the phantoms and the runs (default: a temporary one, removed)")
    args = parser.parse_args(argv)
    root = Path(args.root) if args.root else Path(tempfile.mkdtemp(prefix="bench_batch_"))
    try:
        start = time.perf_counter()
        studies = []
        for seed in range(args.studies):
            studies.append(root / "studies" / f"phantom-{seed}")
            make_phantom(studies[-1], size=72, spacing=1.4, frames=10, seed=seed)
        print(f"{args.studies} phantoms (72 px, 1.4 mm, 10 frames) rendered in {time.perf_counter() - start:.1f} s")
        results = []
        for workers in args.workers:
            out = root / f"cohort-{workers}-workers"
            shutil.rmtree(out, ignore_errors=True)
            start = time.perf_counter()
            rows = run_batch(studies, out, workers=workers, threads_per_worker=1, log=None)
            wall = time.perf_counter() - start
            failed = sum(row["status"] != "ok" for row in rows)
            if failed:
                print(f"{failed} of {len(rows)} studies failed with {workers} worker(s); see {out / 'cohort.csv'}")
                return 1
            results.append((workers, wall, sum(row["seconds"] for row in rows)))
        print(f"{'workers':>8} {'wall (s)':>9} {'task sum (s)':>13} {'speed-up':>9}")
        for workers, wall, busy in results:
            print(f"{workers:>8} {wall:>9.1f} {busy:>13.1f} {results[0][1] / wall:>8.2f}x")
    finally:
        if not args.root:
            shutil.rmtree(root, ignore_errors=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
