"""Cost of the ventricle pipeline's identification against the element size.

    python scripts/bench_wall.py [--study sample_data/phantom_default] [--sizes 3 2 1.5 1] [--method npfsi]

For each element size: the elements, the identify stage's seconds and the infarct scores of the
report, on one study (the other stages are shared and reused). The quasi-static identifier's
state is the moduli alone (``stages.identify.static``), so its cost is one sparse factorisation
and one dense (dofs, Ne) tangent per frame and linearisation, and a dense (Ne, Ne) information
update: about O(dofs Ne^2) per frame.
"""
from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

from elastomap.pipeline.run import run_pipeline  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--study", default=str(ROOT / "sample_data" / "phantom_default"))
    parser.add_argument("--sizes", type=float, nargs="+", default=[3.0, 2.0, 1.5, 1.0])
    parser.add_argument("--method", default="npfsi")
    parser.add_argument("--out", default="/tmp/elastomap_bench_wall")
    args = parser.parse_args(argv)
    threads = os.environ.get("OPENBLAS_NUM_THREADS") or os.environ.get("OMP_NUM_THREADS") or "default"
    print(f"{os.cpu_count()} cores, BLAS threads {threads}, load average {os.getloadavg()[0]:.1f}; "
          f"{Path(args.study).name}, {args.method}")
    print(f"{'size (mm)':>10}{'elements':>10}{'identify (s)':>14}{'auc':>8}{'ratio':>8}")
    for size in args.sizes:
        out = Path(args.out) / f"size_{size:g}"
        start = time.perf_counter()
        run_pipeline(args.study, out, log=None, method=args.method, element_size_mm=size)
        total = time.perf_counter() - start
        report = json.loads((out / "report" / "report.json").read_text())
        infarct = report.get("infarct", {})
        print(f"{size:>10g}{report['n_elements']:>10}{report['stages']['identify']:>14.1f}"
              f"{infarct.get('auc', float('nan')):>8.3f}{infarct.get('ratio', float('nan')):>8.2f}"
              f"   (whole run {total:.1f} s)", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
