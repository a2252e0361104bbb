"""The spatial prior's results over noise draws and starts: every cell, and the worst case.

    python scripts/robustness_sweep.py [--seeds 10 | --seed-list 0 7] [--theta0 75 35 95] [--noise gaussian poisson]
                                       [--snr 20 30] [--methods npfsi ekf] [--h 2] [--prior tv]
                                       [--workers 2] [--out docs/figures/robustness_cells]

For each noise draw (seed), initial modulus theta0, noise kind and SNR each method runs exactly as
``elastomap bench rect --prior tv`` runs it (the data's level, the W path of the output-error LS,
the filter with that W and the LS estimate's TV weights). The prior's companions are the defaults
(start at rest, process_std 0.01, the filters linearised about the model's motion). The level and W are computed once per condition for all methods.
From the other starts the level is computed and, where it is bit-identical to the first start's (it
is whenever the bounds around both starts hold it: its grid is fixed in kPa), the first start's
cells are reused, since all after the level is a function of the data and the level. Each cell is
saved as JSON under ``--out`` as it finishes, so a rerun resumes. Targets (issue 16), on the worst cell, not the median: never
FAILED, every region mean within 2 % of the truth, region RMSE <= 3 kPa at 30 dB and <= 5 kPa at 20 dB.
"""
from __future__ import annotations

import os

# One BLAS thread per worker process, set before numpy is imported here or in the workers.
for _name in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_name, "1")

import argparse  # noqa: E402
import json  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402
from concurrent.futures import ProcessPoolExecutor, as_completed  # noqa: E402
from pathlib import Path  # noqa: E402

RMSE_TARGET_KPA = {20.0: 5.0, 30.0: 3.0}
MEAN_TARGET = 0.02


def cell_name(seed, theta0, noise, snr, method=None) -> str:
    return f"s{seed}_t{theta0:g}_{noise}_{snr:g}" + (f"_{method}" if method else "")


def run_condition(seed: int, theta0: float, noise: str, snr: float, methods: tuple, h: float, prior: str,
                  out: str, reference_theta0: float) -> list[dict]:
    """Each method exactly as ``elastomap bench rect --prior PRIOR`` runs it: the data's level, the W path
    of the output-error LS and its estimate (the filters' first-pass TV weights), the filter; the level
    and W computed once for all methods (``run_rect_methods``: the same numbers as alone).

    From another theta0 than ``reference_theta0`` only the level is computed first: everything after it is
    a function of the data and the level (the prior is centred there, its range and scale are relative
    to it), so where the level equals the reference cell's to the last bit that cell's result is this
    one's, and it is reused (marked ``same_as``); otherwise the methods run."""
    from elastomap.pipeline.bench import run_rect_methods

    out = Path(out)
    paths = {method: out / (cell_name(seed, theta0, noise, snr, method) + ".json") for method in methods}
    if all(path.exists() for path in paths.values()):
        return [json.loads(path.read_text()) for path in paths.values()]
    records = None
    if theta0 != reference_theta0:
        records = reuse_reference(seed, theta0, noise, snr, methods, h, prior, out, reference_theta0)
    if records is None:
        records = [record for record, _ in run_rect_methods(methods, noise, snr, seed, h=h, theta0=theta0, prior=prior)]
    for record, path in zip(records, paths.values()):
        path.write_text(json.dumps(record, indent=2, default=float))
    return records


def reuse_reference(seed, theta0, noise, snr, methods, h, prior, out: Path, reference_theta0) -> list[dict] | None:
    """The reference start's records with theta0 replaced, if the data's level from theta0 is bit-identical
    to theirs; None otherwise (or while the reference cells are missing)."""
    from elastomap.stages import rect_benchmark as rect
    from elastomap.stages.identify import IdentifierSettings
    from elastomap.stages.identify.ls_regularised import data_level

    references = [out / (cell_name(seed, reference_theta0, noise, snr, method) + ".json") for method in methods]
    if not all(path.exists() for path in references):
        return None
    records = [json.loads(path.read_text()) for path in references]
    data = rect.simulate(h)
    problem = rect.identification_problem(data, *rect.noisy_measurements(data, noise, snr, seed))
    start = time.perf_counter()
    level = data_level(problem, IdentifierSettings(theta0=theta0, prior=prior))
    if any(record.get("level_kpa") != level for record in records):
        return None
    return [dict(record, theta0=theta0, same_as=cell_name(seed, reference_theta0, noise, snr, record["method"]),
                 level_seconds=time.perf_counter() - start) for record in records]


def verdict(record: dict) -> tuple[str, float, float]:
    """("ok" | "MISS" | "FAILED", worst |mean / true - 1|, worst region RMSE kPa)."""
    regions = record["regions"].values()
    bias = max(abs(r["mean"] / r["true"] - 1) for r in regions)
    rmse = max(r["rmse"] for r in regions)
    if record["failed"]:
        return "FAILED", bias, rmse
    ok = bias <= MEAN_TARGET and rmse <= RMSE_TARGET_KPA.get(record["snr_db"], 3.0)
    return ("ok" if ok else "MISS"), bias, rmse


def line(record: dict) -> str:
    status, bias, rmse = verdict(record)
    regions = " ".join(f"{name} {r['mean']:6.1f}/{r['rmse']:5.2f}" for name, r in record["regions"].items())
    warnings = record["diagnostics"].get("prior_weight_warnings") or []
    return (f"seed {record['seed']:>2} theta0 {record['theta0']:>4g} {record['noise']:<8} {record['snr_db']:>3g} dB "
            f"{record['method']:<6} W {record['options']['prior_weight']:>7.3g}  {regions}  bias {100 * bias:4.1f} % "
            f"{status}" + (f"  [{'; '.join(warnings)}]" if warnings else "")
            + (f"  (level bit-identical to {record['same_as']}'s)" if "same_as" in record else ""))


def markdown_table(records: list[dict]) -> str:
    """The cells as a Markdown table, in the order of (theta0, SNR, noise, seed, method)."""
    rows = ["| seed | theta0 | noise | method | W | normal | hard | soft | worst bias | verdict |",
            "|---|---|---|---|---|---|---|---|---|---|"]
    order = {"npfsi": 0, "ekf": 1}
    for r in sorted(records, key=lambda r: (r["theta0"] != 75, r["theta0"], r["snr_db"], r["noise"], r["seed"],
                                            order.get(r["method"], 2))):
        status, bias, _ = verdict(r)
        regions = " | ".join(f"{v['mean']:.1f} / {v['rmse']:.2f}" for v in r["regions"].values())
        rows.append(f"| {r['seed']} | {r['theta0']:g} | {r['snr_db']:g} dB {r['noise']} | {r['method'].upper()} | "
                    f"{r['options']['prior_weight']:.3g} | {regions} | {100 * bias:.1f} % | {status} |")
    return "\n".join(rows)


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seeds", type=int, default=10, help="noise draws 0 .. N-1")
    parser.add_argument("--seed-list", type=int, nargs="+", help="these noise draws instead of --seeds")
    parser.add_argument("--theta0", type=float, nargs="+", default=[75.0, 35.0, 95.0])
    parser.add_argument("--noise", nargs="+", default=["gaussian", "poisson"])
    parser.add_argument("--snr", type=float, nargs="+", default=[20.0, 30.0])
    parser.add_argument("--methods", nargs="+", default=["npfsi", "ekf"])
    parser.add_argument("--h", type=float, default=2.0)
    parser.add_argument("--prior", default="tv", choices=("smooth", "tv"))
    parser.add_argument("--workers", type=int, default=os.cpu_count())
    # The cells are committed (9 kB each): the sweep takes hours, and any clone resumes where it stopped.
    parser.add_argument("--out", default="docs/figures/robustness_cells")
    parser.add_argument("--cached-only", action="store_true",
                        help="report the cells already under --out and run nothing (a sweep still running)")
    parser.add_argument("--markdown", action="store_true", help="also print the cells as a Markdown table")
    args = parser.parse_args()
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    seeds = args.seed_list if args.seed_list else range(args.seeds)
    # The start outermost: every noise condition at the first theta0, the reference of the others, comes first.
    conditions = [(seed, theta0, noise, snr) for theta0 in args.theta0 for snr in args.snr for noise in args.noise
                  for seed in seeds]
    if args.cached_only:
        conditions = [c for c in conditions
                      if all((out / (cell_name(*c, method) + ".json")).exists() for method in args.methods)]
    print(f"{len(conditions)} conditions x {len(args.methods)} methods at h = {args.h:g}, prior {args.prior}, "
          f"{args.workers} workers; cells in {out}", flush=True)
    records = []
    start = time.perf_counter()
    with ProcessPoolExecutor(max_workers=args.workers) as pool:
        futures = [pool.submit(run_condition, *c, tuple(args.methods), args.h, args.prior, str(out), args.theta0[0])
                   for c in conditions]
        for done, future in enumerate(as_completed(futures), start=1):
            for record in future.result():
                records.append(record)
                print(line(record), flush=True)
            print(f"  [{done}/{len(conditions)} conditions, {time.perf_counter() - start:.0f} s]", flush=True)
    if args.markdown:
        print(markdown_table(records))
    print("\nworst case per method and SNR (over seeds, starts and noise kinds):")
    exit_code = 0
    for method in args.methods:
        for snr in args.snr:
            cells = [r for r in records if r["method"] == method and r["snr_db"] == snr]
            if not cells:
                continue
            verdicts = [verdict(r) for r in cells]
            failed = sum(v[0] == "FAILED" for v in verdicts)
            worst_bias = max(v[1] for v in verdicts)
            worst_rmse = max(v[2] for v in verdicts)
            target = RMSE_TARGET_KPA.get(snr, 3.0)
            met = failed == 0 and worst_bias <= MEAN_TARGET and worst_rmse <= target
            exit_code |= not met
            print(f"  {method:<6} {snr:>3g} dB: {len(cells)} cells, {failed} FAILED, worst mean bias {100 * worst_bias:.1f} % "
                  f"(target 2 %), worst region RMSE {worst_rmse:.2f} kPa (target {target:g}): "
                  f"{'met' if met else 'NOT met'}")
    print_versus_paper(records)
    return exit_code


def print_versus_paper(records: list[dict]) -> None:
    """Per method and condition, the worst region RMSE over the sweep's cells beside the paper's Table 1
    RMSE (sqrt(bias^2 + std^2) of its mean +- std): the claim "Table 1 beaten" in the worst case."""
    from elastomap.stages.rect_benchmark import PAPER_CONDITIONS, PAPER_TABLE1, paper_rmse

    print("\nworst region RMSE (kPa; normal / hard / soft) against the paper's Table 1 RMSE:")
    beaten = total = 0
    for method in sorted({r["method"] for r in records}):
        for noise, snr in PAPER_CONDITIONS:
            cells = [r for r in records if r["method"] == method and r["noise"] == noise and r["snr_db"] == snr]
            paper = PAPER_TABLE1.get(method, [None] * len(PAPER_CONDITIONS))[PAPER_CONDITIONS.index((noise, snr))]
            if not cells or paper is None:
                continue
            worst = [max(r["regions"][name]["rmse"] for r in cells) for name in cells[0]["regions"]]
            theirs = paper_rmse(paper)
            wins = [a < b for a, b in zip(worst, theirs)]
            beaten, total = beaten + sum(wins), total + len(wins)
            print(f"  {method:<6} {snr:>3g} dB {noise:<8} ({len(cells)} cells): "
                  + " / ".join(f"{a:.2f}" for a in worst) + "  paper " + " / ".join(f"{b:.2f}" for b in theirs)
                  + "  " + " ".join("beaten" if w else "NOT beaten" for w in wins))
    print(f"  {beaten} of {total} region cells beaten in the worst case")


if __name__ == "__main__":
    sys.exit(main())
