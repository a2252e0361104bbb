"""The pipeline end to end on the sample study and fresh phantoms: infarct scores per method.

    python scripts/eval_pipeline.py [--out DIR] [--json FILE] [--markdown FILE]

Phantoms (besides the committed sample_data/phantom_default, infarct at 45 deg, 80 deg wide):
other infarct positions and widths, a mildly irregular ring, one with real-looking surroundings
(a right ventricle, epicardial fat, coil shading: ``--realistic``), their own seeds (``PHANTOMS``).
For each: all four identifiers on the tracked motion (the normal run), then NPFSI and EKF
with the reference mask and the phantom's true motion (``--use-mask --truth-motion``), which
separates tracking error from identification error. And NPFSI and EKF once more on the tracked
motion with the Gaussian kernel of 6 mm in place of the TV prior (``--wall-prior gaussian``, the default
before it) and without a prior (``prior_length_mm`` 0 too: the paper's independent elements), so that the
prior's effect is printed beside it (issue 8). And LS on the output error
(``--ls-residual output``, method ``ls-output`` here) on the tracked and the true motion. And NPFSI from
the magnitude images alone, with each magnitude-only tracker (motion ``flow`` and ``register``; the
``register`` one needs the [torch] extra), side by side (issue 20: register >= flow on every study).
``--motion`` runs only the named motions (tracked, truth, flow, register).

Targets (issue 5): NPFSI and EKF auc >= 0.90 and ratio within 25 % of ratio_true on the
tracked motion; auc >= 0.97 on the true motion. LS and FSDI are reported as they are.
"""
from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

from elastomap.pipeline.phantom import make_phantom  # noqa: E402
from elastomap.pipeline.run import run_pipeline  # noqa: E402
from elastomap.stages.phantom.anatomy import wall_region  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
# Named by the infarct's wall region in the radiological convention (stages.phantom.anatomy: 0 lateral,
# 90 inferior, 180 septal, 270 anterior); the check below keeps names and angles from drifting apart.
PHANTOMS = {
    "inferoseptal_60": dict(infarct_center_deg=160.0, infarct_width_deg=60.0, seed=11),
    "anterior_100": dict(infarct_center_deg=270.0, infarct_width_deg=100.0, seed=12),
    "anterolateral_70_irregular": dict(infarct_center_deg=-20.0, infarct_width_deg=70.0, shape_irregularity=0.08, seed=13),
    "realistic_inferior_90": dict(infarct_center_deg=110.0, infarct_width_deg=90.0, realistic=True, seed=14),
}
assert all(name.removeprefix("realistic_").startswith(wall_region(p["infarct_center_deg"])) for name, p in PHANTOMS.items())
METHODS = ("npfsi", "ekf", "ls", "fsdi")
TARGET_METHODS = ("npfsi", "ekf")
OUTPUT_LS = "ls-output"  # LS on the output error (--ls-residual output), reported beside the paper's LS
MAGNITUDE_ONLY = ("flow", "register")
# Beside the default TV prior: the Gaussian kernel of 6 mm (the default before it) and none (the paper's independent
# elements), on the tracked motion, NPFSI and EKF.
PRIOR_SUFFIX = {"none": "_no_prior", "6 mm": "_gaussian"}
OTHER_PRIORS = {"6 mm": {"wall_prior": "gaussian"}, "none": {"wall_prior": "gaussian", "prior_length_mm": 0.0}}


def verdict(method: str, motion: str, infarct: dict) -> str:
    if method not in TARGET_METHODS or motion in MAGNITUDE_ONLY:  # issue 5's targets are the velocity tracker's
        return "reported"
    if motion == "truth":
        return "ok" if infarct["auc"] >= 0.97 else "MISSED"
    close = abs(infarct["ratio"] / infarct["ratio_true"] - 1) <= 0.25
    return "ok" if infarct["auc"] >= 0.90 and close else "MISSED"


def runs() -> list[tuple[str, str, str, dict]]:
    """(method label, motion, prior, run options) of every run on one study."""
    truth_motion = {"use_mask": True, "truth_motion": True}
    output_ls = {"method": "ls", "ls_residual": "output"}
    tracked = [(m, "tracked", "tv", {"method": m}) for m in METHODS]
    truth = [(m, "truth", "tv", {"method": m, **truth_motion}) for m in TARGET_METHODS]
    other_priors = [(m, "tracked", prior, {"method": m, **options}) for m in TARGET_METHODS
                    for prior, options in OTHER_PRIORS.items()]
    output = [(OUTPUT_LS, "tracked", "tv", output_ls), (OUTPUT_LS, "truth", "tv", {**output_ls, **truth_motion})]
    magnitude_only = [("npfsi", tracker, "tv", {"method": "npfsi", "tracker": tracker}) for tracker in MAGNITUDE_ONLY]
    return tracked + truth + other_priors + output + magnitude_only


def magnitude_only_comparison(rows: list[dict]) -> list[str]:
    """Per study: NPFSI's auc from the magnitude images with each magnitude-only tracker."""
    lines = []
    for study in dict.fromkeys(r["study"] for r in rows):
        auc = {r["motion"]: r["auc"] for r in rows if r["study"] == study and r["motion"] in MAGNITUDE_ONLY}
        if len(auc) == len(MAGNITUDE_ONLY):
            lines.append(f"{study:<48}" + "  ".join(f"{t} {auc[t]:.3f}" for t in MAGNITUDE_ONLY)
                         + ("" if auc["register"] >= auc["flow"] else "  (register below flow)"))
    return lines


def prior_effect(rows: list[dict]) -> list[str]:
    """Per study and target method: the auc / ratio without a prior, with the Gaussian one and with the TV one."""
    lines = []
    for study in dict.fromkeys(r["study"] for r in rows):
        for method in TARGET_METHODS:
            pick = {r["prior"]: r for r in rows if r["study"] == study and r["method"] == method and r["motion"] == "tracked"}
            if all(prior in pick for prior in ("none", "6 mm", "tv")):
                lines.append(f"{study:<48}{method:<10}" + "  ".join(
                    f"{label} {pick[prior]['auc']:.3f} / {pick[prior]['ratio']:.2f}"
                    for prior, label in (("none", "none"), ("6 mm", "gaussian 6 mm"), ("tv", "tv"))))
    return lines


def markdown_table(rows: list[dict]) -> str:
    """One line per study: auc / ratio (true ratio) for each method, motion and prior."""
    columns = ([(m, "tracked", "tv") for m in METHODS] + [(m, "truth", "tv") for m in TARGET_METHODS]
               + [(m, "tracked", prior) for m in TARGET_METHODS for prior in OTHER_PRIORS]
               + [(OUTPUT_LS, motion, "tv") for motion in ("tracked", "truth")]
               + [("npfsi", tracker, "tv") for tracker in MAGNITUDE_ONLY])
    present = {(r["method"], r["motion"], r["prior"]) for r in rows}
    columns = [c for c in columns if c in present]
    head = "| study | " + " | ".join(f"{m.upper()} {motion}" + ("" if prior == "tv" else f", prior {prior}")
                                     for m, motion, prior in columns) + " |"
    lines = [head, "|---" * (len(columns) + 1) + "|"]
    for study in dict.fromkeys(r["study"] for r in rows):
        cells = []
        for method, motion, prior in columns:
            r = next(r for r in rows if r["study"] == study and r["method"] == method and r["motion"] == motion
                     and r["prior"] == prior)
            cells.append(f"{r['auc']:.3f} / {r['ratio']:.2f}")
        true = next(r["ratio_true"] for r in rows if r["study"] == study)
        lines.append(f"| {study}, true ratio {true:.2f} | " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n\ncells: auc / ratio\n"


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", default="/tmp/elastomap_eval_pipeline", help="work folder")
    parser.add_argument("--json", help="write the rows as JSON")
    parser.add_argument("--markdown", help="write a compact table (auc / ratio per study and method) as Markdown")
    parser.add_argument("--motion", nargs="+", choices=("tracked", "truth", *MAGNITUDE_ONLY),
                        help="only the runs of these motions (default: all)")
    args = parser.parse_args()
    work = Path(args.out)
    studies = {"sample, inferolateral (45 deg, 80 deg)": ROOT / "sample_data" / "phantom_default"}
    for name, params in PHANTOMS.items():
        path = work / "studies" / name
        if not (path / "meta.json").exists():
            make_phantom(path, **params)
        studies[f"{name} ({params['infarct_center_deg']:g} deg, {params['infarct_width_deg']:g} deg, "
                f"seed {params['seed']})"] = path
    rows = []
    header = f"{'study':<48}{'method':<10}{'motion':<8}{'prior':<8}{'auc':>7}{'dice':>7}{'ratio':>7}{'true':>6}{'s':>6}  verdict"
    print(header)
    print("-" * len(header))
    for label, path in studies.items():
        for method, motion, prior, options in runs():
            if args.motion and motion not in args.motion:
                continue
            out = work / "runs" / path.name / (f"{method}_{motion}" + PRIOR_SUFFIX.get(prior, ""))
            start = time.perf_counter()
            run_pipeline(path, out, log=None, **options)
            seconds = time.perf_counter() - start
            report = json.loads((out / "report" / "report.json").read_text())
            infarct = report["infarct"]
            row = {"study": label, "method": method, "motion": motion, "prior": prior, "seconds": seconds, **infarct,
                   "diverged": report["diverged"],
                   "verdict": verdict(method, motion, infarct) if prior == "tv" else "reported"}
            rows.append(row)
            print(f"{label:<48}{method:<10}{motion:<8}{prior:<8}{infarct['auc']:7.3f}{infarct['dice']:7.3f}{infarct['ratio']:7.2f}"
                  f"{infarct['ratio_true']:6.2f}{seconds:6.1f}  {row['verdict']}"
                  + ("  (diverged: " + report["reason"] + ")" if report["diverged"] else ""), flush=True)
    if not args.motion or "tracked" in args.motion:
        print("\nThe spatial prior, auc / ratio: none, the Gaussian kernel of 6 mm, TV (the default), on the tracked motion:")
        print("\n".join(prior_effect(rows)))
    if magnitude_only_comparison(rows):
        print("\nNPFSI from the magnitude images alone, the infarct auc per magnitude-only tracker:")
        print("\n".join(magnitude_only_comparison(rows)))
    missed = [r for r in rows if r["verdict"] == "MISSED"]
    print(f"\n{len(rows) - len(missed)} of {len(rows)} rows ok or reported; {len(missed)} missed the targets")
    if args.json:
        Path(args.json).write_text(json.dumps(rows, indent=2))
    if args.markdown:
        Path(args.markdown).write_text(markdown_table(rows))
    return 1 if missed else 0


if __name__ == "__main__":
    sys.exit(main())
