"""The four identifiers in their quasi-static form, for the ventricle.

The heart's wall fills over hundreds of milliseconds while its slowest elastic mode (the
wall's breathing, about 280 rad/s for 75 kPa, 1.05e-6 kg/mm^3) is far faster, so the
inertial and damping terms of paper eq. (3) are negligible and each frame k is in
equilibrium: K(theta) U_k = R_k. Nothing about the paper's identifiers needs the inertia
except the absolute scale (SPEC section 9), which here comes from the cavity pressure.

Boundary, by what the study holds (``StaticProblem.mode``):

* ``"pressure"`` -- a free body: the cavity pressure p_k on the endocardium, the epicardium
  traction-free, every node's equations hold and nothing is prescribed. K annihilates the
  rigid motions (K r = 0), and the pressure on a closed contour is self-equilibrated, so the
  heart's bulk motion cannot bias E: the model's displacement is the solution orthogonal
  (mass-weighted) to the rigid modes, and the data are compared after the same projection.
  Absolute moduli.
* ``"boundary"`` -- no load is known: the measured displacement of the endo- and epicardial
  nodes is prescribed and the interior nodes' equations hold (K_ii u_i = -K_ib u_b). Only
  ratios of moduli are determined; the scale stays at the prior's (theta0).

Forms implemented (y_k the measured displacement on the dofs where the equations hold,
rigid part removed for the free body; h_k(theta) the model's; H_k = dh_k/dtheta by the same
factorisation, dh/dtheta_e = -K^-1 G_e(u)):

* LS, paper eq. (10) without inertia: the equation error G(U_k) theta = R_k stacked over the
  frames, theta = argmin sum_k |G(U_k) theta - R_k|^2; with no load the rows are homogeneous
  and the mean modulus is fixed at theta0.
  With ``ls_residual="output"`` LS fits the output error instead, the filters' criterion over all
  frames at once: theta = argmin sum_k |y_k - h_k(theta)|^2 / sigma_U^2 + |theta - theta0|^2_Lambda0
  (Lambda0 the filters' prior), by Levenberg-Marquardt on the Gauss-Newton normal equations
  (``identify_static_output_ls``). The noisy displacement then never enters a regressor.
* FSDI, eqs. (16)-(17) on the same rows, one step per frame:
  Sigma_k = Sigma_{k-1} + (1 - gamma^-2) G_k^T G_k, theta_k = theta_{k-1} - Sigma_k^-1 G_k^T r_k.
* EKF, eqs. (11)-(14) on the augmented state (U, theta): with no dynamics between
  equilibria the predicted state is h_k(theta), so the update reduces exactly to the
  parameter-only form with the state's process noise added to the measurement noise:
  Lambda_k = Lambda_{k-1} + H_k^T R^-1 H_k, theta_k = theta_{k-1} + Lambda_k^-1 H_k^T R^-1 (y_k - h_k),
  R = sigma_U^2 (1 + process_std^2) I, Lambda_0 = (prior_std theta0)^-2 I.
* NPFSI, the H-infinity filter of ``npfsi`` in the same reduction:
  Sigma_k = Sigma_{k-1} + H_k^T R^-1 H_k - gamma^-2 Q_k with Q_k from ``q_form``, the
  existence condition Sigma_k > 0 tested by Cholesky at every frame.

With ``update_iterations`` > 1 the EKF and NPFSI relinearise h_k within each update (the
iterated filter, Gauss-Newton on that frame's criterion), which removes most of the bias a
single linearisation at a far-off theta leaves when the infarct is several times stiffer
than theta0.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.linalg as la
import scipy.sparse.linalg as spla

from elastomap.stages.fem.assembly import ElasticModel, pressure_load
from elastomap.stages.fem.mesh import boundary_edges, edges_within
from elastomap.stages.identify.filtering import Diverged, PassStart, existence_failure, filter_passes
from elastomap.stages.identify.linalg import ExistenceError, pseudo_inverse
from elastomap.stages.identify.ls_regularised import DAMPING_START, damped_step, record_iteration
from elastomap.stages.identify.priors import error_std
from elastomap.stages.identify.problem import estimate_noise_std
from elastomap.stages.identify.settings import IdentificationResult, PriorChoice, check_estimate
from elastomap.stages.wall_settings import WallSettings

MODES = ("pressure", "boundary")
# A fit whose rms misfit exceeds twice the noise it assumed is refitted at its misfit: white noise of the
# assumed size leaves a misfit of about that size (a little less: the parameters absorb some).
MISFIT_LIMIT = 2.0


@dataclass(frozen=True)
class StaticProblem:
    """Quasi-static identification data.

    Attributes
    ----------
    model : ElasticModel
    U : ndarray, shape (T, n_dofs)
        Measured displacement (mm) relative to the unloaded reference frame 0.
    loads : ndarray, shape (T, n_dofs), or None
        Nodal forces (mN) at each frame; None when no load is known (``"boundary"`` mode).
    frames : ndarray of int
        Frames used (default: 1 .. T-1).
    """

    model: ElasticModel
    U: np.ndarray
    loads: np.ndarray | None = None
    frames: np.ndarray | None = None

    def __post_init__(self):
        n = self.model.n_dofs
        U = np.asarray(self.U, dtype=np.float64)
        if U.ndim != 2 or U.shape[1] != n or len(U) < 2:
            raise ValueError(f"U must have shape (frames >= 2, {n}), got {U.shape}")
        if not np.all(np.isfinite(U)):
            raise ValueError("U holds NaN or inf")
        object.__setattr__(self, "U", U)
        if self.loads is not None:
            loads = np.asarray(self.loads, dtype=np.float64)
            if loads.shape != U.shape or not np.all(np.isfinite(loads)):
                raise ValueError(f"loads must be finite with the shape of U {U.shape}, got {loads.shape}")
            object.__setattr__(self, "loads", loads)
        frames = np.arange(1, len(U)) if self.frames is None else np.asarray(self.frames, dtype=np.int64)
        if len(frames) == 0 or frames.min() < 0 or frames.max() >= len(U):
            raise ValueError(f"frames must index the {len(U)} frames")
        object.__setattr__(self, "frames", frames)

    @property
    def mode(self) -> str:
        return "boundary" if self.loads is None else "pressure"

    @property
    def n_elements(self) -> int:
        return self.model.mesh.n_elements


def pressure_problem(model: ElasticModel, U: np.ndarray, pressure_kpa: np.ndarray | None) -> StaticProblem:
    """The ventricle's problem: cavity pressure (T,) kPa on the mesh's ``endo`` edges, or none."""
    if pressure_kpa is None:
        return StaticProblem(model, U)
    pressure_kpa = np.asarray(pressure_kpa, dtype=np.float64)
    if pressure_kpa.shape != (len(U),):
        raise ValueError(f"pressure_kpa must hold one value per frame ({len(U)}), got shape {pressure_kpa.shape}")
    edges = edges_within(boundary_edges(model.mesh), model.mesh.boundary["endo"])
    if len(edges) == 0:
        raise ValueError("the mesh has no endocardial edges to carry the cavity pressure")
    unit = pressure_load(model.mesh, edges, 1.0)
    return StaticProblem(model, U, loads=pressure_kpa[:, None] * unit[None, :])


def rigid_modes(nodes: np.ndarray) -> np.ndarray:
    """Translations x, y and the infinitesimal rotation about the centroid, (2N, 3) interleaved."""
    X = nodes - nodes.mean(axis=0)
    modes = np.zeros((2 * len(nodes), 3))
    modes[0::2, 0] = 1.0
    modes[1::2, 1] = 1.0
    modes[0::2, 2] = -X[:, 1]
    modes[1::2, 2] = X[:, 0]
    return modes


def rigid_pins(nodes: np.ndarray) -> np.ndarray:
    """Three dofs (interleaved numbering) whose fixing removes the rigid motions: both at the
    first node, and at the node farthest from it the one a rotation about the first moves most."""
    d = nodes - nodes[0]
    far = int(np.argmax(np.hypot(d[:, 0], d[:, 1])))
    # A rotation about node 0 moves node ``far`` along (-dy, dx).
    component = 0 if abs(d[far, 1]) >= abs(d[far, 0]) else 1
    return np.array([0, 1, 2 * far + component])


class StaticModel:
    """Equilibrium solutions and their sensitivities for one modulus estimate theta (Ne,)."""

    def __init__(self, problem: StaticProblem, theta: np.ndarray):
        self.problem = problem
        model = problem.model
        K = model.stiffness(theta)
        n = model.n_dofs
        if problem.mode == "pressure":
            self.rows = np.arange(n)
            weights = model.mass(lumped=True).diagonal()
            self._modes = rigid_modes(model.mesh.nodes)
            self.constraint = self._modes * weights[:, None]  # W r, (n, 3)
            self._gram = self._modes.T @ self.constraint  # r^T W r, (3, 3)
            self._pins = rigid_pins(model.mesh.nodes)
            self._kept = np.setdiff1d(self.rows, self._pins)
            K = K.tocsr()
            self._lu = spla.splu(K[self._kept][:, self._kept].tocsc(), permc_spec="MMD_AT_PLUS_A",
                                 options={"SymmetricMode": True})
            self.prescribed = np.array([], dtype=np.int64)
        else:
            boundary = np.union1d(model.mesh.boundary["endo"], model.mesh.boundary["epi"])
            self.prescribed = np.sort(np.concatenate([2 * boundary, 2 * boundary + 1]))
            self.rows = np.setdiff1d(np.arange(n), self.prescribed)
            self._K_ib = K[self.rows][:, self.prescribed]
            self._lu = spla.splu(K[self.rows][:, self.rows].tocsc(), permc_spec="MMD_AT_PLUS_A",
                                 options={"SymmetricMode": True})

    def solve(self, rhs: np.ndarray) -> np.ndarray:
        """K^-1 on the rows where the equations hold (rigid-free for the free body), rhs (m,) or (m, c).

        The free body's K is singular; its solution is the one W-orthogonal to the rigid modes r,
        i.e. of the bordered system [[K, W r], [(W r)^T, 0]] [u, l] = [rhs, 0]. That system is
        solved by its pieces, which keeps the factor sparse and symmetric: l = (r^T W r)^-1 r^T rhs
        takes out the part of rhs that no deformation balances (none for a pressure on a closed
        contour or an element force, which are self-equilibrated), K u = rhs - W r l with three
        dofs pinned against rigid motion (their reactions then vanish), and u's rigid part is
        projected out.
        """
        if self.problem.mode == "boundary":
            return self._lu.solve(rhs)
        modes, W, gram = self._modes, self.constraint, self._gram
        balanced = rhs - W @ np.linalg.solve(gram, modes.T @ rhs)
        u = np.zeros_like(balanced)
        u[self._kept] = self._lu.solve(balanced[self._kept])
        return u - modes @ np.linalg.solve(gram, W.T @ u)

    def displacement(self, k: int) -> np.ndarray:
        """Full-dof model displacement at frame k (prescribed dofs hold the measurement)."""
        P = self.problem
        u = np.array(P.U[k])
        if P.mode == "pressure":
            u = self.solve(P.loads[k])
        else:
            u[self.rows] = self.solve(-(self._K_ib @ P.U[k, self.prescribed]))
        return u

    def predict(self, k: int) -> tuple[np.ndarray, np.ndarray]:
        """(h_k (m,), H_k (m, Ne) dense): the model's displacement on the rows and its tangent."""
        return self._with_tangent(self.displacement(k))

    def load_response(self, load: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """``predict`` for the free body under the nodal forces ``load`` (n_dofs,) mN, not a frame's."""
        return self._with_tangent(self.solve(load))

    def _with_tangent(self, u: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        G = self.problem.model.g_matrix(u)[self.rows]
        return u[self.rows], -self.solve(G.toarray())


def measured_rows(problem: StaticProblem) -> np.ndarray:
    """y_k for every frame (T, m): rigid part removed (free body) or the interior dofs."""
    model = problem.model
    if problem.mode == "pressure":
        weights = model.mass(lumped=True).diagonal()
        modes = rigid_modes(model.mesh.nodes)
        gram = modes.T @ (weights[:, None] * modes)
        coeffs = la.solve(gram, modes.T @ (weights[:, None] * problem.U.T))
        return problem.U - (modes @ coeffs).T
    return problem.U[:, StaticModel(problem, np.ones(problem.n_elements)).rows]


def load_shape_noise_std(series: np.ndarray, courses: np.ndarray) -> float | None:
    """Noise std of a measured series (T, m) whose true part is a combination of the load courses (T, r).

    A linear wall in quasi-static equilibrium moves, at every dof, as the loads do: U_k = sum_j c_j(k) u_j
    for load time courses c_j (the cavity pressure's rise, the twitch), whatever the moduli. What a
    per-dof least-squares fit on those courses leaves is noise and model error: sigma^2 = |residual|^2 /
    (m (T - r)). Unlike the 4th temporal differences, it sees the smooth drift of a displacement
    integrated from noisy velocity (a random walk). None when the frames do not outnumber the courses.
    """
    series = np.asarray(series, dtype=np.float64)
    T, r = np.asarray(courses).reshape(len(series), -1).shape
    if T <= r:
        return None
    residual = load_shape_residual(series, courses)
    return float(np.sqrt(np.sum(residual**2) / (series.shape[1] * (T - r))))


def load_shape_residual(series: np.ndarray, courses: np.ndarray) -> np.ndarray:
    """What a per-dof least-squares fit of ``series`` (T, m) on the load ``courses`` (T, r) leaves, (T, m)."""
    courses = np.asarray(courses, dtype=np.float64).reshape(len(series), -1)
    coefficients, *_ = np.linalg.lstsq(courses, series, rcond=None)
    return series - courses @ coefficients


CORRELATION_BIN_MM = 2.0
MAX_CORRELATION_NODES = 800


def correlated_count(residual: np.ndarray, nodes: np.ndarray) -> float:
    """How many nodes' errors move together: the mean over nodes of sum_j rho(|x_i - x_j|), >= 1.

    ``residual`` (T, 2N) interleaved, the error's samples (``load_shape_residual``); ``nodes`` (N, 2) mm.
    rho is the error's empirical correlation binned by distance (CORRELATION_BIN_MM), cut at its first
    non-positive bin. Correlated errors carry fewer independent measurements than dofs: an image tracker
    whose patches span centimetres errs alike over them (the DIS flow on a cycle phantom: 0.6 at 12 mm),
    and treating such errors as white overstates the data's information by about this count (the
    effective sample size of spatial statistics). At most MAX_CORRELATION_NODES nodes (an even subset)
    enter the estimate.
    """
    r = np.asarray(residual, dtype=np.float64).reshape(len(residual), -1, 2)
    nodes = np.asarray(nodes, dtype=np.float64)
    step = max(1, int(np.ceil(len(nodes) / MAX_CORRELATION_NODES)))
    r, nodes = r[:, ::step], nodes[::step]
    variance = float(np.mean(np.sum(r**2, axis=2)))
    if not variance > 0:
        return 1.0
    covariance = np.einsum("tic,tjc->ij", r, r) / len(r)
    distance = np.hypot(*(nodes[:, None, :] - nodes[None, :, :]).transpose(2, 0, 1))
    bins = (distance / CORRELATION_BIN_MM).astype(int)
    others = ~np.eye(len(nodes), dtype=bool)  # a node's own error counts once, as 1
    counts = np.bincount(bins[others], minlength=bins.max() + 1)
    rho = np.bincount(bins[others], weights=covariance[others], minlength=bins.max() + 1) / np.maximum(counts, 1) / variance
    falls = (rho <= 0) & (counts > 0)  # the first bin with pairs whose errors no longer agree
    cut = int(np.argmax(falls)) if np.any(falls) else len(rho)
    rho[cut:] = 0.0
    return float(max(1.0, 1.0 + np.mean(np.where(others, rho[bins], 0.0).sum(axis=1))))


def load_course(problem: StaticProblem) -> np.ndarray:
    """The time course (F, 1) of the problem's one load shape (the cavity pressure) over its frames."""
    return np.linalg.svd(problem.loads[problem.frames], full_matrices=False)[0][:, :1]


def displacement_noise_std(problem: StaticProblem, settings: WallSettings, courses: np.ndarray | None = None,
                           series: np.ndarray | None = None) -> float:
    """sigma_U: given, or the larger of the data's noise and the model error floor ``model_error`` x the
    rms measured displacement.

    The data's noise: with a known load, what the load's time course leaves unexplained
    (``load_shape_noise_std``; ``courses`` (T, r) over the problem's frames, default the loads' own
    course; ``series`` (F, 2N) default the measured rows, or those rows weighed and mixed as the identifier
    sees them), raised by the square root of the number of nodes whose errors move together
    (``correlated_count``: correlated errors are fewer measurements); without a load, the white noise
    of the 4th temporal differences. Tracked displacement is an
    integral of velocity, so its error drifts smoothly and the 4th differences see little of it; and a
    coarse mesh cannot represent the motion exactly. A filter told the data are better than that fits
    the error with wild moduli.
    """
    if settings.measurement_std is not None:
        return float(settings.measurement_std[0])
    if series is None:
        series = measured_rows(problem)[problem.frames]
    rms = float(np.sqrt(np.mean(series**2))) or 1.0
    estimate = None
    if courses is None and problem.loads is not None:
        courses = load_course(problem)
    if courses is not None:
        estimate = load_shape_noise_std(series, courses)
        if estimate is not None and problem.mode == "pressure":
            # The same residual again (one small least-squares fit): its spatial correlation.
            estimate *= np.sqrt(correlated_count(load_shape_residual(series, courses), problem.model.mesh.nodes))
    if estimate is None:
        estimate = estimate_noise_std(series) if len(series) >= 6 else 0.0
    return max(estimate, settings.model_error * rms, 1e-6 * rms)


def _equation_rows(problem: StaticProblem, k: int, rows: np.ndarray):
    """(G_k (m, Ne) dense, R_k (m,)) of the equilibrium G(U_k) theta = R_k on ``rows``."""
    G = problem.model.g_matrix(problem.U[k])[rows].toarray()
    R = np.zeros(len(rows)) if problem.loads is None else problem.loads[k, rows]
    return G, R


def identify_static_ls(problem: StaticProblem, settings: WallSettings, *, progress=None) -> IdentificationResult:
    rows = StaticModel(problem, np.full(problem.n_elements, settings.theta0)).rows
    ne = problem.n_elements
    N = np.zeros((ne, ne))
    rhs = np.zeros(ne)
    for i, k in enumerate(problem.frames):
        G, R = _equation_rows(problem, k, rows)
        N += G.T @ G
        rhs += G.T @ R
        if progress is not None:
            progress(i + 1, len(problem.frames))
    solve, n_null = pseudo_inverse(0.5 * (N + N.T))
    if problem.mode == "pressure":
        theta0 = np.full(ne, settings.theta0)
        theta = theta0 + solve(rhs - N @ theta0)
    else:
        # Homogeneous rows: min theta^T N theta subject to mean(theta) = theta0, by its KKT
        # system (N is singular exactly when the data fit a modulus field perfectly).
        kkt = np.block([[N, np.ones((ne, 1))], [np.ones((1, ne)), np.zeros((1, 1))]])
        rhs_kkt = np.concatenate([np.zeros(ne), [ne * settings.theta0]])
        theta = la.lstsq(kkt, rhs_kkt)[0][:ne]
    diagnostics = {"diverged": False, "reason": check_estimate(theta, int(problem.frames[-1]), 0), "invisible_directions": n_null}
    diagnostics["diverged"] = bool(diagnostics["reason"])
    return IdentificationResult("ls", theta, theta[None, :], diagnostics, settings.to_dict())


OUTPUT_LS_TRIES = 12  # Levenberg-Marquardt solves per iteration before LS stops


def single_load(problem: StaticProblem) -> tuple[np.ndarray, np.ndarray] | None:
    """(c (T,), f (n_dofs,)) with loads_k = c_k f exactly (one load shape, as a cavity pressure's), else None."""
    if problem.loads is None:
        return None
    loads = problem.loads
    f = loads[int(np.argmax(np.abs(loads).sum(axis=1)))]
    if not np.any(f):
        return None
    c = loads @ f / (f @ f)
    if np.abs(loads - np.outer(c, f)).max() > 1e-12 * np.abs(f).max():
        return None
    return c, f


def output_misfit(problem: StaticProblem, theta: np.ndarray, y: np.ndarray, r_inv: float, *, tangent: bool):
    """(F, g, chi^2) of the output error at theta: F = sum r_inv H^T H, g = sum r_inv H^T (y - h);
    without ``tangent`` only chi^2 (F and g None).

    A linear wall under one load shape f moves as its course does: h_k = c_k h_f and H_k = c_k H_f, so
    one solve with its tangent serves every frame (a cavity pressure's 19 frames: 19 times fewer)."""
    model = StaticModel(problem, theta)
    shape = single_load(problem)
    if shape is not None:
        c = shape[0][problem.frames]
        if tangent:
            h, H = model.load_response(shape[1])
        else:
            h = model.solve(shape[1])[model.rows]
        residual = y[problem.frames] - np.outer(c, h)
        chi2 = r_inv * float(np.sum(residual * residual))
        if not tangent:
            return None, None, chi2
        return r_inv * float(c @ c) * gram(H), r_inv * (H.T @ (residual.T @ c)), chi2
    ne = problem.n_elements
    F = np.zeros((ne, ne)) if tangent else None
    g = np.zeros(ne) if tangent else None
    chi2 = 0.0
    for k in problem.frames:
        if tangent:
            h, H = model.predict(k)
            F += r_inv * gram(H)
            g += r_inv * (H.T @ (y[k] - h))
        else:
            h = model.displacement(k)[model.rows]
        chi2 += r_inv * float((y[k] - h) @ (y[k] - h))
    return F, g, chi2


def rms_misfit(problem: StaticProblem, theta: np.ndarray) -> float:
    """Rms difference (mm) of the measured rows and the model's displacement at theta over the problem's
    frames (``output_misfit``'s chi^2 at unit weight); NaN where theta is not a positive, finite field."""
    if not np.all(np.isfinite(theta)) or np.any(theta <= 0):
        return float("nan")
    y = measured_rows(problem)
    chi2 = output_misfit(problem, theta, y, 1.0, tangent=False)[2]
    return float(np.sqrt(chi2 / (len(problem.frames) * y.shape[1])))


def gaussian_prior_information(problem: StaticProblem, settings: WallSettings) -> np.ndarray:
    """The Gaussian prior's information (Ne, Ne) kPa^-2: (prior_std theta0)^-2 times the kernel's inverse."""
    return (settings.prior_std * settings.theta0) ** -2 * spatial_prior_precision(problem.model.mesh.centroids(),
                                                                                   settings.prior_length)


def output_error_map(problem: StaticProblem, information, theta0: np.ndarray, start: np.ndarray, r_inv: float,
                     bounds: tuple, *, iterations: int, tries: int, on_step):
    """Levenberg-Marquardt on the output error's Gauss-Newton normal equations under the prior information
    ``information(theta)`` (Ne, Ne) kPa^-2 centred on theta0 (Ne,), taken at the current estimate before each step
    (fixed for a Gaussian prior, reweighted for TV), from ``start`` (Ne,) kPa, projected onto ``bounds`` (kPa):
    at most ``iterations`` steps of at most ``tries`` damped solves each. ``on_step(iteration, theta, moved)``
    books each accepted step and says whether it converged. Returns (theta, (F, g, chi2) there, converged: a step
    converged or none descended)."""
    y = measured_rows(problem)
    theta = np.asarray(start, dtype=np.float64).copy()
    F, g, chi2 = output_misfit(problem, theta, y, r_inv, tangent=True)
    damping = DAMPING_START
    for it in range(iterations):
        Q = information(theta)
        prior_term = lambda c, Q=Q: (c - theta0) @ Q @ (c - theta0)
        criterion = lambda c, prior_term=prior_term: output_misfit(problem, c, y, r_inv, tangent=False)[2] + prior_term(c)
        candidate, damping = damped_step(F + Q, g - Q @ (theta - theta0), theta, chi2 + prior_term(theta), criterion,
                                         damping, bounds, tries=tries)
        if candidate is None:
            return theta, (F, g, chi2), True  # no descent along ever shorter steps: converged
        moved = np.linalg.norm(candidate - theta)
        theta = candidate
        F, g, chi2 = output_misfit(problem, theta, y, r_inv, tangent=True)
        if on_step(it, theta, moved):
            return theta, (F, g, chi2), True
    return theta, (F, g, chi2), False


def identify_static_output_ls(problem: StaticProblem, settings: WallSettings, *, progress=None,
                              prior_information: np.ndarray | None = None) -> IdentificationResult:
    """LS on the output error with the filters' prior (module docstring; ``prior_information`` (Ne, Ne) kPa^-2
    in place of the Gaussian one when given), Levenberg-Marquardt (``output_error_map``) from theta0."""
    ne = problem.n_elements
    sigma_u = displacement_noise_std(problem, settings)
    Lambda0 = gaussian_prior_information(problem, settings) if prior_information is None else prior_information
    lo, hi = settings.bounds[0] * settings.theta0, settings.bounds[1] * settings.theta0
    theta0 = np.full(ne, float(settings.theta0))
    history = []
    diagnostics = {"diverged": False, "reason": "", "noise_std": sigma_u, "ls_residual": "output"}

    def on_step(iteration: int, theta: np.ndarray, moved: float) -> bool:
        return record_iteration(history, diagnostics, theta, moved, iteration, settings.max_iterations, progress)

    theta, (F, _, chi2), _ = output_error_map(problem, lambda theta: Lambda0, theta0, theta0, 1.0 / sigma_u**2, (lo, hi),
                                              iterations=settings.max_iterations, tries=OUTPUT_LS_TRIES, on_step=on_step)
    reason = check_estimate(theta, int(problem.frames[-1]), 0)
    n_rows = measured_rows(problem).shape[1]
    diagnostics.update(diverged=bool(reason), reason=reason, chi2_per_measurement=chi2 / (len(problem.frames) * n_rows))
    std = error_std(la.cho_solve(la.cho_factor(F + Lambda0), np.eye(ne)), Lambda0, theta - theta0)
    diagnostics["at_bounds"] = int(np.count_nonzero((theta <= lo) | (theta >= hi)))
    history = np.array(history) if history else theta[None, :]
    return IdentificationResult("ls", theta, history, diagnostics, settings.to_dict(), std)


def identify_static_fsdi(problem: StaticProblem, settings: WallSettings, *, progress=None) -> IdentificationResult:
    ne = problem.n_elements
    theta = np.full(ne, float(settings.theta0))
    rows = StaticModel(problem, theta).rows
    sigma_u = displacement_noise_std(problem, settings)
    # Noise std of a row: K(theta0) applied to white displacement noise, averaged over the rows.
    K = problem.model.stiffness(theta)[rows]
    sigma_row = sigma_u * float(np.sqrt(K.multiply(K).sum(axis=1).mean()))
    diagnostics = {"diverged": False, "reason": "", "noise_std": sigma_u}
    Sigma = None

    def begin_pass(start: PassStart) -> np.ndarray:
        nonlocal Sigma
        Sigma = (sigma_row / (settings.prior_std * settings.theta0)) ** 2 * np.eye(ne)
        return start.start.copy()

    def update(k: int, theta: np.ndarray, pass_index: int) -> np.ndarray:
        nonlocal Sigma
        G, R = _equation_rows(problem, k, rows)
        Sigma = Sigma + (1.0 - settings.gamma**-2) * (G.T @ G)
        try:
            factor = la.cho_factor(Sigma)
        except la.LinAlgError:
            raise Diverged(f"existence condition Sigma > 0 failed at frame {k}") from None
        return theta - la.cho_solve(factor, G.T @ (G @ theta - R))

    run = filter_passes(problem, settings, PriorChoice(None), diagnostics, default_passes=1, frames=problem.frames,
                        begin_pass=begin_pass, update=update, progress=progress)
    theta, history = run.z, run.history
    return IdentificationResult("fsdi", theta, np.array(history), diagnostics, settings.to_dict())


def spatial_prior_precision(centroids: np.ndarray, length: float, *, nugget: float = 0.05) -> np.ndarray:
    """Inverse correlation of the moduli, (Ne, Ne): identity for ``length`` 0, otherwise the
    inverse of exp(-d^2 / (2 length^2)) (d the distance of element centroids, in mesh units)
    with a ``nugget`` of independent variation, so that the prior is proper and well conditioned.
    """
    ne = len(centroids)
    if length <= 0:
        return np.eye(ne)
    d2 = ((centroids[:, None, :] - centroids[None, :, :]) ** 2).sum(axis=-1)
    C = (1 - nugget) * np.exp(-d2 / (2 * length**2)) + nugget * np.eye(ne)
    factor = la.cho_factor(C)
    return la.cho_solve(factor, np.eye(ne))


def gram(H: np.ndarray) -> np.ndarray:
    """H^T H, (Ne, Ne), by BLAS syrk on one triangle (half the flops of the product), mirrored."""
    out = la.blas.dsyrk(1.0, H.T)  # H.T is Fortran-ordered: no copy, and syrk forms (H.T)(H.T)^T
    lower = np.tril_indices(len(out), -1)
    out[lower] = out.T[lower]
    return out


def _filter(method: str, problem: StaticProblem, settings: WallSettings, progress,
            prior_information: np.ndarray | None = None, reference: np.ndarray | None = None) -> IdentificationResult:
    """EKF and NPFSI in information form (see the module docstring), with ``prior_information`` (Ne, Ne)
    kPa^-2 in place of the Gaussian prior's when given, linearised about ``reference`` (Ne,) kPa when given
    (``reference_linearisation``), else about the current estimate."""
    ne = problem.n_elements
    sigma_u = displacement_noise_std(problem, settings)
    r_inv = 1.0 / (sigma_u**2 * (1.0 + settings.process_std**2))
    q0 = (settings.prior_std * settings.theta0) ** -2
    if prior_information is None:
        prior_information = gaussian_prior_information(problem, settings)
    lo, hi = settings.bounds[0] * settings.theta0, settings.bounds[1] * settings.theta0
    y = measured_rows(problem)
    diagnostics = {"diverged": False, "reason": "", "noise_std": sigma_u}
    factor = Lambda = None
    gain = 1.0
    if method == "npfsi":
        gain = 1.0 - settings.error_weight / settings.gamma**2 if settings.q_form == "information" else 1.0

    def begin_pass(start: PassStart) -> np.ndarray:
        nonlocal Lambda
        Lambda = prior_information.copy()
        return start.start.copy()

    linearisation = None if reference is None else reference_linearisation(problem, reference)

    def update(k: int, theta: np.ndarray, pass_index: int) -> np.ndarray:
        nonlocal factor, Lambda
        prior = theta.copy()
        estimate = theta.copy()
        try:
            for _ in range(1 if linearisation is not None else settings.update_iterations):
                if linearisation is None:
                    h, H = StaticModel(problem, estimate).predict(k)
                    information = gram(H)
                else:
                    h, H, information = linearisation(k, estimate)
                info = Lambda + gain * r_inv * information
                if method == "npfsi" and settings.q_form == "fixed":
                    info[np.diag_indices(ne)] -= settings.error_weight * q0 / settings.gamma**2
                try:
                    factor = la.cho_factor(info)
                except la.LinAlgError:
                    if method == "npfsi":
                        raise ExistenceError from None
                    raise
                innovation = y[k] - h - H @ (prior - estimate)
                estimate = np.clip(prior + la.cho_solve(factor, r_inv * (H.T @ innovation)), lo, hi)
        except ExistenceError:
            raise Diverged(existence_failure(int(k), pass_index)) from None
        except la.LinAlgError:
            raise Diverged(f"information matrix lost positive definiteness at frame {k}") from None
        Lambda = 0.5 * (info + info.T)
        return estimate

    # The estimate is projected onto the bounds inside each linearisation, so the passes need not.
    run = filter_passes(problem, settings, PriorChoice(None), diagnostics, default_passes=1, frames=problem.frames,
                        begin_pass=begin_pass, update=update, progress=progress)
    theta, history = run.z, run.history
    std = None
    if factor is not None and not diagnostics["diverged"]:
        std = error_std(la.cho_solve(factor, np.eye(ne)), prior_information, theta - settings.theta0)
    diagnostics["at_bounds"] = int(np.count_nonzero((theta <= lo) | (theta >= hi)))
    return IdentificationResult(method, theta, np.array(history), diagnostics, settings.to_dict(), std)


def reference_linearisation(problem: StaticProblem, reference: np.ndarray):
    """(k, theta) -> (h_k, H_k, H_k^T H_k) of the model linearised once about ``reference`` (Ne,) kPa.

    Each frame's update linearised about a converged estimate (the TV prior's LS MAP) rather than about the
    filter's running one: started at theta0, a stiff infarct is several times off, and one linearisation per
    frame there lost a third of its contrast on frames whitened in time (cycle phantoms, NPFSI ratio 1.39-1.88
    of 3 where the LS MAP held 1.73-2.87; ``bench rect``'s filters linearise about their LS estimate's motion for
    the same reason). Under one load shape the tangent is one solve for every frame (``single_load``)."""
    shape = single_load(problem)
    model = StaticModel(problem, reference)
    if shape is None:
        tangents = {int(k): model.predict(k) for k in problem.frames}
        grams = {k: gram(H) for k, (_, H) in tangents.items()}

        def frame(k: int, theta: np.ndarray):
            h, H = tangents[int(k)]
            return h + H @ (theta - reference), H, grams[int(k)]
        return frame
    course = shape[0]
    h_unit, H_unit = model.load_response(shape[1])
    gram_unit = gram(H_unit)

    def frame(k: int, theta: np.ndarray):
        c = course[k]
        return c * (h_unit + H_unit @ (theta - reference)), c * H_unit, c * c * gram_unit
    return frame


def identify_static(method: str, problem: StaticProblem, settings: WallSettings, *, progress=None,
                    prior_information: np.ndarray | None = None, reference: np.ndarray | None = None) -> IdentificationResult:
    """Run one identifier (``"ls"``, ``"fsdi"``, ``"ekf"``, ``"npfsi"``) on a quasi-static problem;
    ``prior_information`` (Ne, Ne) kPa^-2 replaces the Gaussian prior of those that have one (the output-error
    LS, EKF, NPFSI; the equation-error LS and FSDI are the paper's, without); the filters are linearised about
    ``reference`` (Ne,) kPa when given."""
    if method == "ls":
        if settings.ls_residual == "output":
            return identify_static_output_ls(problem, settings, progress=progress, prior_information=prior_information)
        return identify_static_ls(problem, settings, progress=progress)
    if method == "fsdi":
        return identify_static_fsdi(problem, settings, progress=progress)
    if method in ("ekf", "npfsi"):
        return _filter(method, problem, settings, progress, prior_information, reference)
    raise ValueError(f"method must be one of ls, ekf, fsdi, npfsi, got {method!r}")
