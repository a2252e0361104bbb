"""The dynamic output error's Gauss-Newton ingredients against the mesh size on the ``rect`` benchmark.

    python scripts/bench_output_error.py [--h 4 2 1 0.5] [--frames 200] [--repeats 3] [--dense-max-elements 1000]

For every spacing h, side by side in one run (median seconds of ``--repeats``):

* dense: ``output_error.output_error_normal_equations``, the full Fisher information F (Ne, Ne) and
  the gradient by the tangents of every modulus in modal coordinates (only up to
  ``--dense-max-elements``);
* matrix-free (``output_error_dynamic``): the forward run, the gradient J^T R^-1 r by one adjoint
  sweep, and one Gauss-Newton product F d by a tangent and an adjoint sweep;
* the forward run alone in modal coordinates (``modal.modal_motion``, with its eigendecomposition), which
  the dense path and the filters' reference motion use, beside the substeps' forward run above.

A Gauss-Newton-Krylov step needs one gradient and one product per conjugate-gradient iteration; the
ratio printed is the dense evaluation's seconds over (forward + gradient + 20 products). Data: 30 dB
Gaussian, seed 0, the true moduli perturbed by 10 % (a Gauss-Newton iterate), start at rest.
"""
from __future__ import annotations

import os

for _name in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_name, "1")

import argparse  # noqa: E402
import statistics  # noqa: E402
import time  # noqa: E402

import numpy as np  # noqa: E402


def timed(function, repeats: int):
    times, value = [], None
    for _ in range(repeats):
        start = time.perf_counter()
        value = function()
        times.append(time.perf_counter() - start)
    return statistics.median(times), value


def main(argv=None) -> int:
    from elastomap.stages import rect_benchmark as rect
    from elastomap.stages.identify.bridge import NewmarkBridge
    from elastomap.stages.identify.modal import modal_motion
    from elastomap.stages.identify.output_error import output_error_normal_equations
    from elastomap.stages.identify.output_error_dynamic import DynamicOutputError, noise_and_start
    from elastomap.stages.identify.settings import IdentifierSettings

    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--h", type=float, nargs="+", default=[4.0, 2.0, 1.0, 0.5])
    parser.add_argument("--frames", type=int, default=200)
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--dense-max-elements", type=int, default=1000)
    args = parser.parse_args(argv)
    print(f"{'h':>5} {'Ne':>6} {'dense F, g':>11} {'forward':>9} {'gradient':>9} {'F d':>9} {'ratio':>7} {'modal fwd':>10} "
          f"{'speed-up':>9}  max |g - g_dense| / max |g|")
    for h in args.h:
        data = rect.simulate(h, n_frames=args.frames)
        problem = rect.identification_problem(data, *rect.noisy_measurements(data, "gaussian", 30.0, 0))
        settings = IdentifierSettings(ls_residual="output")
        su, sv, x0 = noise_and_start(problem, settings)
        theta = data.E * np.random.default_rng(1).uniform(0.9, 1.1, problem.n_elements)
        direction = np.random.default_rng(2).normal(size=problem.n_elements)
        forward, model = timed(lambda: DynamicOutputError(problem, theta, x0, su, sv, settings.substeps), args.repeats)
        gradient_s, g = timed(model.gradient, args.repeats)
        product_s, _ = timed(lambda: model.gauss_newton_product(direction), args.repeats)
        modal_s, (U, _, _) = timed(lambda: modal_motion(NewmarkBridge(problem, theta, settings.substeps), x0), args.repeats)
        assert np.abs(U - model.U).max() <= 1e-10 * np.abs(model.U).max()
        dense_text, ratio_text, agree = "-", "-", "-"
        if problem.n_elements <= args.dense_max_elements:
            dense_s, (_, g_dense, _) = timed(lambda: output_error_normal_equations(problem, theta, x0, su, sv,
                                                                                   settings.substeps), args.repeats)
            dense_text = f"{dense_s:.2f}"
            ratio_text = f"{dense_s / (forward + gradient_s + 20 * product_s):.2f}"
            agree = f"{np.abs(g - g_dense).max() / np.abs(g_dense).max():.1e}"
        print(f"{h:>5g} {problem.n_elements:>6} {dense_text:>11} {forward:>9.2f} {gradient_s:>9.2f} {product_s:>9.2f} "
              f"{ratio_text:>7} {modal_s:>10.2f} {forward / modal_s:>9.1f}  {agree}", flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
