"""Both maps of a heart beat: stiffness (filling) and contractility (systole) on fresh cycle phantoms.

    python scripts/eval_cycle.py [--out DIR] [--workers N] [--markdown FILE] [--json FILE] [--runs RUN ...]

Fresh ED-triggered cycle phantoms (``elastomap phantom --cycle``; seeds the tests do not use): several
infarct positions, widths and stiffness ratios, SNR 15-25 dB, with and without tags, realistic
surroundings, one with a partly contracting infarct. Each runs with the velocity tracker (phase-contrast
magnitude and velocity), magnitude only (``--tracker flow`` and ``--tracker register``) and once with the
phantom's true motion (``--truth-motion``), which separates tracking error from identification error.
The default method (NPFSI) throughout. Printed per study: both maps' auc / ratio against the truth, and the auc of
the model-free baseline, low tracked motion at end-systole (``report.json`` ``infarct_systolic_motion``).

Targets (issue 19): velocity tracker stiffness auc >= 0.95 and contractility auc >= 0.95 on every study,
the stiffness ratio within 20 % of the truth; magnitude only stiffness auc >= 0.85 and contractility
auc >= 0.90 (medians).
"""
from __future__ import annotations

import argparse
import json
import sys
import time
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

import numpy as np

from elastomap.pipeline.phantom import make_phantom
from elastomap.pipeline.run import run_pipeline
from elastomap.stages.phantom.anatomy import wall_region

PHANTOMS = {
    "inferolateral_80_25dB": dict(infarct_center_deg=45.0, infarct_width_deg=80.0, snr_db=25.0, seed=101),
    "anterior_100_20dB": dict(infarct_center_deg=270.0, infarct_width_deg=100.0, snr_db=20.0, seed=102),
    "inferoseptal_60_ratio2_25dB": dict(infarct_center_deg=160.0, infarct_width_deg=60.0, infarct_ratio=2.0,
                                        snr_db=25.0, seed=103),
    "anterolateral_70_tags_20dB": dict(infarct_center_deg=-20.0, infarct_width_deg=70.0, tags=True, snr_db=20.0,
                                       seed=104),
    "inferior_90_realistic_20dB": dict(infarct_center_deg=110.0, infarct_width_deg=90.0, realistic=True, snr_db=20.0,
                                       seed=105),
    "inferolateral_80_hypokinetic_15dB": dict(infarct_center_deg=30.0, infarct_width_deg=80.0,
                                              infarct_contractility=0.3, snr_db=15.0, seed=106),
}
assert all(wall_region(p["infarct_center_deg"]) in name for name, p in PHANTOMS.items())
RUNS = {"velocity": {"tracker": "velocity"}, "flow": {"tracker": "flow"}, "register": {"tracker": "register"},
        "truth": {"tracker": "velocity", "truth_motion": True, "use_mask": True}}


def run_one(job: tuple) -> dict:
    """One (study, run) pair: the phantom (rendered once, by the first job that needs it) and the pipeline."""
    name, run, work = job
    path = work / "studies" / name
    if not (path / "meta.json").exists():
        make_phantom(path, cycle=True, **PHANTOMS[name])
    out = work / "runs" / name / run
    start = time.perf_counter()
    run_pipeline(path, out, log=None, **RUNS[run])
    report = json.loads((out / "report" / "report.json").read_text())
    stiffness = report["infarct"]
    # No contractility map (no contraction seen in the tracked systole): FAILED, as NaN scores.
    active = report.get("infarct_contractility") or {"auc": float("nan"), "ratio": float("nan"), "ratio_true": None}
    return {"study": name, "run": run, "seconds": time.perf_counter() - start,
            "stiffness_auc": stiffness["auc"], "stiffness_ratio": stiffness["ratio"], "ratio_true": stiffness["ratio_true"],
            "contractility_auc": active["auc"], "contractility_ratio": active["ratio"],
            "contractility_ratio_true": active.get("ratio_true"), "frames": report.get("frames"),
            "contractility_skipped": report.get("contractility_skipped"),
            "motion_auc": (report.get("infarct_systolic_motion") or {}).get("auc", float("nan"))}


def verdicts(rows: list[dict]) -> list[str]:
    """The issue's targets against the rows: every study for the velocity tracker, medians for flow."""
    lines = []
    velocity = [r for r in rows if r["run"] == "velocity"]
    for r in velocity:
        ok = (r["stiffness_auc"] >= 0.95 and r["contractility_auc"] >= 0.95
              and abs(r["stiffness_ratio"] / r["ratio_true"] - 1) <= 0.2)
        lines.append(f"velocity {r['study']}: stiffness auc {r['stiffness_auc']:.3f}, ratio {r['stiffness_ratio']:.2f} "
                     f"of {r['ratio_true']:.2f}; contractility auc {r['contractility_auc']:.3f}: {'ok' if ok else 'MISSED'}")
    for tracker in ("flow", "register"):
        magnitude_only = [r for r in rows if r["run"] == tracker]
        if not magnitude_only:
            continue
        s = np.median([r["stiffness_auc"] for r in magnitude_only])
        # No map: the worst score, 0; a NaN median would fail too, as it should.
        c = np.median([np.nan_to_num(r["contractility_auc"], nan=0.0) for r in magnitude_only])
        ok = s >= 0.85 and c >= 0.90
        lines.append(f"{tracker} (magnitude only), medians: stiffness auc {s:.3f} (target 0.85), contractility auc "
                     f"{c:.3f} (target 0.90): {'ok' if ok else 'MISSED'}")
    return lines


def markdown_table(rows: list[dict]) -> str:
    runs = list(RUNS)
    head = ("| study | " + " | ".join(f"{run}: stiffness auc / ratio | {run}: contractility auc / ratio" for run in runs)
            + " | low systolic motion alone: auc (velocity / flow / register) |")
    lines = [head, "|---" * (2 * len(runs) + 2) + "|"]
    for study in PHANTOMS:
        cells = []
        for run in runs:
            r = next(r for r in rows if r["study"] == study and r["run"] == run)
            cells += [f"{r['stiffness_auc']:.3f} / {r['stiffness_ratio']:.2f}",
                      "FAILED (no contraction seen)" if r["contractility_skipped"]
                      else f"{r['contractility_auc']:.3f} / {r['contractility_ratio']:.2f}"]
        motion = [next(r for r in rows if r["study"] == study and r["run"] == run)["motion_auc"]
                  for run in ("velocity", "flow", "register")]
        cells.append(" / ".join(f"{m:.3f}" for m in motion))
        true = next(r for r in rows if r["study"] == study and r["run"] == "truth")
        lines.append(f"| {study} (true {true['ratio_true']:.1f} / {true['contractility_ratio_true']:.1f}) | "
                     + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", default="/tmp/elastomap_eval_cycle", help="work folder (studies and runs are kept)")
    parser.add_argument("--workers", type=int, default=2, help="parallel processes (one study-run each)")
    parser.add_argument("--json", help="write the rows as JSON")
    parser.add_argument("--markdown", help="write the table as Markdown (all runs only)")
    parser.add_argument("--runs", nargs="+", choices=list(RUNS), default=list(RUNS), help="only these runs")
    args = parser.parse_args()
    work = Path(args.out)
    # Each study's velocity run first renders it; the other runs of that study wait for it in a second wave.
    leading = "velocity" if "velocity" in args.runs else args.runs[0]
    first = [(name, leading, work) for name in PHANTOMS]
    rest = [(name, run, work) for name in PHANTOMS for run in args.runs if run != leading]
    header = (f"{'study':<38}{'run':<10}{'stiff auc':>10}{'ratio':>7}{'true':>6}{'contr auc':>10}{'ratio':>7}"
              f"{'|u| auc':>9}{'s':>7}")
    print(header)
    print("-" * len(header))
    rows = []
    with ProcessPoolExecutor(args.workers) as pool:
        for wave in (first, rest):
            for row in pool.map(run_one, wave):
                rows.append(row)
                print(f"{row['study']:<38}{row['run']:<10}{row['stiffness_auc']:10.3f}{row['stiffness_ratio']:7.2f}"
                      f"{row['ratio_true']:6.2f}{row['contractility_auc']:10.3f}{row['contractility_ratio']:7.2f}"
                      f"{row['motion_auc']:9.3f}{row['seconds']:7.1f}", flush=True)
    print()
    lines = verdicts(rows)
    print("\n".join(lines))
    if args.json:
        Path(args.json).write_text(json.dumps(rows, indent=2))
    if args.markdown and set(args.runs) == set(RUNS):
        Path(args.markdown).write_text(markdown_table(rows))
    return 1 if any(line.endswith("MISSED") for line in lines) else 0


if __name__ == "__main__":
    sys.exit(main())
