"""The dynamic output error's Fisher information with the motion's response taken quasi-static.

Along a direction d (Ne,) of the moduli the model's motion moves by the tangent of
``output_error_dynamic``: the response of M a + C v + K u = 0 to the source -K(d) w(t), w the motion.
For a source that varies in space on a scale much shorter than the wavelength at the motion's
frequencies, inertia and damping are negligible against the stiffness and the response is the static
one, du_k ~ -K^-1 K(d) u_k, dv_k ~ -K^-1 K(d) v_k. So

    F_qs = sum_k G(u_k)^T K^-2 G(u_k) / sigma_u^2 + G(v_k)^T K^-2 G(v_k) / sigma_v^2,   G(w) d = K(d) w,

holds the local (element-scale) information of the exact F = J^T R^-1 J, and only the few smooth,
near-resonant directions differ. As a preconditioner of the Gauss-Newton systems (F + Q) it clusters
the spectrum at 1: on the ``rect`` benchmark (30 dB, W = 91.5) prior-preconditioned conjugate gradients
need 58 iterations at h = 2 and 79 at h = 1, with Q + F_qs 11 and 9; 90 % of the generalised eigenvalues
of (F + Q, F_qs + Q) lie within 10 % of 1 at h = 1, the largest is 73.

The frames' motions span few shapes (the benchmark is driven by one boundary motion), so with the SVD
of the whitened frames [u_k / sigma_u; v_k / sigma_v] = sum_i c_i s_i b_i^T the sum is
sum_i s_i^2 G(b_i)^T K^-2 G(b_i) over the ``rank`` shapes that hold all but ``ENERGY_LEFT`` of the
motion's energy (5 on the benchmark), and a product with p columns costs two solves with the static stiffness K_ff for
rank x p right-hand sides.
"""
from __future__ import annotations

import numpy as np
import scipy.sparse as sp

from elastomap.stages.fem.solvers import symmetric_factor
from elastomap.stages.identify.problem import IdentificationProblem

# Of the whitened motion's sum of squares, what the shapes kept may leave out. On the benchmark (h = 1, 30 dB)
# 1e-4 keeps 5 shapes of 52 (1e-8): the same outer iterations of the Gauss-Newton solve (4 to 1e-2) and
# log det(I + Q^-1 F_qs) 512.3 against 515.6 (its own stochastic error 15), at a tenth of the cost.
ENERGY_LEFT = 1e-4


class QuasiStaticFisher:
    """F_qs (module docstring) of ``problem``'s model at theta (Ne,) kPa for the model's motion U, V
    (n_frames, nf) on the free dofs (frame 0 the start, not data) and the measurement stds sigma_u (mm),
    sigma_v (mm/s); the motion's shapes kept leave out ``energy_left`` of its energy."""

    def __init__(self, problem: IdentificationProblem, theta: np.ndarray, U: np.ndarray, V: np.ndarray,
                 sigma_u: float, sigma_v: float, energy_left: float = ENERGY_LEFT):
        model, free = problem.model, problem.free
        self.factor = symmetric_factor(model.stiffness(np.asarray(theta, dtype=np.float64))[free][:, free])
        frames = np.empty((2 * (problem.n_frames - 1), model.n_dofs))
        frames[: problem.n_frames - 1] = problem.U[1:] / sigma_u  # the prescribed dofs' measured motion
        frames[problem.n_frames - 1:] = problem.V[1:] / sigma_v
        frames[: problem.n_frames - 1, free] = U[1:] / sigma_u
        frames[problem.n_frames - 1:, free] = V[1:] / sigma_v
        _, singular, shapes = np.linalg.svd(frames, full_matrices=False)
        left = np.cumsum((singular**2)[::-1])[::-1] / max(float(np.sum(singular**2)), np.finfo(float).tiny)
        self.rank = max(1, int(np.count_nonzero(left > energy_left)))
        self.G = sp.vstack([model.g_matrix(singular[i] * shapes[i])[free] for i in range(self.rank)]).tocsr()
        self.n_free = len(free)

    def columns(self, D: np.ndarray) -> np.ndarray:
        """F_qs D (Ne, p) for D (Ne, p): two solves with rank x p right-hand sides."""
        D = np.asarray(D, dtype=np.float64).reshape(self.G.shape[1], -1)
        return self.G.T @ self._solved_per_shape(self.G @ D, times=2)

    def sources(self, noise: np.ndarray) -> np.ndarray:
        """G^T K^-1 e (Ne, p) for e (rank x nf, p): with e standard normal, samples whose covariance is F_qs
        (F_qs = (K^-1 G)^T (K^-1 G), G the shapes' stacked G(b_i), K symmetric)."""
        return self.G.T @ self._solved_per_shape(noise, times=1)

    def _solved_per_shape(self, stacked: np.ndarray, times: int) -> np.ndarray:
        """K^-times applied to each shape's block of ``stacked`` (rank x nf, p), all blocks as one solve with
        rank x p right-hand sides."""
        nf, p = self.n_free, stacked.shape[1]
        blocks = stacked.reshape(self.rank, nf, p).transpose(1, 0, 2).reshape(nf, self.rank * p)
        for _ in range(times):
            blocks = self.factor.solve(blocks)
        return blocks.reshape(nf, self.rank, p).transpose(1, 0, 2).reshape(self.rank * nf, p)

    def product(self, d: np.ndarray) -> np.ndarray:
        """F_qs d (Ne,)."""
        return self.columns(d[:, None])[:, 0]
