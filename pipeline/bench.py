"""``elastomap bench rect``: the paper's synthetic experiment for one method and condition."""
from __future__ import annotations

import json
import sys
import time
from pathlib import Path
from typing import Sequence

import numpy as np

from elastomap.pipeline.artifacts import make_folder
from elastomap.pipeline.progress import ProgressBar
from elastomap.stages import rect_benchmark as rect
from elastomap.stages.identify import IdentifierSettings, identify, prepare_prior
from elastomap.stages.identify.crb import cramer_rao_bound, fisher_information
from elastomap.stages.noise import noise_std

RELATIVE_STD_LIMIT = 0.5  # std (rms error estimate) / modulus above which an element counts as poorly identified


def run_rect(method: str, noise: str, snr_db: float, seed: int, **options) -> tuple[dict, np.ndarray]:
    """Run one cell; returns (the JSON record of SPEC section 6, the history (iterations, Ne)).

    The keyword options are ``run_rect_methods``'."""
    return run_rect_methods((method,), noise, snr_db, seed, **options)[0]


def run_rect_methods(
    methods: Sequence[str],
    noise: str,
    snr_db: float,
    seed: int,
    *,
    h: float = 2.0,
    theta0: float = 75.0,
    passes: int | None = None,
    crb: bool = False,
    npfsi_regressor: str = "estimate",
    npfsi_path: str = "auto",
    prior: str = "none",
    prior_weight: float | None = None,
    tv_refit: bool = True,
    robust: bool = False,
    log_modulus: bool = False,
    initial_state: str | None = None,
    process_std: float | None = None,
    regressor_motion: str | None = None,
    ls_residual: str = "equation",
    show_progress: bool = False,
) -> list[tuple[dict, np.ndarray]]:
    """Run each method on one data set; returns [(record, history)] in the order of ``methods``.

    The data's level and the prior's weight are computed once and shared (``prepare_prior``): each
    method's result is the one it gets alone, and its record's ``seconds`` include that shared work
    (``prior_seconds`` of it), as a run of the method alone would take.

    ``prior`` .. ``ls_residual`` are the options beyond the paper (``IdentifierSettings``;
    ``initial_state``, ``process_std`` and ``regressor_motion`` None take the prior's companions or the
    paper's values).
    Where the method gives a std (its rms error estimate) the record also holds it per
    element (``"std"``), its median relative to the truth per region
    (``"relative_std"``) and the count of elements above RELATIVE_STD_LIMIT (``"poorly_identified"``).

    ``npfsi_regressor`` and ``npfsi_path`` are NPFSI's settings (``IdentifierSettings``); the
    sparse path (``"measured"``) is the one that runs at h = 0.5 and 0.25."""
    if noise == "none":
        snr_db = float("inf")
    elif not np.isfinite(snr_db):
        raise ValueError(f"--snr must be a finite number of dB for {noise} noise")
    data = rect.simulate(h)
    U, V = rect.noisy_measurements(data, noise, snr_db, seed)
    problem = rect.identification_problem(data, U, V)
    options = dict(prior=prior, prior_weight=prior_weight, tv_refit=tv_refit, robust=robust, log_modulus=log_modulus,
                   initial_state=initial_state, ls_residual=ls_residual, process_std=process_std,
                   regressor_motion=regressor_motion)
    settings = IdentifierSettings(theta0=theta0, passes=passes, npfsi_regressor=npfsi_regressor, npfsi_path=npfsi_path,
                                  **options)
    options.update(initial_state=settings.initial_state, process_std=settings.process_std,
                   regressor_motion=settings.regressor_motion)
    start = time.perf_counter()
    if show_progress and prior != "none":
        # No bar: the level's and the weight's searches have no count known in advance (minutes at h = 2).
        print(f"choosing the {prior} prior's level and weight (the evidence along W, and the partition refit) ...",
              file=sys.stderr, flush=True)
    prepared = prepare_prior(problem, settings, for_filters=any(m != "ls" for m in methods))
    prior_seconds = time.perf_counter() - start
    if show_progress and prior != "none":
        weight = prepared.choice.weight if prepared.choice is not None else None
        print(f"... in {prior_seconds:.0f} s: level {prepared.level:.1f} kPa" + (f", W = {weight:.3g}" if weight else ""),
              file=sys.stderr, flush=True)
    runs = []
    for method in methods:
        bar = ProgressBar(f"{method} {noise} {snr_db:g} dB", enabled=show_progress)
        start = time.perf_counter()
        result = identify(method, problem, settings, progress=bar, prepared=prepared)
        seconds = time.perf_counter() - start + prior_seconds
        bar.close()
        record = cell_record(method, data, result, seconds, noise=noise, snr_db=snr_db, seed=seed, h=h, theta0=theta0,
                             options=options, prior_weight=prior_weight)
        record["prior_seconds"] = prior_seconds
        if method == "npfsi":
            record["npfsi_regressor"] = npfsi_regressor
        if crb:
            record["crb"] = crb_by_region(data, noise, snr_db)
        runs.append((record, result.history))
    return runs


def cell_record(method: str, data: rect.RectData, result, seconds: float, *, noise: str, snr_db: float, seed: int,
                h: float, theta0: float, options: dict, prior_weight: float | None) -> dict:
    """The JSON record of one cell (SPEC section 6) from an ``IdentificationResult``."""
    regions, failed = rect.region_scores(result.E, data.model.mesh)
    failed |= bool(result.diagnostics.get("diverged"))
    record = {
        "method": method,
        "noise": noise,
        "snr_db": None if noise == "none" else snr_db,
        "seed": seed,
        "h": h,
        "theta0": theta0,
        "failed": failed,
        "regions": regions,
        "seconds": seconds,
        "n_elements": data.model.mesh.n_elements,
        "diagnostics": {k: v for k, v in result.diagnostics.items() if isinstance(v, (bool, int, float, str, list))},
        "median_relative_error": float(np.median(np.abs(result.E / data.E - 1))),
    }
    if "level_kpa" in result.diagnostics:
        record["level_kpa"] = result.diagnostics["level_kpa"]  # the prior's centre: the data's level, not theta0
    record["options"] = dict(options, prior_weight=result.diagnostics.get("prior_weight", prior_weight))
    if result.std is not None:
        relative = result.std / data.E
        record["std"] = result.std.tolist()
        record["relative_std"] = {
            name: float(np.median(relative[data.model.mesh.regions == i])) for i, name in enumerate(rect.REGIONS)
        }
        record["poorly_identified"] = int(np.count_nonzero(relative > RELATIVE_STD_LIMIT))
    return record


def crb_by_region(data: rect.RectData, noise: str, snr_db: float) -> dict:
    """Median relative CRB std per region (inf where not identifiable; noise-free gives 0)."""
    if noise == "none":
        return {name: 0.0 for name in rect.REGIONS}
    free = np.setdiff1d(np.arange(data.model.n_dofs), data.prescribed)
    problem = rect.identification_problem(data, data.U, data.V)
    fisher = fisher_information(
        problem, data.E, noise_std(data.U[:, free], snr_db), noise_std(data.V[:, free], snr_db)
    )
    rel = cramer_rao_bound(fisher).std / data.E
    return {name: float(np.median(rel[data.model.mesh.regions == i])) for i, name in enumerate(rect.REGIONS)}


def format_table(record: dict) -> str:
    """The per-region table of one cell, as text."""
    snr = "noise-free" if record["noise"] == "none" else f"{record['snr_db']:g} dB {record['noise']}"
    lines = [
        f"rect h={record['h']:g}  {record['method'].upper()}  {snr}  seed {record['seed']}  "
        f"({record['n_elements']} elements, {record['seconds']:.1f} s)",
        f"{'region':<8}{'true':>8}{'mean':>10}{'std':>10}{'rmse':>10}" + ("{:>12}".format("crb (rel)") if "crb" in record else ""),
    ]
    for name, r in record["regions"].items():
        row = f"{name:<8}{r['true']:>8.1f}{r['mean']:>10.2f}{r['std']:>10.2f}{r['rmse']:>10.2f}"
        if "crb" in record:
            row += f"{record['crb'][name]:>12.3f}"
        lines.append(row)
    options = record.get("options", {})
    diagnostics = record["diagnostics"]
    refit = (f", refitted on its {diagnostics['partition_regions']} regions (TV's W={diagnostics['tv_prior_weight']:.3g})"
             if "partition_regions" in diagnostics else "")
    beyond = [f"prior {options['prior']}" + (f" W={options['prior_weight']:.3g}" if options.get("prior_weight") is not None else "")
              + (f" around the data's level {record['level_kpa']:.1f} kPa" if "level_kpa" in record else "") + refit
              ] if options.get("prior", "none") != "none" else []
    beyond += [name for name in ("robust", "log_modulus") if options.get(name)]
    shown = [("initial_state", "measured"), ("ls_residual", "equation")]
    if record["method"] in ("ekf", "npfsi"):  # the only methods with a regressor motion
        shown.append(("regressor_motion", "filtered"))
    beyond += [f"{key}={options[key]}" for key, default in shown if options.get(key, default) != default]
    if beyond:
        lines.append("options: " + ", ".join(beyond))
    if diagnostics.get("path") == "matrix-free":
        lines.append("path: matrix-free" + (f" ({diagnostics['path_reason']})" if "path_reason" in diagnostics else ""))
    for warning in record["diagnostics"].get("prior_weight_warnings", []):
        lines.append(f"warning: {warning}")
    if "poorly_identified" in record:
        lines.append(f"std / E above {RELATIVE_STD_LIMIT:.0%}: {record['poorly_identified']} of {record['n_elements']} elements")
    lines.append("FAILED" + (f": {record['diagnostics'].get('reason')}" if record["diagnostics"].get("reason") else "") if record["failed"] else "ok")
    return "\n".join(lines)


def write_json(record: dict, history: np.ndarray, path: str | Path) -> None:
    """Write the record, and the history beside it as NumPy (``history_path``)."""
    path = Path(path)
    make_folder(path.parent, "folder of --json")
    history_path = path.with_name(path.stem + "_history.npy")
    np.save(history_path, history)
    record = dict(record, history_path=str(history_path))
    tmp = path.with_suffix(path.suffix + ".tmp")
    tmp.write_text(json.dumps(record, indent=2, allow_nan=True))
    tmp.replace(path)
