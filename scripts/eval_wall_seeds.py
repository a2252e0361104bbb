"""The ventricle's default priors (``--prior-length-mm 6``, ``--model-error 0.03``) on fresh phantoms.

    python scripts/eval_wall_seeds.py [--seeds 10] [--first-seed 100] [--methods npfsi ekf] [--out DIR]

Each seed draws its own phantom: the infarct's centre uniform over the circle, its width 60-100
degrees, image noise of that seed (``elastomap phantom``'s other settings at their defaults), then
``elastomap run`` with the default settings only (tracked motion). Prints every run and the worst
case; the targets are the pipeline's (issue 5): auc >= 0.90 and the ratio within 25 % of the truth.
"""
from __future__ import annotations

import argparse
import json
import sys
import tempfile
from pathlib import Path

import numpy as np

from elastomap.pipeline.phantom import make_phantom  # noqa: E402
from elastomap.pipeline.run import run_pipeline  # noqa: E402
from elastomap.stages.phantom.anatomy import wall_region  # noqa: E402


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seeds", type=int, default=10)
    parser.add_argument("--first-seed", type=int, default=100, help="seeds the tests and other scripts do not use")
    parser.add_argument("--methods", nargs="+", default=["npfsi", "ekf"])
    parser.add_argument("--out", default=None, help="work folder (default: a temporary one)")
    args = parser.parse_args()
    work = Path(args.out or tempfile.mkdtemp(prefix="elastomap-wall-seeds-"))
    rows = []
    print(f"{'seed':>5} {'infarct':<30}{'method':<7}{'auc':>7}{'ratio':>7}{'true':>6}  verdict")
    for seed in range(args.first_seed, args.first_seed + args.seeds):
        rng = np.random.default_rng(seed)
        center, width = float(rng.uniform(0, 360)), float(rng.uniform(60, 100))
        study = work / f"phantom_{seed}"
        make_phantom(study, infarct_center_deg=center, infarct_width_deg=width, seed=seed, force=True)
        for method in args.methods:
            out = work / f"run_{seed}_{method}"
            run_pipeline(study, out, log=None, method=method)
            infarct = json.loads((out / "report" / "report.json").read_text())["infarct"]
            ok = infarct["auc"] >= 0.90 and abs(infarct["ratio"] / infarct["ratio_true"] - 1) <= 0.25
            rows.append({"seed": seed, "center_deg": center, "width_deg": width, "method": method, **infarct, "ok": ok})
            label = f"{wall_region(center)} {center:.0f} deg, {width:.0f} wide"
            print(f"{seed:>5} {label:<30}{method:<7}{infarct['auc']:7.3f}{infarct['ratio']:7.2f}"
                  f"{infarct['ratio_true']:6.2f}  {'ok' if ok else 'MISSED'}", flush=True)
    print("\nworst case per method:")
    for method in args.methods:
        mine = [r for r in rows if r["method"] == method]
        worst_auc = min(r["auc"] for r in mine)
        worst_ratio = max(abs(r["ratio"] / r["ratio_true"] - 1) for r in mine)
        print(f"  {method}: {sum(r['ok'] for r in mine)} of {len(mine)} ok; lowest auc {worst_auc:.3f}, "
              f"largest ratio error {100 * worst_ratio:.0f} %")
    (work / "wall_seeds.json").write_text(json.dumps(rows, indent=2))
    return 0 if all(r["ok"] for r in rows) else 1


if __name__ == "__main__":
    sys.exit(main())
