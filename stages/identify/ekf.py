"""Extended Kalman filter on the augmented state z = (x, theta) (paper eqs. (11)-(14)).

Discrete form implemented, frame k -> k+1 (x = (U_f, V_f), H = [I 0]):

* predict: the mean follows the model, x^-_{k+1} = f(x^+_k, theta^+_k), with f the
  ``substeps`` Newmark steps of ``bridge`` (eq. (11) without noise; theta constant), and
  P^- = Phi P^+ Phi^T + diag(Q_v, 0) with Phi = [[df/dx, df/dtheta], [0, I]] the exact
  Jacobian of those Newmark steps (their tangent, carried through the substeps). (The
  Jacobian of a single trapezoidal step over the frame interval is ten times cheaper but
  misrepresents the modes above the frame rate; measured at 30 dB it more than doubled
  the median element error, so it is not offered.)
  Block form: with P = [[Pxx, Pxt], [Ptx, Ptt]] and Phi = [[Jx, Jt], [0, I]],
  Pxt^- = Jx Pxt + Jt Ptt, Pxx^- = (Jx Pxx + Jt Ptx) Jx^T + Pxt^- Jt^T, Ptt^- = Ptt.
* update with y_{k+1} = x_{k+1} + e (eq. (12)): S = Pxx^- + R_e, L L^T = S (Cholesky),
  W = L^-1 P^-[x, :], z^+ = z^- + W^T L^-1 (y - x^-), P^+ = P^- - W^T W, symmetrised:
  the standard update written as one symmetric downdate; no inverse is formed.
  theta^+ is then projected onto ``bounds``.

Weights: R_e = diag(sigma_U^2 I, sigma_V^2 I) (given or estimated from the data),
Q_v = (process_std)^2 R_e, P0 = diag(R_e, (prior_std theta0)^2 I).

Options beyond the paper: P0 = diag(P0_x, Q0^-1) with Q0 the spatial prior of ``priors``
(``prior``, ``prior_weight``; with ``"tv"`` each of the ``TV_PASSES`` passes restarts at
theta0 with the TV weights of the previous pass's estimate) and P0_x, x0 from
``initial_state``; Huber-weighted updates (``robust``, see ``robust``); the parameter block in
log-modulus form (``log_modulus``, see ``parametrisation``). ``negative_updates`` in the
diagnostics counts the updates after which some modulus was <= 0 before the projection.
"""
from __future__ import annotations

import numpy as np
import scipy.linalg as la

from elastomap.stages.identify.filtering import DEFAULT_PASSES, Diverged, PassStart, filter_passes, reference_motion, transition
from elastomap.stages.identify.ls_regularised import choose_prior
from elastomap.stages.identify.parametrisation import ModulusParametrisation
from elastomap.stages.identify.priors import error_std, initial_state_prior, parameter_information
from elastomap.stages.identify.problem import IdentificationProblem
from elastomap.stages.identify.robust import huber_weights
from elastomap.stages.identify.settings import IdentificationResult, IdentifierSettings, PriorChoice, measurement_noise


def ekf_predict(P: np.ndarray, Jx: np.ndarray, Jt: np.ndarray, Qx: np.ndarray) -> np.ndarray:
    """P^- of the block form above; P (n, n), Jx (nx, nx), Jt (nx, Ne), Qx (nx,) diagonal."""
    nx = Jx.shape[0]
    Pxx, Pxt, Ptt = P[:nx, :nx], P[:nx, nx:], P[nx:, nx:]
    out = np.empty_like(P)
    cross = Jx @ Pxt + Jt @ Ptt
    xx = (Jx @ Pxx + Jt @ Pxt.T) @ Jx.T + cross @ Jt.T
    xx = 0.5 * (xx + xx.T)
    xx[np.diag_indices(nx)] += Qx
    out[:nx, :nx] = xx
    out[:nx, nx:] = cross
    out[nx:, :nx] = cross.T
    out[nx:, nx:] = Ptt
    return out


def ekf_update(z: np.ndarray, P: np.ndarray, y: np.ndarray, R: np.ndarray):
    """Measurement update with H = [I 0], R (nx,) diagonal: returns (z, P).

    P^+ = P^- - W^T W is one symmetric rank-nx downdate (BLAS syrk on one triangle, then
    mirrored): half the flops of the general product.
    """
    nx = len(y)
    S = P[:nx, :nx].copy()
    S[np.diag_indices(nx)] += R
    L = la.cholesky(S, lower=True)
    W = la.solve_triangular(L, P[:nx, :], lower=True)
    z = z + W.T @ la.solve_triangular(L, y - z[:nx], lower=True)
    # P is symmetric, so the transpose of a copy is the Fortran-ordered array syrk updates in place.
    P = la.blas.dsyrk(-1.0, W, beta=1.0, c=np.array(P, order="C").T, trans=1, overwrite_c=1)
    lower = np.tril_indices(len(P), -1)
    P[lower] = P.T[lower]
    return z, P.T


def identify_ekf(
    problem: IdentificationProblem, settings: IdentifierSettings, *, progress=None, prior: PriorChoice | None = None
) -> IdentificationResult:
    nf = problem.n_free
    nx = 2 * nf
    sigma_u, sigma_v = measurement_noise(problem, settings)
    R = np.concatenate([np.full(nf, sigma_u**2), np.full(nf, sigma_v**2)])
    Qx = settings.process_std**2 * R
    param = ModulusParametrisation(settings.theta0, settings.log_modulus)
    lo, hi = param.bounds(settings.bounds)
    x0, P0x = initial_state_prior(problem, settings, R)
    prior = prior or choose_prior(problem, settings)
    diagnostics = {"diverged": False, "reason": "", "noise_std": [sigma_u, sigma_v], "negative_updates": 0}
    if prior.weight is not None:
        diagnostics.update(prior.diagnostics)
    downweighted = []
    P = Q0 = motion = None

    def begin_pass(start: PassStart) -> np.ndarray:
        nonlocal P, Q0, motion
        Q0 = param.information(parameter_information(problem.model.mesh, settings, prior.weight, start.tv_weights_at, prior.edge_weights))
        P = la.block_diag(np.diag(P0x), la.inv(Q0.toarray()))
        motion = reference_motion(problem, settings, x0, start.reference)
        return np.concatenate([x0, param.parameter(start.start)])

    def update(k: int, z: np.ndarray, pass_index: int) -> np.ndarray:
        nonlocal P
        x_pred, Jx, Jt = transition(problem, k, np.concatenate([z[:nx], param.modulus(z[nx:])]), settings.substeps, motion)
        z = np.concatenate([x_pred, z[nx:]])
        P = ekf_predict(P, Jx, Jt * param.slope(z[nx:]), Qx)
        y = problem.measurement(k + 1)
        R_k = R
        if settings.robust:
            w = huber_weights(y - z[:nx], np.sqrt(np.diag(P)[:nx] + R))
            downweighted.append(float(np.mean(w < 1)))
            R_k = R / w
        try:
            z, P = ekf_update(z, P, y, R_k)
        except la.LinAlgError:
            raise Diverged(f"innovation covariance lost positive definiteness at frame {k + 1}") from None
        return z

    run = filter_passes(problem, settings, prior, diagnostics, tv=settings.prior == "tv", default_passes=DEFAULT_PASSES,
                        frames=range(problem.n_frames - 1), frame_label=1, begin_pass=begin_pass, update=update,
                        modulus=param.modulus, bounds=(lo, hi), count_negative=not settings.log_modulus,
                        progress=progress)
    history, z, start = run.history, run.z, run.last.start
    E = history[-1] if history else start
    std = posterior_std = None
    if P is not None:
        std = param.modulus_std(param.parameter(E), error_std(P[nx:, nx:], Q0.toarray(), z[nx:] - param.parameter(start)))
        posterior_std = param.modulus_std(param.parameter(E), np.sqrt(np.clip(np.diag(P)[nx:], 0, None)))
    if downweighted:
        diagnostics["huber_downweighted"] = float(np.mean(downweighted))
    diagnostics["at_bounds"] = int(np.count_nonzero((param.parameter(E) <= lo) | (param.parameter(E) >= hi)))
    return IdentificationResult("ekf", E, np.array(history), diagnostics, settings.to_dict(), std, posterior_std)
