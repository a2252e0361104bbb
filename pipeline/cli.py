"""The ``elastomap`` command line."""
from __future__ import annotations

import argparse
import sys

from stages.identify.settings import METHODS
from stages.noise import NOISE_KINDS


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="elastomap", description="Myocardial stiffness maps from cardiac MR motion (LS, EKF, FSDI, NPFSI)."
    )
    parser.add_argument("--debug", action="store_true", help="show full tracebacks instead of one-line errors")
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
    rect.add_argument("--json", metavar="FILE", help="write the result as JSON (and the history beside it)")
    rect.add_argument("-q", "--quiet", action="store_true", help="no progress bar")
    run = commands.add_parser("run", help="run the pipeline on a study folder")
    run.add_argument("study", help="study folder (SPEC section 4)")
    run.add_argument("--out", required=True, help="output folder (one subfolder per stage)")
    run.add_argument("--until", choices=("load", "segment", "track", "mesh", "sample"), default="sample",
                     help="stop after this stage (identification and the report are not built yet)")
    run.add_argument("--force", action="store_true", help="recompute every stage")
    run.add_argument("--use-mask", action="store_true", help="use myocardium_mask.png as the reference wall")
    run.add_argument("--tracker", choices=("velocity", "flow", "fused"), default="velocity",
                     help="velocity: integrate the phase-contrast maps (most accurate); flow: image motion only; "
                     "fused: registration to images and velocities (torch/kornia)")
    run.add_argument("--element-size-mm", type=float, default=3.0)
    run.add_argument("--element-order", type=int, choices=(1, 2), default=1)
    run.add_argument("-q", "--quiet", action="store_true")

    phantom = commands.add_parser("phantom", help="render a synthetic ventricle study with a stiff infarct")
    phantom.add_argument("out", help="study folder to write (replaced if it exists)")
    phantom.add_argument("--size", type=int, default=112, help="image size in pixels (square)")
    phantom.add_argument("--spacing", type=float, default=1.0, help="pixel spacing in mm")
    phantom.add_argument("--frames", type=int, default=20)
    phantom.add_argument("--frame-interval", type=float, default=0.04, help="seconds between frames")
    phantom.add_argument("--infarct-center-deg", type=float, default=45.0)
    phantom.add_argument("--infarct-width-deg", type=float, default=80.0)
    phantom.add_argument("--infarct-ratio", type=float, default=3.0, help="infarct modulus / normal modulus")
    phantom.add_argument("--shape-irregularity", type=float, default=0.0, help="mild non-circularity, 0 to 0.15")
    phantom.add_argument("--snr-db", type=float, default=25.0)
    phantom.add_argument("--tags", action="store_true", help="SPAMM-like tag lines that move with the tissue")
    phantom.add_argument("--venc", type=float, default=None, help="velocity encoding in mm/s (default: from the motion)")
    phantom.add_argument("--seed", type=int, default=0)
    phantom.add_argument("-v", "--verbose", action="store_true", help="print the time of each step")
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        if args.command == "bench":
            return bench_rect(args)
        if args.command == "phantom":
            return phantom(args)
        if args.command == "run":
            from pipeline.run import run_pipeline

            run_pipeline(args.study, args.out, until=args.until, force=args.force, use_mask=args.use_mask,
                         tracker=args.tracker, element_size_mm=args.element_size_mm,
                         element_order=args.element_order, log=None if args.quiet else print)
            return 0
    except (ValueError, FileNotFoundError, RuntimeError) as error:
        if args.debug:
            raise
        print(f"elastomap: error: {error}", file=sys.stderr)
        return 2
    return 0


def bench_rect(args) -> int:
    from pipeline.bench import format_table, run_rect, write_json

    record, history = run_rect(
        args.method,
        args.noise,
        args.snr,
        args.seed,
        h=args.h,
        theta0=args.theta0,
        passes=args.passes,
        crb=args.crb,
        show_progress=not args.quiet and sys.stderr.isatty(),
    )
    print(format_table(record))
    if args.json:
        write_json(record, history, args.json)
    return 0


def phantom(args) -> int:
    from pipeline.phantom import make_phantom
    from pipeline.progress import ProgressBar

    bar = ProgressBar("writing frames", enabled=sys.stderr.isatty())
    times = make_phantom(
        args.out,
        size=args.size,
        spacing=args.spacing,
        frames=args.frames,
        frame_interval_s=args.frame_interval,
        infarct_center_deg=args.infarct_center_deg,
        infarct_width_deg=args.infarct_width_deg,
        infarct_ratio=args.infarct_ratio,
        shape_irregularity=args.shape_irregularity,
        snr_db=args.snr_db,
        tags=args.tags,
        venc_mm_s=args.venc,
        seed=args.seed,
        progress=bar,
    )
    bar.close()
    total = sum(times.values())
    print(f"wrote {args.out} ({args.size}x{args.size}, {args.frames} frames) in {total:.1f} s")
    if args.verbose:
        print("  " + ", ".join(f"{name} {seconds:.2f} s" for name, seconds in times.items()))
    return 0
