"""Reproduce the paper's Table 1 and the analogues of its Figs. 3-5 on the ``rect`` benchmark.

    python scripts/reproduce_table1.py [--out results/table1] [--h 2] [--seed 0] [--workers 2]
    python scripts/reproduce_table1.py --prior tv [--prior-weight W] [--robust] [--log-modulus] ...

Writes table1.md, table1.json, fig3_convergence.png, fig4_initial_modulus.png,
fig5_noise_types.png and fig_identifiability.png, and prints the table. Cells run in parallel
worker processes (one BLAS thread each).

Beyond the paper (``--prior smooth`` or ``tv``): every method gets the spatial prior; LS fits
the output error (``--ls-residual output``), and LS and the filters start at rest
(``--initial-state rest``) with the filters' process noise as small as NPFSI allows (the prior's
companions, ``IdentifierSettings``: the data are the model's own, no model error for the state noise
to cover); each can be overridden.
With W from the data, each condition's methods run together as ``elastomap bench rect --prior`` runs
each of them (``run_rect_methods``: the data's level, the W path of the output-error LS and, with TV, its
partition refit, computed once and shared; ``--prior-weight`` fixes W instead, cell by cell).
The table then also gives the paper's region RMSE, sqrt(bias^2 + std^2) from its mean +- std,
and the checks: NPFSI's region RMSE against the paper's in every cell the paper did not FAIL,
and LS where the paper's LS and FSDI FAILED, compared at the paper's precision (0.1 kPa).
"""
from __future__ import annotations

import argparse
import json
import os
import time
from concurrent.futures import ProcessPoolExecutor, as_completed
from pathlib import Path

from elastomap.stages.rect_benchmark import PAPER_CONDITIONS as CONDITIONS  # noqa: E402
from elastomap.stages.rect_benchmark import PAPER_TABLE1 as PAPER  # noqa: E402
from elastomap.stages.rect_benchmark import paper_rmse  # noqa: E402

METHODS = ["ls", "ekf", "fsdi", "npfsi"]
THETA0_SWEEP = [35.0, 65.0, 95.0]



def run_condition(args):
    """Several methods on one data set, sharing the prepared prior: [(record, history)] in their order."""
    methods, noise, snr, seed, h, theta0, options = args
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    from elastomap.pipeline.bench import run_rect_methods

    return run_rect_methods(methods, noise, snr if snr is not None else float("inf"), seed, h=h, theta0=theta0,
                            **options)


def shared_options(args):
    """The options of a condition's methods run together (W from the data): LS on the output error."""
    options = dict(cell_options("npfsi", args))
    options["ls_residual"] = cell_options("ls", args)["ls_residual"]
    return options


def cell_options(method, args):
    """run_rect's options beyond the paper for one method (empty for the paper's table)."""
    if args.prior == "none" and not (args.robust or args.log_modulus):
        return {}
    beyond = args.prior != "none"
    options = {
        "prior": args.prior,
        "prior_weight": args.prior_weight,
        "initial_state": args.initial_state or ("rest" if beyond else "measured"),
    }
    if method == "ls":
        options["ls_residual"] = args.ls_residual or ("output" if beyond else "equation")
    if method in ("ekf", "npfsi"):
        options.update(robust=args.robust, log_modulus=args.log_modulus)
        process_std = args.process_std  # None: the prior's companion
        if process_std is not None:
            options["process_std"] = process_std
    return options


def checks(records):
    """The checks of the issue, as lines of text and a dict."""
    lines, out = [], {"npfsi_vs_paper_npfsi": [], "npfsi_vs_every_paper_cell": [], "ls_where_paper_failed": []}
    for i, (n, s) in enumerate(CONDITIONS):
        ours = [r["rmse"] for r in records[("npfsi", n, s)]["regions"].values()]
        for method in METHODS:
            theirs = paper_rmse(PAPER[method][i])
            if theirs is None:
                continue
            for region, a, b in zip(("normal", "hard", "soft"), ours, theirs):
                row = {"condition": condition_label(n, s), "paper_method": method, "region": region,
                       "ours": a, "paper": b, "holds": bool(round(a, 1) <= round(b, 1))}  # the paper's precision
                out["npfsi_vs_every_paper_cell"].append(row)
                if method == "npfsi":
                    out["npfsi_vs_paper_npfsi"].append(row)
        if PAPER["ls"][i] is None and PAPER["fsdi"][i] is None:
            out["ls_where_paper_failed"].append({"condition": condition_label(n, s),
                                                 "holds": not records[("ls", n, s)]["failed"]})
    for key, text in (("npfsi_vs_paper_npfsi", "NPFSI region RMSE <= the paper's NPFSI"),
                      ("npfsi_vs_every_paper_cell", "NPFSI region RMSE <= every non-FAILED paper cell")):
        rows = out[key]
        held = sum(r["holds"] for r in rows)
        lines.append(f"{text}: {held} of {len(rows)} region cells")
        for r in rows:
            if not r["holds"]:
                lines.append(f"  misses: {r['condition']} {r['region']} vs paper {r['paper_method'].upper()}: "
                             f"{r['ours']:.2f} > {r['paper']:.2f} (by {r['ours'] - r['paper']:.2f})")
    for r in out["ls_where_paper_failed"]:
        lines.append(f"LS where the paper's LS and FSDI FAILED, {r['condition']}: {'not FAILED' if r['holds'] else 'FAILED'}")
    return lines, out


def run_crb(args):
    noise, snr, h = args
    from elastomap.pipeline.bench import crb_by_region
    from elastomap.stages import rect_benchmark as rect

    return crb_by_region(rect.simulate(h), noise, snr)


def run_element_crb(h):
    """Per-element CRB std / E at 30 dB (the bound without a prior, for the identifiability figure)."""
    import numpy as np

    from elastomap.stages import rect_benchmark as rect
    from elastomap.stages.identify.crb import cramer_rao_bound, fisher_information
    from elastomap.stages.noise import noise_std

    data = rect.simulate(h)
    free = np.setdiff1d(np.arange(data.model.n_dofs), data.prescribed)
    fisher = fisher_information(rect.identification_problem(data, data.U, data.V), data.E,
                                noise_std(data.U[:, free], 30.0), noise_std(data.V[:, free], 30.0))
    return (cramer_rao_bound(fisher).std / data.E).tolist()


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
        lines.append(f"| paper {method.upper()} region RMSE | " + " | ".join(
            "FAILED" if cell is None else " / ".join(f"{v:.1f}" for v in paper_rmse(cell)) for cell in paper[method]) + " |")
    lines.append("| CRB per element (median rel. std) | " + " | ".join(
        "0" if n == "none" else " / ".join(f"{100 * crb[(n, s)][r]:.0f}%" for r in ("normal", "hard", "soft")) for n, s in CONDITIONS) + " |")
    return "\n".join(lines)


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--out", default="results/table1")
    parser.add_argument("--h", type=float, default=2.0)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--prior", choices=("none", "smooth", "tv"), default="none")
    parser.add_argument("--prior-weight", type=float, default=None, help="fixed W (default: from each condition's LS)")
    parser.add_argument("--robust", action="store_true")
    parser.add_argument("--log-modulus", action="store_true")
    parser.add_argument("--initial-state", choices=("measured", "rest"), default=None)
    parser.add_argument("--process-std", type=float, default=None)
    parser.add_argument("--ls-residual", choices=("equation", "output"), default=None)
    args = parser.parse_args(argv)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    os.environ["OMP_NUM_THREADS"] = "1"
    start = time.perf_counter()

    # With a prior chosen from the data, a condition's methods share its prepared prior (one job each);
    # otherwise every cell is its own job.
    needs_weight = args.prior != "none" and args.prior_weight is None
    if needs_weight:
        jobs = [(tuple(METHODS), n, s, 75.0) for n, s in CONDITIONS]
        jobs += [(("ekf", "npfsi"), "gaussian", 30.0, t0) for t0 in THETA0_SWEEP]
    else:
        jobs = [((m,), n, s, 75.0) for m in METHODS for n, s in CONDITIONS]
        jobs += [((m,), "gaussian", 30.0, t0) for m in ("ekf", "npfsi") for t0 in THETA0_SWEEP]
    # The slow filter cells first, so the pool stays busy to the end.
    jobs = sorted(jobs, key=lambda job: not set(job[0]) & {"ekf", "npfsi"})
    records, histories, futures = {}, {}, {}
    with ProcessPoolExecutor(max_workers=args.workers) as pool:
        crb_futures = {(n, s): pool.submit(run_crb, (n, s, args.h)) for n, s in CONDITIONS}
        element_crb = pool.submit(run_element_crb, args.h)
        for job in jobs:
            methods, n, s, t0 = job
            options = shared_options(args) if needs_weight else cell_options(methods[0], args)
            futures[pool.submit(run_condition, (methods, n, s, args.seed, args.h, t0, options))] = job
        for done in as_completed(futures):
            methods, n, s, t0 = futures[done]
            for m, (record, history) in zip(methods, done.result()):
                key = (m, n, s) if t0 == 75.0 else (m, n, s, t0)
                records[key], histories[key] = record, history
                weight = record["options"].get("prior_weight") if "options" in record else None
                print(f"  {m:6s} {condition_label(n, s):14s} theta0={t0:g}: {cell_text(record)}  ({record['seconds']:.0f} s"
                      + (f", W = {weight:g}" if weight is not None else "") + ")", flush=True)
        crb = {key: f.result() for key, f in crb_futures.items()}
        crb_relative = element_crb.result()

    table = markdown_table(records, crb)
    check_lines, check_json = checks(records)
    elapsed = time.perf_counter() - start
    options_text = "options: " + json.dumps(cell_options("npfsi", args)) if cell_options("npfsi", args) else "options: the paper's"
    (out / "table1.md").write_text(table + f"\n\nh = {args.h:g}, seed {args.seed}; {options_text}; total {elapsed:.0f} s "
                                   f"with {args.workers} workers.\n\n" + "\n".join(check_lines) + "\n")
    as_json = {
        "h": args.h,
        "seed": args.seed,
        "seconds": elapsed,
        "options": {m: cell_options(m, args) for m in METHODS},
        "cells": [dict(records[(m, n, s)], condition=condition_label(n, s)) for m in METHODS for n, s in CONDITIONS],
        "theta0_sweep": [records[(m, "gaussian", 30.0, t0)] for m in ("ekf", "npfsi") for t0 in THETA0_SWEEP],
        "crb": {condition_label(n, s): crb[(n, s)] for n, s in CONDITIONS},
        "paper_rmse": {m: [paper_rmse(cell) for cell in PAPER[m]] for m in METHODS},
        "checks": check_json,
        "crb_relative_per_element_30dB": crb_relative,
    }
    (out / "table1.json").write_text(json.dumps(as_json, indent=2))
    figures(records, histories, out, crb_relative)
    print(table)
    print("\n".join(check_lines))
    print(f"\nwrote {out}/table1.md, table1.json and figures; {options_text}; total {elapsed:.0f} s")


def figures(records, histories, out, crb_relative):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    from elastomap.stages import rect_benchmark as rect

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

    identifiability_figure(records, mesh, crb_relative, out / "fig_identifiability.png", plt)

    element = int(np.flatnonzero(soft)[len(np.flatnonzero(soft)) // 2])
    fig, axes = plt.subplots(1, 2, figsize=(11, 4), sharey=True)
    for ax, method in zip(axes, ("ekf", "npfsi")):
        for noise, color in (("gaussian", "tab:red"), ("poisson", "tab:blue")):
            H = histories[(method, noise, 30.0)][:, element]
            ax.plot(np.arange(1, len(H) + 1), H, color=color, label=f"30 dB {noise}")
        ax.set_title(f"{method.upper()}: element {element} (soft)")
    finish(fig, axes, "Young's modulus", "Fig. 5 analogue: Gaussian vs Poisson noise for one element",
           out / "fig5_noise_types.png")


def identifiability_figure(records, mesh, crb_relative, path, plt):
    """Per-element std / truth at 30 dB Gaussian: the Cramer-Rao bound without a prior, then the
    std (rms error estimate) of each method that gives one; elements above RELATIVE_STD_LIMIT outlined
    (the region disks drawn)."""
    import numpy as np

    from elastomap.pipeline.bench import RELATIVE_STD_LIMIT
    from elastomap.stages import rect_benchmark as rect

    truth = rect.true_modulus(mesh)
    panels = [("CRB, no prior", np.asarray(crb_relative))]
    panels += [(method.upper(), np.asarray(records[(method, "gaussian", 30.0)]["std"]) / truth)
               for method in METHODS if "std" in records[(method, "gaussian", 30.0)]]
    fig, axes = plt.subplots(1, len(panels), figsize=(3.2 * len(panels) + 1, 5.2), squeeze=False)
    for ax, (name, relative) in zip(axes[0], panels):
        art = ax.tripcolor(mesh.nodes[:, 0], mesh.nodes[:, 1], mesh.elements[:, :3], facecolors=relative,
                           vmin=0, vmax=1, cmap="magma")
        for e in np.flatnonzero(relative > RELATIVE_STD_LIMIT):
            corners = mesh.nodes[mesh.elements[e, :3]]
            ax.fill(corners[:, 0], corners[:, 1], fill=False, edgecolor="cyan", lw=0.8)
        for (cx, cy), r in rect.DISKS.values():
            ax.add_patch(plt.Circle((cx, cy), r, fill=False, color="w", ls="--", lw=1))
        ax.set_aspect("equal")
        ax.set_title(f"{name}: {np.count_nonzero(relative > RELATIVE_STD_LIMIT)} of {len(relative)} "
                     f"above {RELATIVE_STD_LIMIT:.0%}", fontsize=9)
    fig.colorbar(art, ax=axes[0].tolist(), label="std / E")
    fig.suptitle("Identifiability at 30 dB Gaussian (outlined: relative std above 50 %)")
    fig.savefig(path, dpi=120)
    plt.close(fig)


if __name__ == "__main__":
    main()
