"""The wall's identification at scale: the matrix-free NPFSI and Gauss-Newton-Krylov output error (sparse Matérn
prior) beside today's dense paths, on the same meshes and data, in one run.

    python scripts/bench_wall_scale.py [--sizes 3 1.5 1 0.5] [--dense-down-to 1.5] [--filter-down-to 0.5]
                                       [--reference-down-to 1] [--repeats 3] [--motion truth|tracked]
    python scripts/bench_wall_scale.py --pipeline [--sizes ...] [--repeats 3] [--motion truth|tracked]

The data: ``sample_data/phantom_default`` (20 frames of passive filling, its cavity pressure, a 3x stiffer
inferolateral infarct), its reference wall meshed at each element size by the mesh stage, the motion sampled at
the nodes (the phantom's truth with ``--motion truth``, the velocity tracker's by default). Per size: the
elements, then per path the median wall time over ``--repeats`` runs (identification alone), the infarct's
auc of the element moduli (by the mesh's regions: the infarct mask at the centroids), the ratio of the
regions' medians (truth 3), the matrix-free paths' conjugate-gradient iterations, the per-element std's median,
how many elements' errors it covers at +-2 std and (matrix-free) its own seconds, part of the path's; then each
path's fitted log-log slope of time against elements. The matrix-free paths run as shipped (the data-informed
preconditioner once a solve is slow; NPFSI down to ``--filter-down-to``) and, down to ``--reference-down-to``,
with the prior's preconditioner alone (``prior pc``, timed without the std), the reference. Dense paths: NPFSI (the pipeline's default) and the
output-error LS with the dense Gaussian-kernel prior, run down to ``--dense-down-to`` mm (they grow as
about Ne^2.6: 193 s at 1 mm for NPFSI).

``--pipeline``: instead, the wall's identification as the identify stage runs it (``wall.identify_wall`` with the
run defaults: NPFSI, the filling frames whitened in time and the TV prior with its W by the evidence, matrix-free
above ``wall.SCALE_ELEMENTS``) beside the same with ``--wall-prior gaussian`` (the frames as they are, the
Gaussian kernel, the sparse Matérn one at scale), each with its solver, W and the std's coverage.
"""
from __future__ import annotations

import argparse
import json
import statistics
import sys
import tempfile
import time
from dataclasses import replace
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
PRIOR_ONLY = "prior pc"  # the reference: conjugate gradients preconditioned by the prior alone
SAMPLE = ROOT / "sample_data" / "phantom_default"


def sampled(element_size: float, motion: str, work: Path):
    """(mesh, U, pressure) of the sample study meshed at ``element_size`` mm, through the pipeline's stages."""
    from elastomap.pipeline.run import run_pipeline
    from elastomap.pipeline.stage_steps import load_mesh

    out = work / f"h{element_size:g}-{motion}"
    run_pipeline(SAMPLE, out, until="sample", element_size_mm=element_size, truth_motion=motion == "truth",
                 use_mask=True, log=None)
    mesh = load_mesh(out / "mesh" / "mesh.npz")
    U = np.load(out / "sample" / "kinematics.npz")["U"]
    pressure = np.array(json.loads((SAMPLE / "meta.json").read_text())["pressure_kpa"])
    return mesh, U, pressure


def scores(E: np.ndarray, infarct: np.ndarray) -> tuple[float, float]:
    from elastomap.stages.report import roc_auc

    return roc_auc(E, infarct), float(np.median(E[infarct]) / np.median(E[~infarct]))


def truth_at(mesh) -> np.ndarray:
    """The phantom's modulus (Ne,) kPa at each element's centroid (the truth map's pixel there)."""
    truth = np.load(SAMPLE / "truth" / "youngs_modulus.npy")
    centroids = np.rint(mesh.centroids()).astype(int)  # (x, y) mm on the 1 mm grid: (column, row)
    return truth[centroids[:, 1], centroids[:, 0]]


def uncertainty_note(result, truth: np.ndarray) -> str:
    """The per-element std's median, the share of elements whose error it covers at +-2 std, and its seconds."""
    if result.std is None:
        return ""
    covered = np.mean(np.abs(result.E - truth) <= 2 * result.std)
    seconds = result.diagnostics.get("std_seconds")
    timed = f" in {seconds:.2f} s" if seconds is not None else ""
    return f"; std median {np.median(result.std):.1f} kPa{timed}, +-2 std covers {100 * covered:.0f} % of the errors"


def run_path(name: str, problem, settings):
    from elastomap.stages.identify.output_error_scale import identify_static_filter_matrix_free, identify_static_output_gn
    from elastomap.stages.identify.static import identify_static

    # The reference (prior pc) paths are timed without the per-element std: they stand for the solver alone.
    shipped = PRIOR_ONLY not in name
    if name.startswith("gauss-newton-krylov"):
        return identify_static_output_gn(problem, settings, precondition=shipped, uncertainty=shipped)
    if name.startswith("npfsi (matrix-free"):
        return identify_static_filter_matrix_free("npfsi", problem, settings, precondition=shipped, uncertainty=shipped)
    if name == "dense output-error LS":
        return identify_static("ls", problem, replace(settings, ls_residual="output"))
    return identify_static("npfsi", problem, settings)


def pipeline_rows(h: float, mesh, U, pressure, repeats: int, timings: dict) -> None:
    """Print ``--pipeline``'s rows for one mesh: ``identify_wall`` with the TV and with the Gaussian prior."""
    from elastomap.pipeline.config import RUN_DEFAULTS
    from elastomap.stages.identify.wall import identify_wall

    infarct = mesh.regions == 1
    for prior in ("tv", "gaussian"):
        settings = dict(RUN_DEFAULTS) | {"wall_prior": prior}
        seconds, outcome = [], None
        for _ in range(repeats):
            start = time.perf_counter()
            outcome = identify_wall(mesh, U, pressure, settings)
            seconds.append(time.perf_counter() - start)
        d = outcome.result.diagnostics
        auc, ratio = scores(outcome.E, infarct)
        name = f"identify_wall, {settings['method']}, {d.get('prior')} prior"
        note = f"{d.get('solver', 'dense')}" + (f", W {d['prior_weight']:.3g}" if "prior_weight" in d and prior == "tv" else "")
        note += uncertainty_note(outcome.result, truth_at(mesh))
        print(f"{h:5g} {mesh.n_elements:8d}  {name:<36} {statistics.median(seconds):8.2f} {auc:6.3f} {ratio:6.2f}  {note}",
              flush=True)
        timings.setdefault(name, []).append((mesh.n_elements, statistics.median(seconds)))


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--pipeline", action="store_true", help="identify_wall as the identify stage runs it, TV "
                        "beside the Gaussian prior (see the docstring)")
    parser.add_argument("--sizes", type=float, nargs="+", default=[3.0, 1.5, 1.0, 0.5])
    parser.add_argument("--dense-down-to", type=float, default=1.5)
    parser.add_argument("--filter-down-to", type=float, default=0.5, help="the matrix-free NPFSI down to this size")
    parser.add_argument("--reference-down-to", type=float, default=1.0,
                        help="the prior-preconditioned reference paths down to this size (0.5 mm: minutes each)")
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--motion", choices=("truth", "tracked"), default="tracked")
    args = parser.parse_args()
    from elastomap.pipeline.config import RUN_DEFAULTS
    from elastomap.stages.fem.assembly import ElasticModel
    from elastomap.stages.identify.static import pressure_problem
    from elastomap.stages.identify.wall import MYOCARDIUM_DENSITY_KG_MM3, identifier_settings

    settings = identifier_settings(dict(RUN_DEFAULTS))
    print(f"sample study, {args.motion} motion; medians of {args.repeats} runs; machine: "
          f"{__import__('platform').processor() or 'cpu'} x {__import__('os').cpu_count()}")
    print(f"{'h mm':>5} {'elements':>8}  {'path':<36} {'seconds':>8} {'auc':>6} {'ratio':>6}  notes")
    timings: dict[str, list] = {}
    with tempfile.TemporaryDirectory() as work:
        for h in args.sizes:
            mesh, U, pressure = sampled(h, args.motion, Path(work))
            if args.pipeline:
                pipeline_rows(h, mesh, U, pressure, args.repeats, timings)
                continue
            model = ElasticModel.build(mesh, nu=RUN_DEFAULTS["poisson"], density=MYOCARDIUM_DENSITY_KG_MM3)
            problem = pressure_problem(model, U, pressure)
            infarct = mesh.regions == 1
            reference = h >= args.reference_down_to
            paths = (["npfsi (matrix-free)"] if h >= args.filter_down_to else []) + (
                [f"npfsi (matrix-free, {PRIOR_ONLY})"] if reference else []) + ["gauss-newton-krylov"] + (
                [f"gauss-newton-krylov ({PRIOR_ONLY})"] if reference else []) + (
                ["npfsi (dense)", "dense output-error LS"] if h >= args.dense_down_to else [])
            for name in paths:
                seconds, result = [], None
                for _ in range(1 if "dense" in name else args.repeats):
                    start = time.perf_counter()
                    result = run_path(name, problem, settings)
                    seconds.append(time.perf_counter() - start)
                auc, ratio = scores(result.E, infarct)
                iterations = result.diagnostics.get("cg_iterations")
                note = (f"CG iterations {min(iterations)}-{max(iterations)}, {sum(iterations)} in all, "
                        f"{result.diagnostics.get('preconditioner_builds', 0)} data-preconditioner builds" if iterations else "")
                note += uncertainty_note(result, truth_at(mesh))
                print(f"{h:5g} {mesh.n_elements:8d}  {name:<36} {statistics.median(seconds):8.2f} {auc:6.3f} {ratio:6.2f}  {note}",
                      flush=True)
                timings.setdefault(name, []).append((mesh.n_elements, statistics.median(seconds)))
    for name, points in timings.items():
        if len(points) > 1:
            n, t = np.log(np.array(points)).T
            print(f"{name}: log-log slope of time against elements {np.polyfit(n, t, 1)[0]:.2f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
