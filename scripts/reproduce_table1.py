"""Reproduce the paper's Table 1 and the analogues of its Figs. 3-5 on the ``rect`` benchmark.

    python scripts/reproduce_table1.py [--out results/table1] [--h 2] [--seed 0] [--workers 2]

Writes table1.md, table1.json, fig3_convergence.png, fig4_initial_modulus.png and
fig5_noise_types.png, and prints the table. Cells run in parallel worker processes (one
BLAS thread each).
"""
from __future__ import annotations

import argparse
import json
import os
import sys
import time
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

CONDITIONS = [("none", None), ("gaussian", 20.0), ("gaussian", 30.0), ("poisson", 20.0), ("poisson", 30.0)]
METHODS = ["ls", "ekf", "fsdi", "npfsi"]
THETA0_SWEEP = [35.0, 65.0, 95.0]
PAPER = {  # the paper's Table 1: (normal, hard, soft) mean, std per condition; None = FAILED
    "ls": [((75.0, 0.0), (105.0, 0.0), (45.0, 0.0)), None, ((74.9, 2.9), (106.2, 9.1), (45.3, 3.2)), None, ((75.1, 3.6), (104.8, 7.9), (44.9, 2.8))],
    "ekf": [((74.9, 1.7), (105.2, 1.0), (46.0, 1.8)), ((76.0, 5.5), (101.8, 10.1), (46.0, 3.8)), ((76.6, 3.0), (104.2, 3.8), (47.1, 3.4)), ((77.1, 6.6), (100.6, 23.0), (50.1, 5.7)), ((75.0, 3.6), (103.8, 9.9), (47.9, 3.8))],
    "fsdi": [((75.0, 0.0), (105.0, 0.0), (45.0, 0.0)), None, ((74.8, 5.0), (106.4, 9.4), (45.4, 5.7)), None, ((75.1, 3.0), (104.7, 5.8), (44.9, 1.3))],
    "npfsi": [((74.8, 1.5), (104.1, 1.2), (46.3, 2.1)), ((73.3, 8.4), (100.9, 24.0), (47.0, 5.9)), ((73.8, 3.4), (102.6, 9.1), (44.9, 2.7)), ((74.8, 7.2), (100.1, 15.7), (45.2, 4.6)), ((73.9, 3.1), (102.3, 7.2), (44.8, 2.5))],
}


def run_cell(args):
    method, noise, snr, seed, h, theta0 = args
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    from pipeline.bench import run_rect

    record, history = run_rect(method, noise, snr if snr is not None else float("inf"), seed, h=h, theta0=theta0)
    return record, history


def run_crb(args):
    noise, snr, h = args
    from pipeline.bench import crb_by_region
    from stages import rect_benchmark as rect

    return crb_by_region(rect.simulate(h), noise, snr)


def condition_label(noise, snr):
    return "noise-free" if noise == "none" else f"{snr:g} dB {noise[:3].capitalize()}"


def cell_text(record):
    if record["failed"]:
        return "FAILED"
    return " / ".join(f"{r['mean']:.1f}±{r['std']:.1f}" for r in record["regions"].values())


def markdown_table(records, crb, paper=PAPER):
    header = "| method | " + " | ".join(condition_label(n, s) for n, s in CONDITIONS) + " |"
    lines = [
        "Each cell: normal / hard / soft, mean ± std over the region's elements (truth 75 / 105 / 45).",
        "",
        header,
        "|---|" + "---|" * len(CONDITIONS),
    ]
    for method in METHODS:
        lines.append(f"| **{method.upper()}** | " + " | ".join(cell_text(records[(method, n, s)]) for n, s in CONDITIONS) + " |")
        lines.append(f"| {method.upper()} region RMSE | " + " | ".join(
            "FAILED" if records[(method, n, s)]["failed"] else " / ".join(f"{r['rmse']:.1f}" for r in records[(method, n, s)]["regions"].values())
            for n, s in CONDITIONS) + " |")
        lines.append(f"| paper {method.upper()} | " + " | ".join(
            "FAILED" if cell is None else " / ".join(f"{m:.1f}±{sd:.1f}" for m, sd in cell) for cell in paper[method]) + " |")
    lines.append("| CRB per element (median rel. std) | " + " | ".join(
        "0" if n == "none" else " / ".join(f"{100 * crb[(n, s)][r]:.0f}%" for r in ("normal", "hard", "soft")) for n, s in CONDITIONS) + " |")
    return "\n".join(lines)


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--out", default="results/table1")
    parser.add_argument("--h", type=float, default=2.0)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--workers", type=int, default=2)
    args = parser.parse_args(argv)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    os.environ["OMP_NUM_THREADS"] = "1"
    start = time.perf_counter()

    jobs = [(m, n, s, args.seed, args.h, 75.0) for m in METHODS for n, s in CONDITIONS]
    jobs += [(m, "gaussian", 30.0, args.seed, args.h, t0) for m in ("ekf", "npfsi") for t0 in THETA0_SWEEP]
    crb_jobs = [(n, s, args.h) for n, s in CONDITIONS]
    # The slow filter cells first, so the pool stays busy to the end.
    order = sorted(range(len(jobs)), key=lambda i: jobs[i][0] not in ("ekf", "npfsi"))
    records, histories = {}, {}
    with ProcessPoolExecutor(max_workers=args.workers) as pool:
        crb_futures = {job[:2]: pool.submit(run_crb, job) for job in crb_jobs}
        futures = {i: pool.submit(run_cell, jobs[i]) for i in order}
        for i in order:
            record, history = futures[i].result()
            m, n, s, _, _, t0 = jobs[i]
            key = (m, n, s) if t0 == 75.0 else (m, n, s, t0)
            records[key], histories[key] = record, history
            print(f"  {m:6s} {condition_label(n, s):14s} theta0={t0:g}: {cell_text(record)}  ({record['seconds']:.0f} s)", flush=True)
        crb = {key: f.result() for key, f in crb_futures.items()}

    table = markdown_table(records, crb)
    elapsed = time.perf_counter() - start
    (out / "table1.md").write_text(table + f"\n\nh = {args.h:g}, seed {args.seed}; total {elapsed:.0f} s with {args.workers} workers.\n")
    as_json = {
        "h": args.h,
        "seed": args.seed,
        "seconds": elapsed,
        "cells": [dict(records[(m, n, s)], condition=condition_label(n, s)) for m in METHODS for n, s in CONDITIONS],
        "theta0_sweep": [records[(m, "gaussian", 30.0, t0)] for m in ("ekf", "npfsi") for t0 in THETA0_SWEEP],
        "crb": {condition_label(n, s): crb[(n, s)] for n, s in CONDITIONS},
    }
    (out / "table1.json").write_text(json.dumps(as_json, indent=2))
    figures(records, histories, out)
    print(table)
    print(f"\nwrote {out}/table1.md, table1.json and figures; total {elapsed:.0f} s")


def figures(records, histories, out):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    from stages import rect_benchmark as rect

    def finish(fig, axes, ylabel, title, path):
        for ax in axes:
            ax.axhline(45, color="k", ls="--", lw=1, label="truth")
            ax.set_xlabel("iteration (frame update)")
            ax.legend()
        axes[0].set_ylabel(ylabel)
        fig.suptitle(title)
        fig.tight_layout()
        fig.savefig(path, dpi=120)
        plt.close(fig)

    mesh = rect.rect_mesh(records[("ls", "none", None)]["h"])
    soft = mesh.regions == rect.REGIONS.index("soft")

    fig, axes = plt.subplots(1, 2, figsize=(11, 4), sharey=True)
    for ax, noise in zip(axes, ("gaussian", "poisson")):
        for method, color in (("ekf", "tab:blue"), ("npfsi", "tab:red")):
            H = histories[(method, noise, 30.0)][:, soft]
            it = np.arange(1, len(H) + 1)
            ax.plot(it, H.mean(axis=1), color=color, label=method.upper())
            ax.fill_between(it, H.mean(axis=1) - H.std(axis=1), H.mean(axis=1) + H.std(axis=1), color=color, alpha=0.2)
        ax.set_title(f"soft region, 30 dB {noise}")
    finish(fig, axes, "Young's modulus (mean ± std)", "Fig. 3 analogue: convergence of the soft-region mean",
           out / "fig3_convergence.png")

    fig, axes = plt.subplots(1, 2, figsize=(11, 4), sharey=True)
    for ax, method in zip(axes, ("ekf", "npfsi")):
        for t0, color in zip(THETA0_SWEEP, ("tab:green", "tab:orange", "tab:purple")):
            H = histories[(method, "gaussian", 30.0, t0)][:, soft]
            ax.plot(np.arange(1, len(H) + 1), H.mean(axis=1), color=color, label=f"θ0 = {t0:g}")
        ax.set_title(f"{method.upper()}, 30 dB Gaussian")
    finish(fig, axes, "soft-region mean modulus", "Fig. 4 analogue: sensitivity to the initial modulus",
           out / "fig4_initial_modulus.png")

    element = int(np.flatnonzero(soft)[len(np.flatnonzero(soft)) // 2])
    fig, axes = plt.subplots(1, 2, figsize=(11, 4), sharey=True)
    for ax, method in zip(axes, ("ekf", "npfsi")):
        for noise, color in (("gaussian", "tab:red"), ("poisson", "tab:blue")):
            H = histories[(method, noise, 30.0)][:, element]
            ax.plot(np.arange(1, len(H) + 1), H, color=color, label=f"30 dB {noise}")
        ax.set_title(f"{method.upper()}: element {element} (soft)")
    finish(fig, axes, "Young's modulus", "Fig. 5 analogue: Gaussian vs Poisson noise for one element",
           out / "fig5_noise_types.png")


if __name__ == "__main__":
    main()
