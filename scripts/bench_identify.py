"""Median time per frame of each identifier against a plain dense reference of the same update.

    python scripts/bench_identify.py [--h 2 1] [--frames 8]

For every method the structured update (block forms, Cholesky solves, symmetric downdates)
and the dense reference (explicit inverses, full matrices; ``stages.identify.dense_reference``)
run side by side on the same benchmark states, in one process, and the medians are printed
with their ratio. The model's motion between frames and its Jacobian: in modal coordinates
(``modal``, what the EKF and the dense NPFSI use) against the tangent pushed through every
substep (``dense_reference.ekf_transition``). The EKF's whole frame (motion, Jacobian,
prediction, update) is timed both ways: the structured one against the plain reference.
"""
from __future__ import annotations

import argparse
import os
import time

import numpy as np

from elastomap.stages import rect_benchmark as rect  # noqa: E402
from elastomap.stages.identify import dense_reference as ref  # noqa: E402
from elastomap.stages.identify.ekf import ekf_predict, ekf_update  # noqa: E402
from elastomap.stages.identify.equation_error import linearised_rows  # noqa: E402
from elastomap.stages.identify.filtering import transition  # noqa: E402
from elastomap.stages.identify.fsdi import fsdi_step  # noqa: E402
from elastomap.stages.identify.npfsi import npfsi_predict, npfsi_update  # noqa: E402
from elastomap.stages.identify.problem import DiscreteForm  # noqa: E402
from elastomap.stages.identify.settings import IdentifierSettings  # noqa: E402


def timed(fn, *args):
    start = time.perf_counter()
    out = fn(*args)
    return time.perf_counter() - start, out


def bench(h: float, n_frames: int) -> list[tuple[str, float, float]]:
    data = rect.simulate(h)
    U, V = rect.noisy_measurements(data, "gaussian", 30.0, 0)
    P = rect.identification_problem(data, U, V)
    nf, ne = P.n_free, P.n_elements
    nx, n = 2 * nf, 2 * nf + ne
    rng = np.random.default_rng(0)
    R = np.full(nx, 1e-4)
    W = 1e-2 * R
    A = rng.standard_normal((n, n)) / np.sqrt(n)
    Pcov = A @ A.T + np.eye(n)
    frames = np.linspace(20, P.n_frames - 3, n_frames).astype(int)
    settings = IdentifierSettings()
    form = DiscreteForm.build(P)
    rows = {"model motion + tangent": [], "model motion + tangent dense": [], "ekf frame": [], "ekf frame dense": [],
            "ekf": [], "ekf dense": [], "npfsi": [], "npfsi dense": [],
            "fsdi": [], "fsdi dense": [], "ls rows": []}
    for k in frames:
        z = np.concatenate([P.measurement(k), data.E])
        t, (x_pred, Jx, Jt) = timed(transition, P, k, z, settings.substeps)
        rows["model motion + tangent"].append(t)
        t_ref, _ = timed(ref.ekf_transition, P, k, z, settings.substeps)
        rows["model motion + tangent dense"].append(t_ref)
        Phi = np.block([[Jx, Jt], [np.zeros((ne, nx)), np.eye(ne)]])
        y = P.measurement(k + 1)
        rows["ekf"].append(timed(lambda: ekf_update(np.concatenate([x_pred, z[nx:]]), ekf_predict(Pcov, Jx, Jt, W), y, R))[0])
        rows["ekf dense"].append(timed(ref.ekf_step, z, Pcov, Phi, x_pred, y, R, W)[0])
        rows["ekf frame"].append(t + rows["ekf"][-1])
        rows["ekf frame dense"].append(t_ref + rows["ekf dense"][-1])
        Sigma = np.linalg.inv(Pcov)

        def structured():
            zz, S, _ = npfsi_update(z, Sigma, y, 1 / R, 1 / 9)
            lu = __import__("scipy.linalg", fromlist=["lu_factor"]).lu_factor(Jx)
            from scipy.linalg import lu_solve

            return npfsi_predict(S, Jt, 1 / W, lambda X: lu_solve(lu, X.T, trans=1).T)

        def dense():
            zz, Pp, _ = ref.hinf_update(z, Pcov, y, R, 1 / 9)
            return ref.hinf_predict(Pp, Phi, W)

        rows["npfsi"].append(timed(structured)[0])
        rows["npfsi dense"].append(timed(dense)[0])
        t_rows, (J, r) = timed(linearised_rows, form, k, data.E, settings)
        rows["ls rows"].append(t_rows)
        Sig = np.eye(ne)
        rows["fsdi"].append(timed(fsdi_step, Sig, data.E, J, r, 3.0)[0])
        rows["fsdi dense"].append(timed(ref.fsdi_step, Sig, data.E, J, r, 3.0)[0])
    return [(name, float(np.median(v))) for name, v in rows.items()], (nf, ne, n)


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--h", type=float, nargs="+", default=[2.0, 1.0])
    parser.add_argument("--frames", type=int, default=6)
    args = parser.parse_args(argv)
    threads = os.environ.get("OPENBLAS_NUM_THREADS") or os.environ.get("OMP_NUM_THREADS") or "default"
    print(f"{os.cpu_count()} cores, BLAS threads {threads}, load average {os.getloadavg()[0]:.1f}")
    for h in args.h:
        results, (nf, ne, n) = bench(h, args.frames)
        med = dict(results)
        print(f"\nh = {h:g}: {ne} elements, {nf} free dofs, augmented state n = {n}; median seconds per frame")
        print(f"{'step':<26}{'structured':>12}{'dense ref':>12}{'ratio':>8}")
        print(f"{'LS/FSDI rows + tangent':<26}{med['ls rows']:>12.4f}{'(shared)':>12}")
        for name, label in (("model motion + tangent", "model motion + Jacobian"), ("ekf", "EKF predict + update"),
                            ("ekf frame", "EKF whole frame"), ("npfsi", "NPFSI update"), ("fsdi", "FSDI update")):
            a, b = med[name], med[name + " dense"]
            print(f"{label:<26}{a:>12.4f}{b:>12.4f}{b / a:>8.1f}")


if __name__ == "__main__":
    main()
