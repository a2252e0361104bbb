"""FSDI: the H-infinity full-state-derivative-information identifier (paper eqs. (15)-(17)).

Continuous form: theta' = Sigma^-1 A_c^T (x' - B),  Sigma' = A_c^T A_c - gamma^-2 Q,  Sigma(0) = Q0.

Discrete form implemented: one step per frame interval on the integrated regression rows
r_k(theta) = A(T_k) theta - b_k of ``ls`` (A_c theta = x' - B integrated over the interval):

    Sigma_k = Sigma_{k-1} + J_k^T J_k - gamma^-2 Q_k,
    theta_k = theta_{k-1} - Sigma_k^-1 J_k^T r_k(theta_{k-1}),

with the paper's choice Q_k = J_k^T J_k (for which gamma* = 1, eq. (18)), so
Sigma_k = Sigma_{k-1} + (1 - gamma^-2) J_k^T J_k; gamma -> infinity gives recursive least
squares. With ``quadrature="hermite"`` T_k is the Hermite integral of the frames and
J_k = A_k (the paper's linear filter); with ``"model"`` T_k is the model's motion between the
frames at theta_{k-1} and J_k its Gauss-Newton Jacobian (see ``ls``), which makes the filter
exact on noise-free Newmark data. The existence condition Sigma_k > 0 is checked at every
step by its Cholesky factor, which also gives the solve.

The rows are in velocity units, so the prior weight is Q0 = (sigma_b / (prior_std theta0))^2 I
with sigma_b = sqrt(2) sigma_V the noise std of b_k: a Gaussian prior of relative std
prior_std in the rows' units. Each pass restarts Sigma at Q0 around the latest estimate, so
passes converge like Gauss-Newton iterations. With a spatial prior (``priors``) Q0 is
sigma_b^2 times its information, W given or chosen as for the filters
(``ls_regularised.choose_prior``), the TV weights refreshed at each pass.
"""
from __future__ import annotations

import numpy as np
import scipy.linalg as la

from elastomap.stages.identify.equation_error import linearised_rows
from elastomap.stages.identify.filtering import Diverged, PassStart, filter_passes
from elastomap.stages.identify.ls_regularised import choose_prior
from elastomap.stages.identify.priors import parameter_information
from elastomap.stages.identify.problem import DiscreteForm, IdentificationProblem
from elastomap.stages.identify.settings import IdentificationResult, IdentifierSettings, PriorChoice, measurement_noise

DEFAULT_PASSES = 4


def fsdi_step(Sigma: np.ndarray, theta: np.ndarray, J: np.ndarray, r: np.ndarray, gamma: float):
    """One FSDI update on a linearised row block (J (nf, Ne) dense, r (nf,)).

    Returns (Sigma, theta); raises numpy.linalg.LinAlgError when Sigma is not > 0.
    """
    Sigma = Sigma + (1.0 - gamma**-2) * (J.T @ J)
    factor = la.cho_factor(Sigma)
    return Sigma, theta - la.cho_solve(factor, J.T @ r)


def fsdi_prior_information(
    problem: IdentificationProblem, settings: IdentifierSettings, weight: float | None = None, theta: np.ndarray | None = None,
    edge_weights: np.ndarray | None = None,
) -> np.ndarray:
    """Q0 = sigma_b^2 Q0_prior, (Ne, Ne): the prior information of ``priors`` (kPa^-2) in the
    rows' units; (sigma_b / (prior_std theta0))^2 I for prior ``none``. ``theta``: the
    estimate for the TV weights; ``edge_weights``: a refitted partition's fixed ones."""
    _, sigma_v = measurement_noise(problem, settings)
    return 2.0 * sigma_v**2 * parameter_information(problem.model.mesh, settings, weight, theta, edge_weights).toarray()


def identify_fsdi(
    problem: IdentificationProblem, settings: IdentifierSettings, *, progress=None, prior: PriorChoice | None = None
) -> IdentificationResult:
    form = DiscreteForm.build(problem)
    prior = prior or choose_prior(problem, settings)
    diagnostics = {"diverged": False, "reason": ""}
    if prior.weight is not None:
        diagnostics.update(prior.diagnostics)
    Sigma = None

    def begin_pass(start: PassStart) -> np.ndarray:
        nonlocal Sigma
        Sigma = fsdi_prior_information(problem, settings, prior.weight, start.tv_weights_at, prior.edge_weights)
        return start.start.copy()

    def update(k: int, theta: np.ndarray, pass_index: int) -> np.ndarray:
        nonlocal Sigma
        if settings.quadrature == "model" and np.any(theta <= 0):
            raise Diverged(f"non-positive modulus at frame {k} of pass {pass_index + 1}")
        J, r = linearised_rows(form, k, theta, settings)
        try:
            Sigma, theta = fsdi_step(Sigma, theta, J, r, settings.gamma)
        except la.LinAlgError:
            raise Diverged(f"existence condition Sigma > 0 failed at frame {k + 1}") from None
        return theta

    # FSDI's passes continue from the previous estimate, TV or not: its prior carries no mean.
    run = filter_passes(problem, settings, prior, diagnostics, tv=settings.prior == "tv", default_passes=DEFAULT_PASSES,
                        frames=range(problem.n_frames - 1), frame_label=1, begin_pass=begin_pass, update=update,
                        restart_tv=False, progress=progress)
    history = run.history
    E = history[-1] if history else run.last.start
    return IdentificationResult("fsdi", E, np.array(history), diagnostics, settings.to_dict())
