"""The ``elastomap`` command line."""
from __future__ import annotations

import argparse
import contextlib
import sys

from elastomap.pipeline.config import RUN_DEFAULTS, STAGE_NAMES, TRACKER_NAMES, load_config, merge_settings
from elastomap.stages.names import METHODS, NOISE_KINDS
from elastomap.stages.phantom.anatomy import ANGLE_CONVENTION, CYCLE_FRAMES, ENDO_RADIUS_MM, EPI_RADIUS_MM


def _row_col(text: str) -> list[float]:
    try:
        row, col = (float(part) for part in text.split(","))
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected ROW,COL in pixels (e.g. 128,140), got {text!r}") from None
    return [row, col]


def add_run_settings(parser: argparse.ArgumentParser, *, with_range: bool = True) -> None:
    """The settings of ``run`` (and ``stage``): every one can also come from ``--config FILE.toml``.

    Defaults are None here so that only what the user typed overrides the settings file.
    """
    d = RUN_DEFAULTS
    parser.add_argument("--config", metavar="FILE.toml", help="settings file (keys as these options, see README)")
    parser.add_argument("--method", choices=METHODS, help=f"identifier (default {d['method']})")
    parser.add_argument("--tracker", choices=TRACKER_NAMES,
                        help="velocity: integrate the phase-contrast maps (most accurate); flow: optical flow, image "
                        "motion only; register: the whole sequence registered with the contours and the wall's priors "
                        "(torch/kornia); fused: registration to images and velocities (torch/kornia); auto (default): "
                        "velocity when the study has velocity maps, else flow")
    parser.add_argument("--element-size-mm", type=float, help=f"target element edge (default {d['element_size_mm']})")
    parser.add_argument("--element-order", type=int, choices=(1, 2), help="1: 3-node, 2: 6-node triangles (default 1)")
    parser.add_argument("--lv-center", type=_row_col, metavar="ROW,COL",
                        help="centre of the left-ventricular pool in pixels, where the automatic location fails")
    parser.add_argument("--use-mask", action="store_true", default=None,
                        help="use myocardium_mask.png as the reference wall instead of segmenting")
    parser.add_argument("--truth-motion", action="store_true", default=None,
                        help="debug: feed the phantom's true displacement (truth/) to the identification")
    parser.add_argument("--reference-kpa", type=float,
                        help=f"theta0, the prior modulus of every element, and the median of relative maps "
                        f"(default {d['reference_kpa']})")
    parser.add_argument("--poisson", type=float, help=f"Poisson ratio of the wall model (default {d['poisson']})")
    parser.add_argument("--prior-std", type=float, help=f"prior std relative to theta0 (default {d['prior_std']})")
    parser.add_argument("--prior-length-mm", type=float,
                        help=f"correlation length of the prior between elements (default {d['prior_length_mm']}; "
                        "0: independent elements as in the paper)")
    parser.add_argument("--model-error", type=float,
                        help=f"displacement error floor relative to the rms motion (default {d['model_error']})")
    parser.add_argument("--ls-residual", choices=("equation", "output"),
                        help="what LS fits: the paper's equation error (default) or the measured displacement "
                        "against the model's, with the filters' prior")
    parser.add_argument("--wall-prior", choices=("tv", "gaussian"),
                        help="prior between the stiffness map's elements: tv (default), edge preserving, its weight "
                        "chosen by the evidence; gaussian, the kernel of --prior-length-mm")
    parser.add_argument("--wall-load", choices=("pressure", "prescribed"),
                        help="pressure (default): the free wall under the study's cavity pressure, or a nominal one "
                        "(relative maps); prescribed: the measured contour motion imposed, the interior fitted")
    parser.add_argument("--gamma", type=float, help=f"H-infinity level of FSDI and NPFSI (default {d['gamma']})")
    parser.add_argument("--process-std", type=float, help="state process noise relative to the measurement (default 0)")
    parser.add_argument("--passes", type=int, help="passes over the frames (default: the method's)")
    parser.add_argument("--bounds", type=float, nargs=2, metavar=("LOW", "HIGH"),
                        help="modulus range relative to theta0 (default 0.05 20)")
    parser.add_argument("--slice", type=int, metavar="K",
                        help="DICOM / NIfTI stacks: slice K, 0-based, sorted by position along the slice normal "
                        "(default: the middle one; see inspect-study)")
    parser.add_argument("--slice-location", dest="slice_location_mm", type=float, metavar="MM",
                        help="DICOM / NIfTI stacks: the slice at this position, mm: a SliceLocation (0020,1041) value "
                        "from the headers or the position along the slice normal (IOP row x column . IPP; NIfTI: "
                        "from the affine), within half the slice spacing; inspect-study lists both")
    parser.add_argument("--venc", type=float, metavar="MM_S",
                        help="phase-contrast DICOM: the VENC in mm/s where the headers lack it")
    parser.add_argument("--series", metavar="UID_OR_NUMBER",
                        help="DICOM folder with several series: the magnitude series to read (SeriesNumber or UID)")
    parser.add_argument("--frame-interval", dest="frame_interval_s", type=float, metavar="S",
                        help="seconds between frames where the input lacks them (no TriggerTime, NIfTI without time unit)")
    parser.add_argument("--infarct-mask", metavar="MASK.nii.gz",
                        help="DICOM / NIfTI input: an infarct label volume (nonzero = scar) in the scanner's "
                        "coordinates, e.g. drawn on the late-gadolinium series; scores the maps and outlines the "
                        "scar's segments on the bull's-eye")
    parser.add_argument("--ed-frame", type=int, metavar="K",
                        help="end-diastole's frame, 0-based (default: meta.json's, else the largest cavity; a stack "
                        "run: from the summed cavity area of its slices)")
    parser.add_argument("--es-frame", type=int, metavar="K",
                        help="end-systole's frame, 0-based (default: meta.json's, else the smallest cavity)")
    if with_range:
        parser.add_argument("--until", choices=STAGE_NAMES, help="stop after this stage (default report)")
        parser.add_argument("--from", dest="from_stage", choices=STAGE_NAMES,
                            help="recompute from this stage on (earlier ones are reused when current)")
        parser.add_argument("--force", action="store_true", default=None, help="recompute every stage")
    level = parser.add_mutually_exclusive_group()
    level.add_argument("-q", "--quiet", action="store_true", help="no stage lines, no progress bars")
    level.add_argument("-v", "--verbose", action="store_true", help="also each stage's settings and fingerprint, and the traceback of an error")


def run_settings(args) -> dict:
    """Defaults < settings file < command line."""
    given = {key: getattr(args, key) for key in RUN_DEFAULTS if getattr(args, key, None) is not None}
    return merge_settings(RUN_DEFAULTS, load_config(args.config) if args.config else None, given)


def _levels(text: str) -> dict[int, str]:
    from elastomap.pipeline.aha import parse_levels

    try:
        return parse_levels(text)
    except ValueError as error:
        raise argparse.ArgumentTypeError(str(error)) from error


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="elastomap", description="Myocardial stiffness maps from cardiac MR motion (LS, EKF, FSDI, NPFSI)."
    )
    parser.add_argument("--debug", action="store_true", help="show full tracebacks instead of one-line errors (as -v does)")
    commands = parser.add_subparsers(dest="command", required=True)

    bench = commands.add_parser("bench", help="run a synthetic benchmark")
    bench_kinds = bench.add_subparsers(dest="benchmark", required=True)
    rect = bench_kinds.add_parser("rect", help="the paper's synthetic experiment (SPEC section 6)")
    rect.add_argument("--method", choices=METHODS, required=True)
    rect.add_argument("--noise", choices=NOISE_KINDS, default="none")
    rect.add_argument("--snr", type=float, default=float("inf"), metavar="DB", help="SNR in dB of the noise")
    rect.add_argument("--seed", type=int, default=0)
    rect.add_argument("--h", type=float, default=2.0, help="node spacing of the structured mesh (2: 224 elements)")
    rect.add_argument("--theta0", type=float, default=75.0, metavar="KPA", help="initial modulus of every element")
    rect.add_argument("--passes", type=int, default=None, help="passes over the frames (default: per method)")
    rect.add_argument("--crb", action="store_true", help="also compute the Cramér-Rao bound per region")
    rect.add_argument("--npfsi-regressor", choices=("estimate", "measured"), default="estimate",
                      help="NPFSI's regressor: its own model-propagated estimate (default, dense), or the "
                      "measurements as the paper's eq. (20) (sparse: cost linear in the mesh, for --h 0.5 and 0.25)")
    rect.add_argument("--npfsi-path", choices=("auto", "sparse", "dense"), default="auto",
                      help="NPFSI implementation (default auto: sparse where the regressor allows it)")
    rect.add_argument("--prior", choices=("none", "smooth", "tv"), default="none",
                      help="prior between neighbour elements: none (the paper's), smooth (graph Laplacian) or "
                      "tv (edge-preserving total variation)")
    rect.add_argument("--prior-weight", type=float, metavar="W",
                      help="its weight W (default: chosen from the data by the evidence of the output-error LS)")
    rect.add_argument("--no-tv-refit", dest="tv_refit", action="store_false",
                      help="with --prior tv and W from the data: keep the TV estimate (default: refit it on its own "
                      "partition, and the filters run two passes with that graph)")
    rect.add_argument("--robust", action="store_true", help="Huber-weighted measurement updates (EKF, NPFSI)")
    rect.add_argument("--log-modulus", action="store_true", help="estimate log(E / theta0) (EKF, NPFSI)")
    rect.add_argument("--initial-state", choices=("measured", "rest"), default=None,
                      help="the filters' start: the first measurement (the paper's) or at rest, known (default: "
                      "rest with --prior or --ls-residual output, else measured)")
    rect.add_argument("--process-std", type=float, metavar="REL",
                      help="state process noise of EKF and NPFSI relative to the measurement noise (default: 0.01 "
                      "with --prior or --ls-residual output, else 0.1)")
    rect.add_argument("--regressor-motion", choices=("filtered", "model"), default=None,
                      help="what EKF and NPFSI linearise their model about: their own state and estimate (the paper's) "
                      "or the model's noise-free motion at the previous pass's estimate (default: model with --prior or "
                      "--ls-residual output, else filtered)")
    rect.add_argument("--ls-residual", choices=("equation", "output"), default="equation",
                      help="what LS fits: the paper's equation error or the measurements against the model's motion")
    rect.add_argument("--json", metavar="FILE", help="write the result as JSON (and the history beside it)")
    rect.add_argument("-q", "--quiet", action="store_true", help="no progress bar")
    run = commands.add_parser("run", help="run the pipeline on a study folder (load .. report)")
    run.add_argument("study", help="a study folder (meta.json, magnitude/, optional velocity_x/ velocity_y/: see README), "
                     "a DICOM folder, or a NIfTI cine (.nii / .nii.gz)")
    run.add_argument("--out", required=True, help="output folder (one subfolder per stage)")
    run.add_argument("--all-slices", action="store_true",
                     help="every slice of a DICOM or NIfTI stack, into OUT/slice-KK/ (slices where the wall is not "
                     "found are skipped with the reason); OUT/slices.csv holds a row per slice")
    run.add_argument("--workers", type=int, help="with --all-slices: worker processes (default: one per core)")
    run.add_argument("--rv-insertion-deg", type=float,
                     help=f"with --all-slices: the anterior RV insertion of every slice, degrees ({ANGLE_CONVENTION}); "
                     "default: found per slice from the RV blood pool beside the septum")
    run.add_argument("--levels", type=_levels, metavar="basal=0-3,mid=4-7,apical=8-11",
                     help="with --all-slices: the AHA level of each slice by its index KK (slices left out are left "
                     "out of the segments); default: thirds of the span along the long axis, the base at the larger "
                     "cavity")
    add_run_settings(run)

    stage = commands.add_parser("stage", help="run one stage on the artifacts of an earlier run, for debugging")
    stage.add_argument("name", choices=STAGE_NAMES, help="the stage to run")
    stage.add_argument("--in", dest="source", required=True, help="output folder of an earlier run")
    stage.add_argument("--out", required=True, help="folder to write (the earlier stages are copied there)")
    add_run_settings(stage, with_range=False)

    inspect = commands.add_parser("inspect", help="what each stage of a run holds: settings, times, key figures")
    inspect.add_argument("out", help="output folder of a run")

    inspect_study = commands.add_parser("inspect-study",
                                        help="what a study folder, DICOM folder or NIfTI file holds, and what run reads")
    inspect_study.add_argument("path", help="study folder, DICOM folder or .nii / .nii.gz file")
    inspect_study.add_argument("--venc", type=float, metavar="MM_S", help="VENC in mm/s for phase series without one")

    batch = commands.add_parser("batch", help="run the pipeline on many studies, on this machine or a Dask cluster")
    batch.add_argument("studies", nargs="+", metavar="STUDY", help="study folders; each writes ROOT/<folder name>/")
    batch.add_argument("--out", required=True, metavar="ROOT",
                       help="cohort folder: one run per study, cohort.csv, cohort.json, cohort.png")
    where = batch.add_mutually_exclusive_group()
    where.add_argument("--workers", type=int, metavar="N", help="worker processes on this machine (default: one per core)")
    where.add_argument("--scheduler", metavar="ADDRESS", help="run on the workers of this Dask scheduler (tcp://host:8786)")
    batch.add_argument("--all-slices", action="store_true", help="one task per slice, into ROOT/<study>/slice-K/")
    add_run_settings(batch)

    phantom = commands.add_parser(
        "phantom", help="render a synthetic ventricle study with a stiff infarct",
        description=f"Render a synthetic short-axis study with a stiff infarct sector. Angles: {ANGLE_CONVENTION}.",
        formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    phantom.add_argument("out", help="study folder to write (an existing one only if elastomap wrote it, or with --force)")
    phantom.add_argument("--force", action="store_true",
                         help="write into an existing folder that is not an elastomap phantom (only the study's own "
                         "files and folders are replaced; nothing else there is deleted)")
    phantom.add_argument("--size", type=int, default=112, help="image size in pixels (square)")
    phantom.add_argument("--spacing", type=float, default=1.0, help="pixel spacing in mm")
    phantom.add_argument("--frames", type=int, default=None,
                         help="number of frames (default 20 of passive filling from frame 0; 25 over the beat with --cycle)")
    phantom.add_argument("--frame-interval", type=float, default=None,
                         help="seconds between frames (default 0.04; 0.034 with --cycle, a beat of 0.85 s)")
    phantom.add_argument("--cycle", action="store_true",
                         help="an ED-triggered heart beat (contraction, relaxation, filling back to ED, Wiggers-like "
                         "cavity pressure) instead of passive filling from rest")
    phantom.add_argument("--infarct-contractility", type=float, default=0.0,
                         help="with --cycle: the infarct's active tension as a fraction of the healthy wall's (0: akinetic)")
    phantom.add_argument("--infarct-center-deg", type=float, default=45.0,
                         help="direction of the infarct's centre, degrees (0 lateral, 90 inferior, 180 septal, "
                         "270 anterior; the default 45 is inferolateral)")
    phantom.add_argument("--infarct-width-deg", type=float, default=80.0, help="angular width of the infarct sector, degrees")
    phantom.add_argument("--infarct-ratio", type=float, default=3.0,
                         help="infarct modulus / normal modulus (1: a healthy control, no infarct)")
    phantom.add_argument("--shape-irregularity", type=float, default=0.0, help="mild non-circularity, 0 to 0.15")
    phantom.add_argument("--endo-radius", type=float, default=None,
                         help=f"reference endocardial radius in mm (default {ENDO_RADIUS_MM:g}; a small one with "
                         "--epi-radius: a hypertrophic wall)")
    phantom.add_argument("--epi-radius", type=float, default=None,
                         help=f"reference epicardial radius in mm (default {EPI_RADIUS_MM:g})")
    phantom.add_argument("--stack", type=int, metavar="K",
                         help="a short-axis stack of K slices, base to apex (the ring narrowing, the same infarct "
                         "sector), as phase-contrast DICOM (OUT/dicom/) and OUT/cine.nii.gz, with OUT/infarct_mask.nii.gz "
                         "and the infarct's AHA segments in "
                         "OUT/truth/segments.json; implies --cycle and --realistic (a cine beat, the RV for the "
                         "segments' orientation)")
    phantom.add_argument("--snr-db", type=float, default=25.0,
                         help="SNR of the magnitude images in dB: 20 log10(rms of the clean image / noise std)")
    phantom.add_argument("--tags", action="store_true", help="SPAMM-like tag lines that move with the tissue")
    phantom.add_argument("--realistic", action="store_true",
                         help="surroundings like a real slice: a right ventricle (at 180 deg), epicardial fat, coil shading")
    phantom.add_argument("--venc", type=float, default=None, help="velocity encoding in mm/s (default: from the motion)")
    phantom.add_argument("--seed", type=int, default=0, help="seed of the image noise")
    phantom.add_argument("-v", "--verbose", action="store_true", help="print the time of each step")
    return parser


def phantom_stack(args, parameters: dict) -> int:
    from pathlib import Path

    from elastomap.pipeline.phantom_stack import make_phantom_stack
    from elastomap.pipeline.progress import ProgressBar

    if args.endo_radius is not None or args.epi_radius is not None:
        raise ValueError("--stack sets each slice's radii (base to apex); leave out --endo-radius and --epi-radius")
    bar = ProgressBar("rendering slices", enabled=sys.stderr.isatty())
    truth = make_phantom_stack(args.out, slices=args.stack, force=args.force, progress=bar, **parameters)
    bar.close()
    scar = [n for n, fraction in truth["infarct_fraction"].items() if fraction >= 0.5]
    print(f"wrote {args.out}: {args.stack} slices as phase-contrast DICOM (dicom/) and a magnitude NIfTI "
          f"(cine.nii.gz), with infarct_mask.nii.gz; the infarct covers most of AHA segment(s) "
          f"{', '.join(scar) or 'none'}\nrun: elastomap run {Path(args.out) / 'dicom'} --all-slices --infarct-mask "
          f"{Path(args.out) / 'infarct_mask.nii.gz'} --out RESULT")
    return 0


def main(argv: list[str] | None = None) -> int:
    """The console script: exit 0 done, 1 some studies of a batch failed or an internal error, 2 bad input,
    130 interrupted. No traceback reaches the user unless ``--debug`` or ``-v`` asks for it."""
    try:
        parser = build_parser()
        args = parser.parse_args(argv)
    except KeyboardInterrupt:
        print("elastomap: interrupted", file=sys.stderr)
        return 130
    show_traceback = args.debug or getattr(args, "verbose", False)
    try:
        with user_warnings(show_traceback):
            return dispatch(args)
    except KeyboardInterrupt as interrupt:
        if show_traceback:
            raise
        print(f"elastomap: {interrupt}" if str(interrupt) else "elastomap: interrupted", file=sys.stderr)
        return 130
    except (ValueError, OSError, RuntimeError) as error:
        if show_traceback:
            raise
        print(f"elastomap: error: {describe_error(error)}", file=sys.stderr)
        return 2
    except Exception as error:  # a bug: say so in one line, the traceback is one flag away
        if show_traceback:
            raise
        print(f"elastomap: internal error ({type(error).__name__}: {error}); rerun with --debug for the traceback "
              "and report it", file=sys.stderr)
        return 1


def describe_error(error: Exception) -> str:
    """One line for the user: OSError's own text names the path it could not use."""
    if isinstance(error, OSError) and error.filename is not None and error.strerror:
        return f"{error.strerror}: {error.filename}"
    return str(error)


@contextlib.contextmanager
def user_warnings(verbose: bool):
    """Python warnings as one clean line each (``warning: ...``), without the source line.

    With ``verbose`` the default format (file and line) is kept, for developers.
    """
    import warnings

    saved = warnings.showwarning
    if not verbose:
        warnings.showwarning = lambda message, *rest, **kw: print(f"warning: {message}", file=sys.stderr)
    try:
        yield
    finally:
        warnings.showwarning = saved


def dispatch(args) -> int:
    if args.command == "bench":
        return bench_rect(args)
    if args.command == "phantom":
        return phantom(args)
    if args.command == "run" and args.all_slices:
        from pathlib import Path

        from elastomap.pipeline.aha import write_aha
        from elastomap.pipeline.batch import run_stack

        log = None if args.quiet else print
        rows = run_stack(args.study, args.out, workers=args.workers, settings=run_settings(args), log=log,
                         verbose=args.verbose)
        write_aha(Path(args.out), rv_insertion_deg=args.rv_insertion_deg, levels=args.levels, log=log)
        return 0 if any(row["status"] == "ok" for row in rows) and all(row["status"] != "failed" for row in rows) else 1
    if args.command == "run" and (args.workers is not None or args.rv_insertion_deg is not None or
                                  args.levels is not None):
        raise ValueError("--workers, --rv-insertion-deg and --levels go with --all-slices: add it, or leave them out")
    if args.command == "run":
        from elastomap.pipeline.run import run_pipeline

        run_pipeline(args.study, args.out, log=None if args.quiet else print, verbose=args.verbose,
                     show_progress=not args.quiet and sys.stderr.isatty(), **run_settings(args))
        return 0
    if args.command == "stage":
        from elastomap.pipeline.run import run_stage

        run_stage(args.name, args.source, args.out, log=None if args.quiet else print, verbose=args.verbose,
                  show_progress=not args.quiet and sys.stderr.isatty(), **run_settings(args))
        return 0
    if args.command == "inspect":
        from elastomap.pipeline.inspect import inspect_run

        print(inspect_run(args.out))
        return 0
    if args.command == "inspect-study":
        from elastomap.pipeline.scanner import inspect_study

        print(inspect_study(args.path, venc=args.venc))
        return 0
    if args.command == "batch":
        from elastomap.pipeline.batch import run_batch

        rows = run_batch(args.studies, args.out, workers=args.workers, scheduler=args.scheduler,
                         all_slices=args.all_slices, settings=run_settings(args),
                         log=None if args.quiet else print, verbose=args.verbose)
        return 0 if all(row["status"] == "ok" for row in rows) else 1
    raise ValueError(f"unknown command {args.command!r}")


def bench_rect(args) -> int:
    from pathlib import Path

    from elastomap.pipeline.artifacts import make_folder
    from elastomap.pipeline.bench import format_table, run_rect, write_json

    if args.json:
        make_folder(Path(args.json).parent, "folder of --json")  # before minutes of identification, not after
    record, history = run_rect(
        args.method,
        args.noise,
        args.snr,
        args.seed,
        h=args.h,
        theta0=args.theta0,
        passes=args.passes,
        crb=args.crb,
        npfsi_regressor=args.npfsi_regressor,
        npfsi_path=args.npfsi_path,
        prior=args.prior,
        prior_weight=args.prior_weight,
        tv_refit=args.tv_refit,
        robust=args.robust,
        log_modulus=args.log_modulus,
        initial_state=args.initial_state,
        process_std=args.process_std,
        regressor_motion=args.regressor_motion,
        ls_residual=args.ls_residual,
        show_progress=not args.quiet and sys.stderr.isatty(),
    )
    print(format_table(record))
    if args.json:
        write_json(record, history, args.json)
    return 0


def phantom(args) -> int:
    from elastomap.pipeline.phantom import make_phantom
    from elastomap.pipeline.progress import ProgressBar

    parameters = dict(
        size=args.size, spacing=args.spacing, frames=args.frames, frame_interval_s=args.frame_interval,
        cycle=args.cycle or args.stack is not None, infarct_contractility=args.infarct_contractility,
        infarct_center_deg=args.infarct_center_deg, infarct_width_deg=args.infarct_width_deg,
        infarct_ratio=args.infarct_ratio, shape_irregularity=args.shape_irregularity, snr_db=args.snr_db,
        tags=args.tags, realistic=args.realistic or args.stack is not None, venc_mm_s=args.venc, seed=args.seed)
    if args.stack is not None:
        return phantom_stack(args, parameters)
    parameters.update(endo_radius_mm=ENDO_RADIUS_MM if args.endo_radius is None else args.endo_radius,
                      epi_radius_mm=EPI_RADIUS_MM if args.epi_radius is None else args.epi_radius)
    bar = ProgressBar("writing frames", enabled=sys.stderr.isatty())
    times = make_phantom(args.out, force=args.force, progress=bar, **parameters)
    bar.close()
    total = sum(times.values())
    frames = args.frames or (CYCLE_FRAMES if args.cycle else 20)
    print(f"wrote {args.out} ({args.size}x{args.size}, {frames} frames{', one beat' if args.cycle else ''}) in {total:.1f} s")
    if args.verbose:
        print("  " + ", ".join(f"{name} {seconds:.2f} s" for name, seconds in times.items()))
    return 0
