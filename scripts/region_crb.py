"""Cramer-Rao bounds on the rect benchmark's region means: what any unbiased estimator can reach.

    python scripts/region_crb.py [--h 2] [--snr 20 30]

Two bounds per region and SNR (Gaussian noise of the benchmark's definition, at the true moduli):
with every element's modulus unknown, the std of the region's mean of the elements,
sqrt(a^T F^-1 a) with a the region's averaging vector; and with the partition known (one modulus
per region, the information B^T F B of the three region indicators B), the std of the region's
modulus. A regularised estimator lies between them: the prior tells it how the moduli vary, not
where the partition is. The normal region's element-wise bound is left out: elements by the fixed
edge are not identifiable one by one (their Fisher information is singular there).
"""
from __future__ import annotations

import argparse

import numpy as np

from elastomap.stages import rect_benchmark as rect
from elastomap.stages.identify.crb import fisher_information
from elastomap.stages.noise import noise_std


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--h", type=float, default=2.0)
    parser.add_argument("--snr", type=float, nargs="+", default=[20.0, 30.0])
    args = parser.parse_args()
    data = rect.simulate(args.h)
    free = np.setdiff1d(np.arange(data.model.n_dofs), data.prescribed)
    problem = rect.identification_problem(data, data.U, data.V)
    regions = data.model.mesh.regions
    B = np.stack([(regions == i).astype(float) for i in range(len(rect.REGIONS))], axis=1)
    print(f"rect h = {args.h:g}, {data.model.mesh.n_elements} elements; std in kPa and % of the truth")
    for snr in args.snr:
        F = fisher_information(problem, data.E, noise_std(data.U[:, free], snr), noise_std(data.V[:, free], snr))
        partition = np.linalg.inv(B.T @ F @ B)
        cells = []
        for i, name in enumerate(rect.REGIONS):
            true = rect.REGION_MODULUS[name]
            known = np.sqrt(partition[i, i])
            text = f"{name} (n = {int(B[:, i].sum())}): partition known {known:.2f} ({100 * known / true:.2f} %)"
            if name != "normal":
                a = B[:, i] / B[:, i].sum()
                elementwise = float(np.sqrt(a @ np.linalg.solve(F, a)))
                text += f", every element unknown {elementwise:.2f} ({100 * elementwise / true:.2f} %)"
            cells.append(text)
        print(f"{snr:g} dB: " + "; ".join(cells))


if __name__ == "__main__":
    main()
