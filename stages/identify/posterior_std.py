"""The regularised estimate's per-element rms error at scale, without the dense posterior covariance.

``priors.error_std`` gives sqrt(diag(P F P) + b^2) with P = (F + Q)^-1 (Ne, Ne), the spread of the estimate
over the noise (the sandwich P F P) and its bias b = P Q (theta - theta0). At scale P is never formed:

* F is replaced by F~ = F_qs + Z D Z^T: the quasi-static Fisher information (``quasi_static_fisher``), which
  holds F's element-scale information, corrected on a coarse space B (Ne, k) -- the partition's region
  indicators, else the constant field -- where F_qs misses the smooth near-resonant information
  (D = B^T F B - B^T F_qs B from k exact products F B, Z = B (B^T B)^-1, so B^T F~ B = B^T F B exactly).
  One-off checks at h = 2 (30 dB, seed 0; this std over the dense one, 5th / 50th / 95th percentile over the
  elements): the refit's region-constant prior 0.87 / 0.90 / 0.97 (with F_qs alone 3x: the error lives in the
  regions' levels), the TV prior at W = 91.5 0.83 / 0.96 / 1.11, the +-2 std coverage of the errors the dense
  one's (100 % and 97.8 %). On the h = 4 mesh, elements as large as the wavelength, up to 1.4x: the
  quasi-static response is an element-scale one.
* P~ = (F~ + Q)^-1 is applied by solves: (F_qs + Q)^-1 by the preconditioner's inner conjugate gradients
  (``output_error_gn.QuasiStaticPreconditioner``), the rank-k correction by Woodbury.
* diag(P~ F~ P~) is the mean square of P~ s over ``STD_SAMPLES`` samples s with covariance F~
  (``QuasiStaticFisher.sources`` plus Z L xi with D = L L^T): its relative error is sqrt(2 / samples) of the
  variance, half that of the std.
"""
from __future__ import annotations

import numpy as np

from elastomap.stages.identify.linalg import factor_positive_definite
from elastomap.stages.identify.output_error_dynamic import DynamicOutputError, noise_and_start
from elastomap.stages.identify.output_error_gn import HESSIAN_SUBSTEPS, QuasiStaticPreconditioner
from elastomap.stages.identify.problem import IdentificationProblem
from elastomap.stages.identify.quasi_static_fisher import QuasiStaticFisher
from elastomap.stages.identify.settings import IdentifierSettings

STD_SAMPLES = 64


def rms_error_std(problem: IdentificationProblem, settings: IdentifierSettings, theta: np.ndarray, Q,
                  coarse: np.ndarray, *, samples: int = STD_SAMPLES, seed: int = 0) -> np.ndarray:
    """The rms error (Ne,) kPa of the estimate theta (Ne,) with the prior precision Q (sparse (Ne, Ne)) and the
    coarse space ``coarse`` (Ne, k) (module docstring)."""
    sigma_u, sigma_v, x0 = noise_and_start(problem, settings)
    motion = DynamicOutputError(problem, theta, x0, sigma_u, sigma_v, settings.substeps, sweeps=False)
    hessian = DynamicOutputError(problem, theta, x0, sigma_u, sigma_v, min(settings.substeps, HESSIAN_SUBSTEPS))
    fisher = QuasiStaticFisher(problem, theta, motion.U, motion.V, sigma_u, sigma_v)
    Q = Q.tocsc()
    inner = QuasiStaticPreconditioner(fisher, Q, factor_positive_definite(Q))
    B = np.asarray(coarse, dtype=np.float64).reshape(len(theta), -1)
    FB = np.column_stack([hessian.gauss_newton_product(column) for column in B.T])
    D = B.T @ FB - B.T @ fisher.columns(B)
    D = 0.5 * (D + D.T)
    values, vectors = np.linalg.eigh(D)
    L = vectors * np.sqrt(np.clip(values, 0.0, None))  # F's extra information on the coarse space, D = L L^T
    Z = B @ np.linalg.inv(B.T @ B)
    ZL = Z @ L  # (Ne, k): F~ = F_qs + ZL ZL^T

    def base_solve(V):
        return np.column_stack([inner.solve(v) for v in V.T])

    solved_ZL = base_solve(ZL)
    capacitance = np.eye(ZL.shape[1]) + ZL.T @ solved_ZL

    def posterior(V):
        """P~ V for V (Ne, p): Woodbury on (F_qs + Q) + ZL ZL^T."""
        first = base_solve(V)
        return first - solved_ZL @ np.linalg.solve(capacitance, ZL.T @ first)

    rng = np.random.default_rng(seed)
    draws = fisher.sources(rng.standard_normal((fisher.rank * fisher.n_free, samples)))
    draws += ZL @ rng.standard_normal((ZL.shape[1], samples))
    spread = np.mean(posterior(draws) ** 2, axis=1)
    bias = posterior((Q @ (theta - settings.theta0))[:, None])[:, 0]
    return np.sqrt(spread + bias**2)
