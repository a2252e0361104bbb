"""Cramér-Rao bound of an unbiased per-element modulus estimate.

With the measurements y_k = (U_f, V_f)(t_k; theta) + e_k, e_k independent with stds
(sigma_U, sigma_V), the Fisher information is

    F = sum_k  S_U,k^T S_U,k / sigma_U^2 + S_V,k^T S_V,k / sigma_V^2,   S_k = d(U_f, V_f)(t_k) / d theta,

the sensitivities carried through the whole trajectory from the known initial state by the
tangent of the same Newmark scheme that makes the data (``output_error``, in modal coordinates). The bound on the std
of an unbiased estimate of element e is sqrt((F^-1)_ee). Combinations of moduli the data
cannot see make F singular; the elements that take part in them get an infinite bound.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.linalg as la

from elastomap.stages.identify.output_error import output_error_normal_equations
from elastomap.stages.identify.problem import IdentificationProblem


@dataclass(frozen=True)
class CramerRaoBound:
    """Fisher information (Ne, Ne) and the per-element std bound (Ne,) (inf where unidentifiable)."""

    fisher: np.ndarray
    std: np.ndarray


def fisher_information(
    problem: IdentificationProblem, theta: np.ndarray, sigma_u: float, sigma_v: float, *, substeps: int = 10
) -> np.ndarray:
    """F (Ne, Ne) at theta for the noise-free trajectory of ``problem``'s model from its frame-0 state."""
    x0 = np.concatenate([problem.U[0, problem.free], problem.V[0, problem.free]])
    return output_error_normal_equations(problem, theta, x0, sigma_u, sigma_v, substeps)[0]


def cramer_rao_bound(fisher: np.ndarray, *, rtol: float = 1e-10) -> CramerRaoBound:
    """Per-element bound from the Fisher information, inf for elements in its null space."""
    w, V = la.eigh(fisher)
    keep = w > rtol * w[-1]
    variance = (V[:, keep] ** 2) @ (1.0 / w[keep])
    invisible = np.abs(V[:, ~keep]).max(axis=1) > 1e-6 if np.any(~keep) else np.zeros(len(w), bool)
    std = np.sqrt(variance)
    std[invisible] = np.inf
    return CramerRaoBound(fisher, std)
