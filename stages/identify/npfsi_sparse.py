"""NPFSI in sparse information form: cost linear in the mesh for the structure-keeping case.

The filter is the one of ``npfsi`` (paper eqs. (19)-(21), derived from the H-infinity
full-information filter of Didinsky, Pan and Basar 1995) with the ``"measured"`` regressor
(paper eq. (20): A_c on the measured trajectory), written in the blocks that stay sparse.
Same weights, same steps, same existence test, same result to rounding.

When the structure holds
------------------------
* the transition is Phi_k = [[E, Gamma_k], [0, I]] with E = e^{F dt} block-scalar:
  E = [[I, phi I], [0, d I]], phi = (1 - e^{-alpha dt}) / alpha, d = e^{-alpha dt}
  (``DiscreteForm``); Gamma_k = -[m^-1 G_f(W_u); m^-1 G_f(W_v)] with a lumped mass m, so
  Gamma_k has the pattern of G_f: dof i, element e non-zero only where element e holds dof i;
* the full state is measured, H = [I 0], and R, W and Sigma_xx(0) = Q1 = R^-1 are diagonal;
* the prior information of theta, Q0, is sparse (q0 I here).

The model-propagated regressor (``npfsi_regressor="estimate"``) breaks the first point: its
Jx = d x_{k+1} / d x_k is the Newmark tangent over ten substeps, a dense (2nf, 2nf) matrix,
and it keeps the dense path of ``npfsi``.

Blocks (x = (U_f, V_f), nf free dofs, Ne elements)
---------------------------------------------------
Sigma = [[Sxx, Sxt], [Stx, Stt]] keeps, at every step,

* Sxx a dof-block: per dof i a 2x2 block coupling U_i and V_i only, that is
  [[diag a, diag b], [diag b, diag c]] (``DofBlocks``, whose products need not be symmetric);
* Sxt with the pattern of G_f (``IncidencePattern``): the U rows and the V rows both;
* Stt with the pattern of element adjacency through a shared free dof (elements that share a
  node), united with the pattern of Q0.

Proof by induction, with products of dof-blocks being dof-blocks and a dof-block times a
matrix with the G_f pattern in both halves keeping that pattern:

Prediction, Sigma~ = Phi^-T Sigma^+ Phi^-1 with Phi^-1 = [[E^-1, -M], [0, I]], M = E^-1 Gamma
(E^-1 = [[I, -phi/d I], [0, I/d]] is a dof-block, so M has the G_f pattern):

    T_xx = E^-T Sxx E^-1                    a dof-block
    T_xt = E^-T Y,  Y = Sxt - Sxx M         the G_f pattern
    T_tt = Stt - Stx M - M^T Y              element adjacency: (Stx M)_{ee'} sums over the
                                            dofs i products of entries (i, e) and (i, e')

then the state disturbance (information form of Phi P Phi^T + diag(W, 0)) with C = T_xx + W^-1
(a dof-block, inverted per dof in closed form):

    Sxx^- = T_xx - T_xx C^-1 T_xx,   Sxt^- = T_xt - T_xx C^-1 T_xt,   Stt^- = T_tt - T_tx C^-1 T_xt.

Update, Sigma^+ = Sigma^- + H^T R^-1 H - gamma^-2 L^T Q L: H^T R^-1 H adds R^-1 to the diagonal
of Sxx (a dof-block); the Q term touches Stt only:

* ``q_form="fixed"``: Q = error_weight q0 I, diagonal;
* ``q_form="information"``: gamma^-2 Q_k = c times the marginal information gain about theta,
  Stx Sxx^-1 Sxt - Stx (Sxx + R^-1)^-1 Sxt = Stx Delta Sxt, Delta = Sxx^-1 R^-1 (Sxx + R^-1)^-1.
  The Schur complements that give the marginal information need only Sxx^-1, and Sxx is a
  dof-block, so its inverse is one too: Q_k has the element-adjacency pattern, no fill. Both
  q_forms take the sparse path.

Gain and existence test
-----------------------
Sigma^+ delta = (R^-1 (y - x^-), 0) is solved by block elimination on the theta Schur
complement S = Stt^+ - Stx (Sxx^+)^-1 Sxt (Ne, Ne, element-adjacency pattern, the marginal
information of theta):

    delta_t = -S^-1 Stx (Sxx^+)^-1 g,   delta_x = (Sxx^+)^-1 (g - Sxt delta_t),   g = R^-1 (y - x^-).

Existence: Sigma^+ > 0 iff Sxx^+ > 0 and S > 0 (Haynsworth inertia). Sxx^+ > 0 is tested
per dof (a > 0 and a c - b^2 > 0). S > 0 is tested by its sparse factor: scikit-sparse
(CHOLMOD) has no wheel here, so S is factored by SuperLU (``scipy.sparse.linalg.splu``) with
the symmetric fill-reducing ordering ``MMD_AT_PLUS_A`` applied to rows and columns and
diagonal pivots only (``diag_pivot_thresh=0``, ``SymmetricMode``). Without row pivoting,
P S P^T = L U with U = D L^T and the pivots d_j = det(S_j) / det(S_{j-1}) of the leading
principal submatrices of P S P^T, so S > 0 iff every pivot is positive (Sylvester's
criterion) and the row and column permutations agree; a zero pivot (SuperLU reports an
exactly singular factor, or pivots off the diagonal) means S is not > 0. For a positive
definite S the unpivoted LU is as stable as Cholesky. When the test fails, the filter stops
with the diagnostic of the dense path.

Where fill occurs: only in the factor of S (on the benchmark at h = 0.25, 770,771 entries in
L for 211,702 in S, ordering MMD on S + S^T). What would break the pattern: a consistent
(non-diagonal) mass, whose inverse in A_c is dense; the model-propagated regressor (above); a
dense Q0, such as the inverse of a Gaussian correlation kernel, which makes Stt and S dense
(the path would still give the same result, at the dense cost of S's factor).

Cost per frame: O(nf) for the dof-blocks, O(nnz(G_f)) for the x-theta blocks, the sparse
products of element adjacency, and one sparse factorization of S (O(Ne^1.5) flops for a
nested-dissection ordering on a 2-D mesh; measured, it takes over above ~10^4 elements).
The posterior std, diag(S^-1) of the last update, is computed once at the end from that
factor by selected inversion (``inverse_diagonal``), at about the cost of the factorization
rather than of Ne solves. (It is the Bayesian posterior std, not the rms error estimate of
``priors.error_std`` that the dense identifiers return: that needs the full (Ne, Ne) block.)
"""
from __future__ import annotations

import warnings
from dataclasses import dataclass

import numpy as np
import scipy.linalg as la
import scipy.sparse as sp
import scipy.sparse.linalg as spla

from elastomap.stages.identify.filtering import DEFAULT_PASSES, Diverged, PassStart, existence_failure, filter_passes
from elastomap.stages.identify.linalg import ExistenceError, factor_positive_definite
from elastomap.stages.identify.ls_regularised import choose_prior
from elastomap.stages.identify.priors import parameter_information
from elastomap.stages.identify.problem import DiscreteForm, IdentificationProblem
from elastomap.stages.identify.settings import IdentificationResult, IdentifierSettings, PriorChoice, measurement_noise

# A dense update costs O(n^3): at n = 2000 about 10^10 flops, seconds per frame on one core. Below
# it (the benchmark's h = 2 mesh: n = 710) the dense path is simply the right one and says nothing;
# at h = 1 (n = 2766) and finer the sparse path is worth the user's choosing.
DENSE_WARNING_STATE = 2000


class DensePathWarning(UserWarning):
    """NPFSI takes the dense path because a setting breaks the sparse structure."""


# Options of the filters that this path does not implement, with the value it implements.
# (They would keep the structure: Huber weights on a diagonal R^-1, theta0 exp(phi) scaling
# the columns of Gamma, a known initial state in Sxx(0).) The spatial priors are implemented:
# their Q0 has the pattern of edge-sharing neighbours, inside Stt's element adjacency.
NOT_IMPLEMENTED = {"robust": False, "log_modulus": False, "initial_state": "measured"}


def structure_breaker(settings: IdentifierSettings) -> str:
    """The setting that keeps NPFSI off the sparse path (as ``name=value: why``), or ''."""
    if settings.npfsi_regressor != "measured":
        return (
            f"npfsi_regressor={settings.npfsi_regressor!r}: the Newmark tangent Jx of the model-propagated "
            "regressor is a dense (2nf, 2nf) matrix"
        )
    for name, implemented in NOT_IMPLEMENTED.items():
        value = getattr(settings, name, implemented)
        if value != implemented:
            return f"{name}={value!r}: not implemented on the sparse path (only {name}={implemented!r})"
    return ""


def choose_path(settings: IdentifierSettings, n_state: int | None = None) -> str:
    """``"sparse"`` or ``"dense"`` for ``settings.npfsi_path``.

    ``"auto"`` takes the sparse path when the settings keep the structure, else the dense one, and
    warns (``DensePathWarning``) naming the setting that breaks it when the augmented state is larger
    than ``DENSE_WARNING_STATE`` (or of unknown size): only there is the dense path slow enough for a
    user to act on. ``"sparse"`` raises ``ValueError`` naming the setting; ``"dense"`` is always honoured.
    """
    path = settings.npfsi_path
    if path == "dense":
        return "dense"
    reason = structure_breaker(settings)
    if not reason:
        return "sparse"
    if path == "sparse":
        raise ValueError(f"npfsi_path='sparse' needs the structure-keeping settings, but {reason}")
    if n_state is not None and n_state <= DENSE_WARNING_STATE:
        return "dense"
    size = f" (augmented state n = {n_state}: O(n^2) memory, O(n^3) time per frame)" if n_state else ""
    warnings.warn(
        f"NPFSI takes the dense path{size} because {reason}; npfsi_regressor='measured' keeps Sigma sparse, "
        "npfsi_path='dense' chooses the dense path without this warning",
        DensePathWarning,
        stacklevel=3,
    )
    return "dense"


@dataclass(frozen=True)
class DofBlocks:
    """A (2nf, 2nf) matrix on x = (U_f, V_f) made of per-dof 2x2 blocks:
    [[diag uu, diag uv], [diag vu, diag vv]], each (nf,) (or a scalar, broadcast)."""

    uu: np.ndarray
    uv: np.ndarray
    vu: np.ndarray
    vv: np.ndarray

    def __matmul__(self, other: "DofBlocks") -> "DofBlocks":
        return DofBlocks(
            self.uu * other.uu + self.uv * other.vu,
            self.uu * other.uv + self.uv * other.vv,
            self.vu * other.uu + self.vv * other.vu,
            self.vu * other.uv + self.vv * other.vv,
        )

    def __sub__(self, other: "DofBlocks") -> "DofBlocks":
        return DofBlocks(self.uu - other.uu, self.uv - other.uv, self.vu - other.vu, self.vv - other.vv)

    @property
    def T(self) -> "DofBlocks":
        return DofBlocks(self.uu, self.vu, self.uv, self.vv)

    def symmetric(self) -> "DofBlocks":
        off = 0.5 * (self.uv + self.vu)
        return DofBlocks(self.uu, off, off, self.vv)

    def plus_diagonal(self, du, dv) -> "DofBlocks":
        return DofBlocks(self.uu + du, self.uv, self.vu, self.vv + dv)

    def inverse(self) -> "DofBlocks":
        det = self.uu * self.vv - self.uv * self.vu
        return DofBlocks(self.vv / det, -self.uv / det, -self.vu / det, self.uu / det)

    def is_positive_definite(self) -> bool:
        """All 2x2 blocks (of a symmetric one) > 0: uu > 0 and the determinant > 0."""
        return bool(np.all(self.uu > 0) and np.all(self.uu * self.vv - self.uv * self.vu > 0))

    def apply(self, xu: np.ndarray, xv: np.ndarray, rows=slice(None)) -> tuple[np.ndarray, np.ndarray]:
        """The blocks times the stacked (U rows, V rows): vectors (nf,) or, with ``rows`` the
        dof of each entry, the data of two matrices on one pattern."""
        uu, uv, vu, vv = (a[rows] if np.ndim(a) else a for a in (self.uu, self.uv, self.vu, self.vv))
        return uu * xu + uv * xv, vu * xu + vv * xv


@dataclass(frozen=True)
class IncidencePattern:
    """The CSR pattern of G_f (nf, Ne): entry (i, e) where element e holds free dof i.

    Attributes
    ----------
    indptr, indices : ndarray of int
        CSR structure, (nf + 1,) and (nnz,).
    rows : ndarray of int, shape (nnz,)
        Free dof of each entry.
    take : ndarray of int, shape (nnz,)
        Entry of ``ElasticModel.element_forces(field).ravel()`` that each entry holds.
    shape : (nf, Ne)
    """

    indptr: np.ndarray
    indices: np.ndarray
    rows: np.ndarray
    take: np.ndarray
    shape: tuple

    @classmethod
    def build(cls, problem: IdentificationProblem) -> "IncidencePattern":
        dofs = problem.model.dofs
        ne, nd = dofs.shape
        nf = problem.n_free
        position = np.full(problem.model.n_dofs, -1)
        position[problem.free] = np.arange(nf)
        row = position[dofs].ravel()
        col = np.repeat(np.arange(ne), nd)
        keep = np.flatnonzero(row >= 0)
        keep = keep[np.argsort(row[keep] * ne + col[keep], kind="stable")]
        rows = row[keep]
        indptr = np.concatenate([[0], np.cumsum(np.bincount(rows, minlength=nf))])
        return cls(indptr, col[keep], rows, keep, (nf, ne))

    @property
    def nnz(self) -> int:
        return len(self.indices)

    def scaled_g(self, problem: IdentificationProblem, field: np.ndarray, inv_mass: np.ndarray) -> np.ndarray:
        """Data of m^-1 G_f(field) on this pattern, (nnz,); ``field`` (n_dofs,)."""
        return problem.model.element_forces(field).ravel()[self.take] * inv_mass[self.rows]

    def stacked(self, du: np.ndarray, dv: np.ndarray) -> sp.csr_matrix:
        """The (2nf, Ne) matrix [U rows; V rows] with data ``du`` and ``dv`` on this pattern."""
        indptr = np.concatenate([self.indptr, self.indptr[1:] + self.nnz])
        nf, ne = self.shape
        return sp.csr_matrix((np.concatenate([du, dv]), np.tile(self.indices, 2), indptr), shape=(2 * nf, ne))

    def gram(self, a: tuple, b: tuple) -> sp.csr_matrix:
        """A^T B (Ne, Ne) for the stacked matrices with data a = (au, av), b = (bu, bv)."""
        return (self.stacked(*a).T @ self.stacked(*b)).tocsr()


@dataclass(frozen=True)
class SparseInformation:
    """Sigma = [[Sxx, Sxt], [Stx, Stt]] of the module docstring.

    Attributes
    ----------
    xx : DofBlocks
        Sxx, per dof 2x2 in (U_i, V_i).
    xu, xv : ndarray, shape (nnz,)
        Data of the U rows and the V rows of Sxt on the ``IncidencePattern``.
    tt : sparse (Ne, Ne)
        Stt.
    """

    xx: DofBlocks
    xu: np.ndarray
    xv: np.ndarray
    tt: sp.csr_matrix


def symmetric_part(A: sp.spmatrix) -> sp.csr_matrix:
    return (0.5 * (A + A.T)).tocsr()


def sparse_npfsi_update(z, info: SparseInformation, y, r_inv, error_weight, pattern: IncidencePattern, *, q_form="information"):
    """Measurement update (see ``npfsi.npfsi_update``) in the sparse blocks.

    Parameters
    ----------
    z : ndarray (2nf + Ne,)
        Predicted augmented state.
    y : ndarray (2nf,)
        Measurement (U_f, V_f).
    r_inv : (ndarray (nf,), ndarray (nf,))
        R^-1 of the displacements and of the velocities.
    error_weight : float
        ``q_form="fixed"``: gamma^-2 Q is error_weight I; ``"information"``: c in
        gamma^-2 Q_k = c * (the step's marginal information gain about theta).

    Returns
    -------
    (z, Sigma^+ as SparseInformation, factor of the theta Schur complement S)
    """
    nf = pattern.shape[0]
    ru, rv = r_inv
    rows = pattern.rows
    xx_post = info.xx.plus_diagonal(ru, rv)
    if not xx_post.is_positive_definite():
        raise ExistenceError("the state block Sigma_xx is not positive definite")
    inv_post = xx_post.inverse().symmetric()
    x_data = (info.xu, info.xv)
    after = pattern.gram(x_data, inv_post.apply(*x_data, rows))
    if q_form == "information":
        # Delta = Sxx^-1 - (Sxx + R^-1)^-1 = Sxx^-1 R^-1 (Sxx + R^-1)^-1, per dof, without cancellation.
        delta = (info.xx.inverse() @ DofBlocks(ru, 0.0 * ru, 0.0 * ru, rv) @ inv_post).symmetric()
        gain = pattern.gram(x_data, delta.apply(*x_data, rows))
        tt = info.tt - error_weight * symmetric_part(gain)
    else:
        tt = info.tt - error_weight * sp.identity(info.tt.shape[0], format="csr")
    tt = tt.tocsr()
    factor = factor_positive_definite(symmetric_part(tt - after))
    gu, gv = ru * (y[:nf] - z[:nf]), rv * (y[nf:] - z[nf : 2 * nf])
    wu, wv = inv_post.apply(gu, gv)
    X = pattern.stacked(*x_data)
    delta_t = -factor.solve(X.T @ np.concatenate([wu, wv]))
    cross = X @ delta_t
    du, dv = inv_post.apply(cross[:nf], cross[nf:])
    step = np.concatenate([wu - du, wv - dv, delta_t])
    return z + step, SparseInformation(xx_post, info.xu, info.xv, tt), factor


def sparse_npfsi_predict(info: SparseInformation, gamma_u, gamma_v, w_inv, phi: float, decay: float, pattern: IncidencePattern):
    """Information-form prediction (see ``npfsi.npfsi_predict``) in the sparse blocks.

    ``gamma_u``, ``gamma_v`` (nnz,): data of the U and V halves of Gamma_k on the pattern;
    ``w_inv``: (W^-1 of U (nf,), of V (nf,)) or None without state disturbance.
    """
    rows = pattern.rows
    e_inv = DofBlocks(1.0, -phi / decay, 0.0, 1.0 / decay)  # E^-1 = e^{-F dt}
    m = e_inv.apply(gamma_u, gamma_v)  # M = E^-1 Gamma
    sxx_m = info.xx.apply(*m, rows)
    y = (info.xu - sxx_m[0], info.xv - sxx_m[1])  # Sxt - Sxx M
    t_xx = (e_inv.T @ info.xx @ e_inv).symmetric()
    t_xt = e_inv.T.apply(*y)
    t_tt = info.tt - pattern.gram((info.xu, info.xv), m) - pattern.gram(m, y)
    if w_inv is None:
        return SparseInformation(t_xx, *t_xt, symmetric_part(t_tt))
    c_inv = t_xx.plus_diagonal(*w_inv).inverse().symmetric()
    k = t_xx @ c_inv
    xx = (t_xx - k @ t_xx).symmetric()
    k_xt = k.apply(*t_xt, rows)
    xt = (t_xt[0] - k_xt[0], t_xt[1] - k_xt[1])
    tt = t_tt - pattern.gram(t_xt, c_inv.apply(*t_xt, rows))
    return SparseInformation(xx, *xt, symmetric_part(tt))


def supernodes(L: sp.csc_matrix) -> np.ndarray:
    """Starts of the supernodes of a lower-triangular L (sorted CSC, diagonal first), and n:
    runs of columns j, j+1, ... whose rows below the diagonal are j+1 followed by those of j+1."""
    n = L.shape[0]
    indptr, rows = L.indptr, L.indices
    below = np.diff(indptr) - 1
    starts = [0]
    for j in range(n - 1):
        joins = below[j] == below[j + 1] + 1 and below[j] > 0 and rows[indptr[j] + 1] == j + 1
        if not (joins and np.array_equal(rows[indptr[j] + 2 : indptr[j + 1]], rows[indptr[j + 1] + 1 : indptr[j + 2]])):
            starts.append(j + 1)
    return np.array(starts + [n])


def inverse_diagonal(factor: spla.SuperLU) -> np.ndarray:
    """diag(S^-1) (n,) from the factor of ``factor_positive_definite``, by selected inversion.

    With P S P^T = L D L^T (L = ``factor.L``, D = diag(``factor.U``)) the entries of
    Z = (P S P^T)^-1 on the pattern of L follow from Z L = L^-T D^-1 (upper triangular) without
    the rest of Z (Takahashi, Fagan and Chen 1973; Erisman and Tinney 1975,
    doi:10.1145/360680.360704). Per supernode (columns D, rows below R, Y = L_RD L_DD^-1),
    from the last to the first:

        Z_RD = -Z_RR Y,   Z_DD = L_DD^-T D_D^-1 L_DD^-1 - Y^T Z_RD,

    where Z_RR lies in the pattern already computed (R is a clique of the filled graph;
    entries outside it multiply zeros of L). Cost: the dense blocks of the factor, no solve
    with n right-hand sides.
    """
    L = sp.csc_matrix(factor.L)
    L.sort_indices()
    n = L.shape[0]
    indptr, rows, data = L.indptr, L.indices, L.data
    if not np.array_equal(rows[indptr[:-1]], np.arange(n)):
        raise ValueError("factor.L must store its diagonal")
    d = factor.U.diagonal()
    keys = np.repeat(np.arange(n, dtype=np.int64), np.diff(indptr)) * n + rows
    Z = np.zeros(len(rows))
    starts = supernodes(L)
    for s in range(len(starts) - 2, -1, -1):
        j0, j1 = starts[s], starts[s + 1] - 1
        w = j1 - j0 + 1
        R = rows[indptr[j1] + 1 : indptr[j1 + 1]]
        # The supernode's block of L, rows (j0..j1, R) x columns j0..j1, as positions in data.
        positions = np.full((w + len(R), w), -1)
        for c in range(w):
            start, stop = indptr[j0 + c], indptr[j0 + c + 1]
            positions[w + len(R) - (stop - start) :, c] = np.arange(start, stop)
        stored = positions >= 0
        block = np.zeros(positions.shape)
        block[stored] = data[positions[stored]]
        L_dd, L_rd = block[:w], block[w:]
        L_dd_inv = la.solve_triangular(L_dd, np.eye(w), lower=True, unit_diagonal=True)
        Z_dd = L_dd_inv.T @ (L_dd_inv / d[j0 : j1 + 1, None])
        if len(R):
            wanted = np.minimum.outer(R, R).astype(np.int64) * n + np.maximum.outer(R, R)
            at = np.minimum(np.searchsorted(keys, wanted), len(keys) - 1)
            Z_rr = np.where(keys[at] == wanted, Z[at], 0.0)
            Y = la.solve_triangular(L_dd, L_rd.T, lower=True, unit_diagonal=True, trans="T").T
            Z_rd = -Z_rr @ Y
            Z_dd = Z_dd - Y.T @ Z_rd
            Z_dd = np.vstack([Z_dd, Z_rd])
        Z[positions[stored]] = Z_dd[stored]
    # P S P^T has (P S P^T)[perm_c[i], perm_c[j]] = S[i, j].
    return Z[indptr[:-1]][factor.perm_c]


def initial_information(
    problem: IdentificationProblem, settings: IdentifierSettings, r_inv, pattern: IncidencePattern, Q0=None
) -> SparseInformation:
    """Sigma(0) = diag(Q1, Q0) with Q1 = R^-1 and Q0 (Ne, Ne), by default (prior_std theta0)^-2 I.

    A sparse Q0 (a graph Laplacian of neighbour elements, say) keeps the structure: Stt takes
    the union of its pattern and element adjacency.
    """
    if Q0 is None:
        Q0 = (settings.prior_std * settings.theta0) ** -2 * sp.identity(problem.n_elements, format="csr")
    zeros = np.zeros(len(r_inv[0]))
    return SparseInformation(
        DofBlocks(r_inv[0].copy(), zeros, zeros, r_inv[1].copy()),
        np.zeros(pattern.nnz),
        np.zeros(pattern.nnz),
        sp.csr_matrix(Q0),
    )


def identify_npfsi_sparse(
    problem: IdentificationProblem, settings: IdentifierSettings, *, progress=None, prior: PriorChoice | None = None
) -> IdentificationResult:
    """NPFSI with the measured regressor in sparse information form (same result as the dense path)."""
    if structure_breaker(settings):
        raise ValueError(f"the sparse NPFSI needs the structure-keeping settings, but {structure_breaker(settings)}")
    form = DiscreteForm.build(problem)
    pattern = IncidencePattern.build(problem)
    nf = problem.n_free
    nx = 2 * nf
    sigma_u, sigma_v = measurement_noise(problem, settings)
    r_inv = (np.full(nf, sigma_u**-2), np.full(nf, sigma_v**-2))
    w_inv = (r_inv[0] / settings.process_std**2, r_inv[1] / settings.process_std**2) if settings.process_std > 0 else None
    q0 = (settings.prior_std * settings.theta0) ** -2
    if settings.q_form == "information":
        error_weight = settings.error_weight / settings.gamma**2
    else:
        error_weight = settings.error_weight * q0 / settings.gamma**2
    lo, hi = settings.bounds[0] * settings.theta0, settings.bounds[1] * settings.theta0
    diagnostics = {"diverged": False, "reason": "", "noise_std": [sigma_u, sigma_v], "path": "sparse", "negative_updates": 0}
    prior = prior or choose_prior(problem, settings)
    if prior.weight is not None:
        diagnostics.update(prior.diagnostics)
    factor = info = None

    def begin_pass(start: PassStart) -> np.ndarray:
        nonlocal info
        Q0 = parameter_information(problem.model.mesh, settings, prior.weight, start.tv_weights_at, prior.edge_weights)
        info = initial_information(problem, settings, r_inv, pattern, Q0)
        return np.concatenate([problem.measurement(0), start.start])

    def update(k: int, z: np.ndarray, pass_index: int) -> np.ndarray:
        nonlocal info, factor
        if k > 0:  # the prediction from frame k - 1
            W_u, W_v, u = form.transition_fields(k - 1)
            gamma_u = -pattern.scaled_g(problem, W_u, form.inv_mass)
            gamma_v = -pattern.scaled_g(problem, W_v, form.inv_mass)
            g_theta = pattern.stacked(gamma_u, gamma_v) @ z[nx:]
            z = np.concatenate([form.propagate_free(z[:nx]) + g_theta + u, z[nx:]])
            info = sparse_npfsi_predict(info, gamma_u, gamma_v, w_inv, form.phi_dt, form.decay_dt, pattern)
        try:
            z, info, factor = sparse_npfsi_update(z, info, problem.measurement(k), r_inv, error_weight, pattern,
                                                  q_form=settings.q_form)
        except ExistenceError:
            raise Diverged(existence_failure(k, pass_index)) from None
        return z

    # As the dense path: TV passes are IRLS, restarting at theta0 with the latest estimate's weights.
    run = filter_passes(problem, settings, prior, diagnostics, tv=settings.prior == "tv", default_passes=DEFAULT_PASSES,
                        frames=range(problem.n_frames),
                        begin_pass=begin_pass, update=update, bounds=(lo, hi), count_negative=True, progress=progress)
    history = run.history
    E = history[-1] if history else run.last.start
    std = None
    if factor is not None and not diagnostics["diverged"]:
        std = np.sqrt(np.clip(inverse_diagonal(factor), 0, None))
    diagnostics["at_bounds"] = int(np.count_nonzero((E <= lo) | (E >= hi)))
    return IdentificationResult("npfsi", E, np.array(history), diagnostics, settings.to_dict(), std, std)
