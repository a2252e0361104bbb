"""The parameter-identification problem and its discrete-time form (paper eqs. (3)-(9)).

Continuous form, restricted to the free dofs f where the equations of motion hold:

    M U'' + C U' + K(theta) U = R,   C = alpha M + beta K(theta),   K(theta) U = G(U) theta

so with x = (U_f, V_f) and a lumped (diagonal) mass m,

    x' = F x + A_c(x) theta + B_c w,   F = [[0, I], [0, -alpha I]],
    A_c(x) = [[0], [-m^-1 G_f(U + beta V)]],  B_c w = [[0], [m^-1 R_f]]      (paper eq. (8)).

G_f(U) acts on the full displacement (free and prescribed dofs), so the boundary motion
enters through it.

Discrete time. Between frames k and k+1 (step dt) the measured trajectory is interpolated
by the cubic Hermite spline through (U_k, V_k, U_{k+1}, V_{k+1}) and the loads linearly.

* Regression rows (LS, FSDI): the second row of eq. (8) integrated exactly over the step,
  using int V = U_{k+1} - U_k:

      m^-1 G_f(W_k) theta = m^-1 int R_f - (V_{k+1} - V_k)_f - alpha (U_{k+1} - U_k)_f,
      W_k = int U dt + beta (U_{k+1} - U_k),   int U dt = dt/2 (U_k + U_{k+1}) + dt^2/12 (V_k - V_{k+1}).

  The only approximation is the Hermite quadrature of int U (error O(dt^5 U'''')).
* Transition (NPFSI): the exact solution of eq. (8) with the regressor on the interpolant,

      x_{k+1} = e^{F dt} x_k + Gamma_k theta + u_k,
      Gamma_k = int_0^dt e^{F (dt - s)} A_c(x(s)) ds,  u_k = int_0^dt e^{F (dt - s)} B_c w(s) ds,

  with e^{F tau} = [[I, phi(tau) I], [0, e^{-alpha tau} I]], phi(tau) = (1 - e^{-alpha tau}) / alpha:
  block-scalar, as the sparse NPFSI of the scaling issue needs.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Callable

import numpy as np
import scipy.sparse as sp

from elastomap.stages.fem.assembly import ElasticModel

GAUSS_POINTS = 8


@dataclass(frozen=True)
class IdentificationProblem:
    """Everything an identifier needs.

    Attributes
    ----------
    model : ElasticModel
        Mesh, Poisson ratio, density, element matrices.
    times : ndarray, shape (T,)
        Uniform frame times (s).
    U, V : ndarray, shape (T, n_dofs)
        Measured nodal displacement and velocity; the prescribed dofs hold their
        known boundary values.
    free : ndarray of int, shape (nf,)
        Dofs where the equations of motion hold (the others are prescribed).
    alpha, beta : float
        Rayleigh damping C = alpha M + beta K.
    loads : ndarray, shape (T, n_dofs), optional
        External nodal forces at the frames (zero if omitted).
    boundary_motion : callable, optional
        ``boundary_motion(t)`` -> (u_p, v_p) of the prescribed dofs (in sorted dof order)
        at any time, where the boundary condition is known exactly (the benchmark);
        otherwise the model's motion between frames interpolates their frame values.
    """

    model: ElasticModel
    times: np.ndarray
    U: np.ndarray
    V: np.ndarray
    free: np.ndarray
    alpha: float = 0.0
    beta: float = 0.0
    loads: np.ndarray | None = None
    boundary_motion: Callable | None = None

    def __post_init__(self):
        n = self.model.n_dofs
        times = np.asarray(self.times, dtype=np.float64)
        if times.ndim != 1 or len(times) < 3:
            raise ValueError("times must be a 1-D array of at least 3 frame times")
        steps = np.diff(times)
        if np.any(steps <= 0) or not np.allclose(steps, steps[0], rtol=1e-6):
            raise ValueError("times must increase with a uniform frame interval")
        for name in ("U", "V") + (("loads",) if self.loads is not None else ()):
            a = np.asarray(getattr(self, name), dtype=np.float64)
            if a.shape != (len(times), n):
                raise ValueError(f"{name} must have shape ({len(times)}, {n}) = (frames, dofs), got {a.shape}")
            if not np.all(np.isfinite(a)):
                bad = np.argwhere(~np.isfinite(a))[0]
                raise ValueError(f"{name} holds NaN or inf (first at frame {bad[0]}, dof {bad[1]})")
            object.__setattr__(self, name, a)
        free = np.asarray(self.free, dtype=np.int64)
        if free.ndim != 1 or len(free) == 0 or free.min() < 0 or free.max() >= n or len(np.unique(free)) != len(free):
            raise ValueError("free must list distinct dof indices in range(n_dofs)")
        object.__setattr__(self, "free", np.sort(free))
        object.__setattr__(self, "times", times)
        if self.alpha < 0 or self.beta < 0:
            raise ValueError("Rayleigh damping alpha and beta must be >= 0")

    @property
    def dt(self) -> float:
        return float(self.times[1] - self.times[0])

    @property
    def n_frames(self) -> int:
        return len(self.times)

    @property
    def n_free(self) -> int:
        return len(self.free)

    @property
    def n_elements(self) -> int:
        return self.model.mesh.n_elements

    def mass_diagonal(self) -> np.ndarray:
        """Lumped nodal masses of the free dofs, shape (nf,)."""
        return self.model.mass(lumped=True).diagonal()[self.free]

    def load(self, k: int) -> np.ndarray:
        return np.zeros(self.model.n_dofs) if self.loads is None else self.loads[k]

    def measurement(self, k: int) -> np.ndarray:
        """Measured state y_k = (U_f, V_f), shape (2 nf,)."""
        return np.concatenate([self.U[k, self.free], self.V[k, self.free]])


@dataclass(frozen=True)
class ContinuousForm:
    """Paper eq. (8) on the free dofs at one instant: x' = F x + A_c(x) theta + B_c w.

    Attributes
    ----------
    F : sparse (2nf, 2nf)
        [[0, I], [0, -alpha I]].
    A_c : sparse (2nf, Ne)
        [[0], [-m^-1 G_f(U + beta V)]] (G_f on the full displacement, prescribed dofs included).
    B_c_w : ndarray (2nf,)
        [[0], [m^-1 R_f]].
    """

    F: sp.csr_matrix
    A_c: sp.csr_matrix
    B_c_w: np.ndarray


def continuous_form(problem: IdentificationProblem, U: np.ndarray, V: np.ndarray, R: np.ndarray | None = None) -> ContinuousForm:
    """F, A_c(x), B_c w of paper eq. (8) for the full-dof state (U, V) (n_dofs,) and load R."""
    f, nf = problem.free, problem.n_free
    inv_m = 1.0 / problem.mass_diagonal()
    eye = sp.identity(nf, format="csr")
    zero = sp.csr_matrix((nf, nf))
    F = sp.bmat([[zero, eye], [zero, -problem.alpha * eye]], format="csr")
    G = problem.model.g_matrix(np.asarray(U) + problem.beta * np.asarray(V))[f]
    A_c = sp.vstack([sp.csr_matrix((nf, problem.n_elements)), -sp.diags(inv_m) @ G], format="csr")
    R_f = np.zeros(nf) if R is None else np.asarray(R)[f]
    return ContinuousForm(F, A_c, np.concatenate([np.zeros(nf), inv_m * R_f]))


def hermite_moments(dt: float, weight) -> tuple[np.ndarray, np.ndarray]:
    """Weights of int_0^dt w(s) U(s) ds and int_0^dt w(s) U'(s) ds on the cubic Hermite
    interpolant, as coefficients of (U_k, V_k, U_{k+1}, V_{k+1}); also the linear
    interpolation weights of a load, int w(s) R(s) ds on (R_k, R_{k+1}).

    Returns
    -------
    hermite : ndarray, shape (2, 4)
        Row 0 for U(s), row 1 for U'(s).
    linear : ndarray, shape (2,)
    """
    x, w = np.polynomial.legendre.leggauss(GAUSS_POINTS)
    p = 0.5 * (x + 1)
    ws = 0.5 * dt * w * weight(p * dt)
    value = np.stack([2 * p**3 - 3 * p**2 + 1, dt * (p**3 - 2 * p**2 + p), -2 * p**3 + 3 * p**2, dt * (p**3 - p**2)])
    slope = np.stack([6 * p**2 - 6 * p, dt * (3 * p**2 - 4 * p + 1), -6 * p**2 + 6 * p, dt * (3 * p**2 - 2 * p)]) / dt
    return np.stack([value @ ws, slope @ ws]), np.array([(1 - p) @ ws, p @ ws])


def _combine(coeffs: np.ndarray, Uk, Vk, Uk1, Vk1):
    return coeffs[0] * Uk + coeffs[1] * Vk + coeffs[2] * Uk1 + coeffs[3] * Vk1


@dataclass(frozen=True)
class DiscreteForm:
    """Precomputed constants of the discrete-time form for one problem."""

    problem: IdentificationProblem
    inv_mass: np.ndarray  # (nf,)
    phi_dt: float  # phi(dt)
    decay_dt: float  # e^{-alpha dt}
    integral_u: np.ndarray  # (4,) Hermite weights of int U dt
    trans_u: np.ndarray  # (2, 4) weights of int phi(dt - s) (U, U')
    trans_v: np.ndarray  # (2, 4) weights of int e^{-alpha (dt - s)} (U, U')
    load_u: np.ndarray  # (2,)
    load_v: np.ndarray  # (2,)
    load_mean: np.ndarray  # (2,)

    @classmethod
    def build(cls, problem: IdentificationProblem) -> "DiscreteForm":
        dt, a = problem.dt, problem.alpha
        phi = (lambda tau: (1 - np.exp(-a * tau)) / a) if a > 0 else (lambda tau: tau)
        one = lambda s: np.ones_like(s)  # noqa: E731
        h_one, l_one = hermite_moments(dt, one)
        h_u, l_u = hermite_moments(dt, lambda s: phi(dt - s))
        h_v, l_v = hermite_moments(dt, lambda s: np.exp(-a * (dt - s)))
        return cls(
            problem=problem,
            inv_mass=1.0 / problem.mass_diagonal(),
            phi_dt=float(phi(dt)),
            decay_dt=float(np.exp(-a * dt)),
            integral_u=h_one[0],
            trans_u=h_u,
            trans_v=h_v,
            load_u=l_u,
            load_v=l_v,
            load_mean=l_one,
        )

    def _frames(self, k, U=None, V=None):
        P = self.problem
        U = P.U if U is None else U
        V = P.V if V is None else V
        return U[k], V[k], U[k + 1], V[k + 1]

    def scaled_g(self, field: np.ndarray) -> sp.csr_matrix:
        """m^-1 G_f(field), (nf, Ne)."""
        G = self.problem.model.g_matrix(field)[self.problem.free]
        return sp.diags(self.inv_mass) @ G

    def regression(
        self, k: int, integral_u: np.ndarray | None = None, integral_v: np.ndarray | None = None
    ) -> tuple[sp.csr_matrix, np.ndarray]:
        """Rows (A_k (nf, Ne) sparse, b_k (nf,)) of A_k theta = b_k for the step k -> k+1.

        ``integral_u`` and ``integral_v`` (n_dofs,) replace the Hermite quadrature of
        int U dt and the measured U_{k+1} - U_k = int V dt (e.g. by the model's
        trapezoidal sums, see ``bridge``).
        """
        P, f = self.problem, self.problem.free
        Uk, Vk, Uk1, Vk1 = self._frames(k)
        if integral_u is None:
            integral_u = _combine(self.integral_u, Uk, Vk, Uk1, Vk1)
        if integral_v is None:
            integral_v = Uk1 - Uk
        W = integral_u + P.beta * integral_v
        load = self.load_mean[0] * P.load(k)[f] + self.load_mean[1] * P.load(k + 1)[f]
        b = self.inv_mass * load - (Vk1 - Vk)[f] - P.alpha * integral_v[f]
        return self.scaled_g(W), b

    def transition_fields(self, k: int, U=None, V=None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(W_u, W_v (n_dofs,), u_k (2nf,)) with Gamma_k = -[m^-1 G_f(W_u); m^-1 G_f(W_v)].

        W_u = int phi(dt - s) (U + beta U')(s) ds and W_v = int e^{-alpha (dt - s)} (U + beta U')(s) ds
        on the Hermite interpolant: the fields whose G-matrices are the two halves of Gamma_k.
        """
        P, f = self.problem, self.problem.free
        frames = self._frames(k, U, V)
        W_u = _combine(self.trans_u[0] + P.beta * self.trans_u[1], *frames)
        W_v = _combine(self.trans_v[0] + P.beta * self.trans_v[1], *frames)
        Rk, Rk1 = P.load(k)[f], P.load(k + 1)[f]
        u = np.concatenate(
            [
                self.inv_mass * (self.load_u[0] * Rk + self.load_u[1] * Rk1),
                self.inv_mass * (self.load_v[0] * Rk + self.load_v[1] * Rk1),
            ]
        )
        return W_u, W_v, u

    def transition(self, k: int, U=None, V=None) -> tuple[np.ndarray, np.ndarray]:
        """(Gamma_k (2nf, Ne) dense, u_k (2nf,)) of x_{k+1} = e^{F dt} x_k + Gamma_k theta + u_k."""
        W_u, W_v, u = self.transition_fields(k, U, V)
        return -np.vstack([self.scaled_g(W_u).toarray(), self.scaled_g(W_v).toarray()]), u

    def propagate_free(self, x: np.ndarray) -> np.ndarray:
        """e^{F dt} x for x = (U_f, V_f) stacked, shape (..., 2nf)."""
        nf = self.problem.n_free
        U, V = x[..., :nf], x[..., nf:]
        return np.concatenate([U + self.phi_dt * V, self.decay_dt * V], axis=-1)


def estimate_noise_std(series: np.ndarray) -> float:
    """Noise std of a time series (T, n) from its 4th temporal differences.

    The 4th difference of white noise has variance 70 sigma^2 while a motion smooth on
    the frame scale contributes dt^4 U''''; the plain std (not a median) keeps the
    estimate unbiased for skewed noise such as the benchmark's Poisson noise.
    """
    series = np.asarray(series, dtype=np.float64)
    if len(series) < 6:
        raise ValueError("noise estimation needs at least 6 frames")
    d4 = np.diff(series, n=4, axis=0)
    return float(np.sqrt(np.mean(d4**2) / 70.0))
