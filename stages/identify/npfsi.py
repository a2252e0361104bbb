"""NPFSI: the H-infinity noise-perturbed full-state-information identifier (paper eqs. (19)-(21)).

Derived from the H-infinity full-information filter in information form (Didinsky, Pan and
Basar, Automatica 31(9), 1995, doi:10.1016/0005-1098(95)00046-Z), because eq. (21) as printed
is ambiguous. The augmented system, linear in z = (x, theta) for a given regressor, is

    z_{k+1} = Phi_k z_k + (u_k, 0) + (w_k, 0),   Phi_k = [[Jx_k, Gamma_k], [0, I]],
    y_k     = [I 0] z_k + e_k.

Two regressors (``npfsi_regressor``):

* ``"measured"`` -- the paper's eq. (20) literally: A_c on the measured trajectory (Hermite
  interpolant of the frames); Jx = e^{F dt} (block-scalar), Gamma_k, u_k the exact transition
  of eq. (8) over the interval (``DiscreteForm.transition``). Data-only and sparse-friendly,
  but A_c(y) = -m^-1 G(y) applies the stiffness to the measurement noise; at nu = 0.49 the
  volumetric part of the noise strain is weighted by lambda/mu ~ 50 and the regressor is
  dominated by noise (errors in variables): on the benchmark the estimate collapses at
  30 dB already (see README).
* ``"estimate"`` (default) -- A_c on the filter's own estimate: the state is predicted by
  the model's Newmark motion from z^+_k (``bridge``, as the EKF) and Phi_k is the exact
  Jacobian of that motion (Jx = d x_{k+1} / d x_k, Gamma_k = d x_{k+1} / d theta): the
  extended form of the same H-infinity filter.

The criterion (eq. (19), discrete):

    sup  sum_k |theta - theta_k|^2_Q / ( sum_k |w_k|^2_{W^-1} + sum_k |e_k|^2_{R^-1}
                                          + |theta - theta0|^2_{Q0} + |x_0 - y_0|^2_{Q1} ) < gamma^2.

Its solution, with Sigma the information matrix (the inverse of the H-infinity "covariance"):

    update:   Sigma^+_k = Sigma^-_k + H^T R^-1 H - gamma^-2 L^T Q L      (must be > 0)
              z^+_k = z^-_k + (Sigma^+_k)^-1 H^T R^-1 (y_k - H z^-_k)   (eq. (20))
    predict:  z^-_{k+1} = Phi_k z^+_k + (u_k, 0)
              Sigma^-_{k+1} = (Phi_k (Sigma^+_k)^-1 Phi_k^T + diag(W, 0))^-1,

H = [I 0], L = [0 I]. In the paper's continuous-time eq. (21) these are the terms
-Sigma Abar - Abar^T Sigma (propagation), +H^T R^-1 H - gamma^-2 L^T Q L (the paper prints
diag(I, -gamma^2 Q): the gamma^-2 here is the one that makes gamma -> infinity the Kalman
filter), and -Sigma diag(W, 0) Sigma (the state disturbance). The prediction is done in
information form without forming a covariance:

    Sigma~ = Phi^-T Sigma^+ Phi^-1,   Sigma^- = Sigma~ - Sigma~[:, x] (W^-1 + Sigma~[x, x])^-1 Sigma~[x, :],

with Phi^-1 = [[e^{-F dt}, -e^{-F dt} Gamma], [0, I]] and e^{-F dt} block-scalar. The existence
condition Sigma^+_k > 0 is tested at every step by its Cholesky factor (which also gives
the update); when it fails the filter stops and reports the frame.

Weights: R = diag(sigma_U^2 I, sigma_V^2 I), W = process_std^2 R, Q1 = R^-1,
Q0 = (prior_std theta0)^-2 I. The estimation-error weight Q, by ``q_form``:

* ``"information"`` (default): Q_k = error_weight * (the marginal information about theta
  that measurement k brings), the discrete counterpart of the paper's Q = Sigma_2^T Sigma_2
  (and of FSDI's Q = A_c^T A_c). The marginal information of theta then grows by
  (1 - error_weight / gamma^2) times the Kalman gain of information at each step, so the
  existence condition holds for every gamma^2 > error_weight (gamma* = 1 for the default
  weight 1), and the H-infinity filter is a Kalman filter that keeps a fraction
  error_weight / gamma^2 of every step's parameter information in reserve.
* ``"fixed"``: Q = error_weight Q0 I, a constant weight; the existence condition then
  fails as soon as the data bring less than gamma^-2 Q per frame, and is reported.

Options beyond the paper, as in ``ekf``: the parameter block of Sigma(0) is the spatial prior
Q0 of ``priors`` (TV: ``TV_PASSES`` IRLS passes, each restarting at theta0), the state block
and x0 from ``initial_state`` (Q1 = P0_x^-1), Huber-weighted updates (``robust``: R^-1 times the
weights, the innovation std from Sigma^-), and the log-modulus parameter block (``log_modulus``).

This module is the dense information form. With the measured regressor Sigma keeps sparse
blocks, and ``identify_npfsi`` hands the run to ``npfsi_sparse`` (``npfsi_path``).
"""
from __future__ import annotations

import numpy as np
import scipy.linalg as la

from elastomap.stages.identify.filtering import DEFAULT_PASSES, Diverged, PassStart, existence_failure, filter_passes, reference_motion
from elastomap.stages.identify.filtering import transition as model_transition
from elastomap.stages.identify.linalg import ExistenceError
from elastomap.stages.identify.ls_regularised import choose_prior
from elastomap.stages.identify.parametrisation import ModulusParametrisation
from elastomap.stages.identify.priors import error_std, initial_state_prior, parameter_information
from elastomap.stages.identify.problem import DiscreteForm, IdentificationProblem
from elastomap.stages.identify.robust import huber_weights
from elastomap.stages.identify.settings import IdentificationResult, IdentifierSettings, PriorChoice, measurement_noise


def marginal_information_gain(Sigma: np.ndarray, R_inv: np.ndarray) -> np.ndarray:
    """Information about theta that adding H^T R^-1 H to Sigma brings, (Ne, Ne).

    The marginal information of theta is the Schur complement
    Sigma_tt - Sigma_tx Sigma_xx^-1 Sigma_xt; the gain is its increase.
    """
    nx = len(R_inv)
    Sxx, Sxt = Sigma[:nx, :nx], Sigma[:nx, nx:]
    try:
        before = la.solve_triangular(la.cholesky(Sxx, lower=True), Sxt, lower=True)
    except la.LinAlgError:
        # The motion's information block lost definiteness (seen with --process-std 0, which leaves the
        # states no process noise): the filter cannot go on, which is the existence condition's failure.
        raise ExistenceError("the motion states' block of the information matrix is not positive definite "
                             "(with --process-std 0 the states have no process noise; try 0.01)") from None
    Sxx_post = Sxx.copy()
    Sxx_post[np.diag_indices(nx)] += R_inv
    after = la.solve_triangular(la.cholesky(Sxx_post, lower=True), Sxt, lower=True)
    gain = before.T @ before - after.T @ after
    return 0.5 * (gain + gain.T)


def npfsi_update(z, Sigma, y, R_inv, error_weight, *, q_form="information"):
    """Measurement update in information form: returns (z, Sigma^+, cho_factor).

    ``error_weight`` is gamma^-2 Q: a matrix (Ne, Ne) or scalar times I for
    ``q_form="fixed"``; for ``q_form="information"`` it is the scalar c in
    gamma^-2 Q_k = c * (the step's marginal information gain about theta).
    """
    nx = len(y)
    subtract = error_weight * marginal_information_gain(Sigma, R_inv) if q_form == "information" else None
    Sigma = Sigma.copy()
    Sigma[np.diag_indices(nx)] += R_inv
    if subtract is None:
        idx = np.arange(nx, len(z))
        Sigma[idx, idx] -= error_weight
    else:
        Sigma[nx:, nx:] -= subtract
    try:
        factor = la.cho_factor(Sigma, lower=True)
    except la.LinAlgError as error:
        raise ExistenceError(str(error)) from None
    rhs = np.zeros(len(z))
    rhs[:nx] = R_inv * (y - z[:nx])
    return z + la.cho_solve(factor, rhs), Sigma, factor


def inverse_free_transition(X: np.ndarray, phi: float, decay: float, nf: int) -> np.ndarray:
    """X e^{-F dt} for X (..., 2nf): e^{-F dt} = [[I, -phi/decay I], [0, I/decay]]."""
    out = np.empty_like(X)
    out[..., :nf] = X[..., :nf]
    out[..., nf:] = (X[..., nf:] - phi * X[..., :nf]) / decay
    return out


def npfsi_predict(Sigma, Gamma, W_inv, inverse_state_transition):
    """Information-form prediction: Sigma^- from Sigma^+ (n, n), Phi = [[Jx, Gamma], [0, I]].

    ``inverse_state_transition(X)`` returns X Jx^-1 for X (m, nx).
    """
    nx = Gamma.shape[0]
    # B = Sigma Phi^-1 (columns), then Sigma~ = Phi^-T B (rows).
    B = np.empty_like(Sigma)
    B[:, :nx] = inverse_state_transition(Sigma[:, :nx])
    B[:, nx:] = Sigma[:, nx:] - B[:, :nx] @ Gamma
    T = np.empty_like(Sigma)
    T[:nx, :] = inverse_state_transition(B[:nx, :].T).T
    T[nx:, :] = B[nx:, :] - Gamma.T @ T[:nx, :]
    T = 0.5 * (T + T.T)
    if W_inv is None:
        return T
    C = T[:nx, :nx].copy()
    C[np.diag_indices(nx)] += W_inv
    L = la.cholesky(C, lower=True)
    Z = la.solve_triangular(L, T[:nx, :], lower=True)
    out = T - Z.T @ Z
    return 0.5 * (out + out.T)


def identify_npfsi(
    problem: IdentificationProblem, settings: IdentifierSettings, *, progress=None, prior: PriorChoice | None = None
) -> IdentificationResult:
    from elastomap.stages.identify.npfsi_sparse import choose_path, identify_npfsi_sparse

    if choose_path(settings, 2 * problem.n_free + problem.n_elements) == "sparse":
        return identify_npfsi_sparse(problem, settings, progress=progress, prior=prior)
    form = DiscreteForm.build(problem)
    nf, ne = problem.n_free, problem.n_elements
    nx = 2 * nf
    sigma_u, sigma_v = measurement_noise(problem, settings)
    R = np.concatenate([np.full(nf, sigma_u**2), np.full(nf, sigma_v**2)])
    R_inv = 1.0 / R
    W_inv = 1.0 / (settings.process_std**2 * R) if settings.process_std > 0 else None
    q0 = (settings.prior_std * settings.theta0) ** -2
    if settings.q_form == "information":
        error_weight = settings.error_weight / settings.gamma**2
    else:
        error_weight = settings.error_weight * q0 / settings.gamma**2
    param = ModulusParametrisation(settings.theta0, settings.log_modulus)
    lo, hi = param.bounds(settings.bounds)
    measured = settings.npfsi_regressor == "measured"
    transitions = [form.transition(k) for k in range(problem.n_frames - 1)] if measured else None
    free_inverse = lambda X: inverse_free_transition(X, form.phi_dt, form.decay_dt, nf)  # noqa: E731
    x0, P0x = initial_state_prior(problem, settings, R)
    prior = prior or choose_prior(problem, settings)
    diagnostics = {"diverged": False, "reason": "", "noise_std": [sigma_u, sigma_v], "path": "dense",
                   "negative_updates": 0}
    if prior.weight is not None:
        diagnostics.update(prior.diagnostics)
    downweighted = []
    factor = Sigma = Sigma_post = Q0 = motion = reference_lu = None

    def begin_pass(start: PassStart) -> np.ndarray:
        nonlocal Sigma, Q0, motion, reference_lu
        reference_lu = None
        Q0 = param.information(parameter_information(problem.model.mesh, settings, prior.weight, start.tv_weights_at, prior.edge_weights))
        Sigma = la.block_diag(np.diag(1.0 / P0x), Q0.toarray())
        motion = reference_motion(problem, settings, x0, start.reference)
        return np.concatenate([x0, param.parameter(start.start)])

    def update(k: int, z: np.ndarray, pass_index: int) -> np.ndarray:
        nonlocal Sigma, Sigma_post, factor, reference_lu
        if k > 0:  # the prediction from frame k - 1
            modulus = param.modulus(z[nx:])
            if measured:
                Gamma, u = transitions[k - 1]
                z = np.concatenate([form.propagate_free(z[:nx]) + Gamma @ modulus + u, z[nx:]])
                Sigma = npfsi_predict(Sigma_post, Gamma * param.slope(z[nx:]), W_inv, free_inverse)
            else:
                x_pred, Jx, Gamma = model_transition(problem, k - 1, np.concatenate([z[:nx], modulus]), settings.substeps,
                                                     motion)
                z = np.concatenate([x_pred, z[nx:]])
                # Linearised about a fixed reference, Jx is the same every frame: factored once a pass.
                lu = reference_lu if reference_lu is not None else la.lu_factor(Jx)
                if motion is not None:
                    reference_lu = lu
                Sigma = npfsi_predict(Sigma_post, Gamma * param.slope(z[nx:]), W_inv,
                                      lambda X: la.lu_solve(lu, X.T, trans=1).T)
        y = problem.measurement(k)
        R_inv_k = R_inv
        if settings.robust:
            P_xx = la.cho_solve(la.cho_factor(Sigma), np.eye(len(z), nx))[:nx]
            w = huber_weights(y - z[:nx], np.sqrt(np.diag(P_xx) + R))
            downweighted.append(float(np.mean(w < 1)))
            R_inv_k = R_inv * w
        try:
            z, Sigma_post, factor = npfsi_update(z, Sigma, y, R_inv_k, error_weight, q_form=settings.q_form)
        except ExistenceError:
            raise Diverged(existence_failure(k, pass_index)) from None
        return z

    run = filter_passes(problem, settings, prior, diagnostics, tv=settings.prior == "tv", default_passes=DEFAULT_PASSES,
                        frames=range(problem.n_frames),
                        begin_pass=begin_pass, update=update, modulus=param.modulus, bounds=(lo, hi),
                        count_negative=not settings.log_modulus, progress=progress)
    history, start = run.history, run.last.start
    E = history[-1] if history else start
    std = posterior_std = None
    if factor is not None and not diagnostics["diverged"]:
        cols = np.zeros((nx + ne, ne))
        cols[nx:, :] = np.eye(ne)
        P_tt = la.cho_solve(factor, cols)[nx:, :]
        std = param.modulus_std(param.parameter(E), error_std(P_tt, Q0.toarray(), param.parameter(E) - param.parameter(start)))
        posterior_std = param.modulus_std(param.parameter(E), np.sqrt(np.clip(np.diag(P_tt), 0, None)))
    if downweighted:
        diagnostics["huber_downweighted"] = float(np.mean(downweighted))
    diagnostics["at_bounds"] = int(np.count_nonzero((param.parameter(E) <= lo) | (param.parameter(E) >= hi)))
    return IdentificationResult("npfsi", E, np.array(history), diagnostics, settings.to_dict(), std, posterior_std)
