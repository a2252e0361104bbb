"""What one noise draw of the rect benchmark holds: the three region moduli fitted with the partition known.

    python scripts/region_constant_fit.py --noise poisson --snr 30 --seeds 9 [--h 2]

For each draw: the output-error least squares of one modulus per region (the true partition; the model's
motion through the same Newmark substeps as the identifiers, from the initial state of ``--prior tv``'s
companions), by Gauss-Newton on the tangents of ``output_error_dynamic``, and each modulus's std from that
fit's Fisher information (its Cramer-Rao bound at the estimate). A robustness-sweep cell whose filter misses
a region's truth by many of these stds on the same partition is a fault of the filter, not of the draw.
"""
from __future__ import annotations

import argparse

import numpy as np

from elastomap.stages import rect_benchmark as rect
from elastomap.stages.identify.output_error_dynamic import DynamicOutputError, noise_and_start
from elastomap.stages.identify.settings import IdentifierSettings

ITERATIONS = 8


def region_constant_fit(data, noise: str, snr_db: float, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """(moduli (3,) kPa in rect.REGIONS order, their stds (3,)) for one draw."""
    U, V = rect.noisy_measurements(data, noise, snr_db, seed)
    problem = rect.identification_problem(data, U, V)
    settings = IdentifierSettings(theta0=75.0, prior="tv")
    sigma_u, sigma_v, x0 = noise_and_start(problem, settings)
    indicators = np.stack([(data.model.mesh.regions == label).astype(float) for label in range(len(rect.REGIONS))], axis=1)
    moduli = np.full(len(rect.REGIONS), 75.0)
    for _ in range(ITERATIONS):
        model = DynamicOutputError(problem, indicators @ moduli, x0, sigma_u, sigma_v, settings.substeps)
        columns = [model.tangent(indicators[:, j]) for j in range(len(rect.REGIONS))]
        J = np.stack([np.concatenate([du.ravel() / sigma_u, dv.ravel() / sigma_v]) for du, dv in columns], axis=1)
        residual = np.concatenate([model.residual_u.ravel(), model.residual_v.ravel()])
        information = J.T @ J
        moduli = moduli + np.linalg.solve(information, J.T @ residual)
    return moduli, np.sqrt(np.diag(np.linalg.inv(information)))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--noise", choices=("gaussian", "poisson"), default="gaussian")
    parser.add_argument("--snr", type=float, default=30.0)
    parser.add_argument("--seeds", type=int, nargs="+", default=[0])
    parser.add_argument("--h", type=float, default=2.0)
    args = parser.parse_args()
    data = rect.simulate(args.h)
    truth = [rect.REGION_MODULUS[name] for name in rect.REGIONS]
    print(f"{'draw':<22}" + "".join(f"{name + ' kPa (truth ' + format(t, 'g') + ')':>26}" for name, t in zip(rect.REGIONS, truth)))
    for seed in args.seeds:
        moduli, std = region_constant_fit(data, args.noise, args.snr, seed)
        print(f"{args.noise} {args.snr:g} dB, seed {seed:<3}" + "".join(f"{m:>17.2f} +- {s:<6.2f}" for m, s in zip(moduli, std)),
              flush=True)


if __name__ == "__main__":
    main()
