"""Spatial priors on the element moduli over the element adjacency graph.

Two elements are neighbours when they share an edge. With D (n_pairs, Ne) the signed
incidence matrix of the neighbour pairs (+1, -1 on the two elements of a pair) and w
(n_pairs,) edge weights, the weighted graph Laplacian is L_w = D^T diag(w) D, and the prior
information matrix of the moduli (the inverse prior covariance, kPa^-2) is

    Q0 = q0 (eps I + W L_w),   q0 = (prior_std theta0)^-2,   eps = 1 / Ne,

the Gaussian prior exp(-q0/2 [eps |theta - theta0|^2 + W sum_pairs w_p (theta_i - theta_j)^2]).

Scaling, so that the numbers mean the same on every mesh and for every method:

* W (``prior_weight``) is dimensionless: a single neighbour difference is held with the
  std prior_std theta0 / sqrt(W) (W = 1e3, prior_std theta0 = 37.5 kPa: about 1.2 kPa).
* eps = 1 / Ne makes the constant field, the null space of L_w, a proper direction whose
  mean mean(theta) has the paper's per-element prior std prior_std theta0, whatever the
  mesh: the prior constrains how the moduli vary, not their level, which the data fix
  (the region means are identified to < 1 % on the benchmark, see README).
* ``none`` is the paper's q0 I (independent elements).

Priors (``PRIORS``):

* ``"smooth"``: w = 1, the graph Laplacian (Tikhonov on the neighbour differences).
* ``"tv"``: edge-preserving total variation by iteratively reweighted least squares. The TV
  penalty W delta sum_p sqrt((theta_i - theta_j)^2 + delta^2) is majorised at the current
  estimate theta^ by the quadratic of weights w_p = delta / sqrt((theta^_i - theta^_j)^2 + delta^2)
  (Rudin, Osher and Fatemi 1992; IRLS as in Wohlberg and Rodriguez 2007,
  doi:10.1109/LSP.2007.898300). The factor delta makes w -> 1 for differences << delta, so
  TV reduces to the smooth prior of the same W there, and a jump of size d is smoothed
  delta / d times less. delta = ``TV_DELTA`` theta0. The weights are refreshed from the
  current estimate between passes (LS: between Gauss-Newton steps; filters: between passes
  over the frames).

The TV estimate is then refitted on its own partition (``partition_weights``): TV holds a jump of
size d with the constant force W delta, so a stiff region of perimeter p and area a comes out low by
about W delta p / (a x its Fisher information) (h = 2, 20 dB: the 16-element hard disc 2.4 % low
on seed 4, where the region-constant fit with the true partition is 1.0 % low, its CRB 0.6 %). The
neighbour pairs whose TV estimates differ by more than ``JUMP_DELTAS`` delta (where TV's own weight
is below 1 / JUMP_DELTAS: a difference TV itself treats as an edge) are cut, a boundary between two
of the regions so made that the data do not support (a Wald test of their region-constant fit at the
BIC's log n) is merged away (``merge_unsupported_regions``), the pairs inside each region are kept
with weight 1, and the moduli are solved again with the smooth prior on that graph, its W chosen by the
evidence as before. No force acts across a cut, so nothing pulls a region towards its neighbours;
inside a region the prior pools every element (on the benchmark the evidence then takes W to the
region-constant limit). The filters run with the same fixed graph and W (``filtering.FIXED_GRAPH_PASSES``
passes: nothing is reweighted).

W from the data (``prior_weight=None``): the weight of largest evidence (the marginal
likelihood of the data given W; MacKay 1992, doi:10.1162/neco.1992.4.3.415), evaluated on the
Gauss-Newton linearisation of the least-squares problem at each weight's own MAP estimate, where
it is closed-form (``log_evidence``); the search over W is ``weight_choice``. Measured on the benchmark (h = 2, 30 dB): the discrepancy
principle has no solution (the fit's chi^2 stays above the number of measurements at every W,
by the model error of the first frame's velocity noise), and GCV and the unbiased predictive
risk pick the smallest W of the grid (their dof term, <= Ne, is negligible against 10^5
measurements), with three times the region RMSE of the evidence's choice.

The prior on the initial state of the filters and of the output-error least squares
(``initial_state_prior``): ``"measured"`` (the paper's) x0 = y0 with covariance R;
``"rest"``: the body starts at rest in its reference configuration, x0 = 0, known to
``REST_STD`` of the measurement noise std. The first frame's displacement noise, trusted as
a state, strains the model with noise whose volumetric part ν = 0.49 multiplies by λ/μ ≈ 50:
started from it the model's motion misses the data by chi^2 = 27 per measurement (h = 2,
30 dB, at the true moduli; 1.01 from rest), and the filters take that for information about E.
"""
from __future__ import annotations

import numpy as np
import scipy.sparse as sp

from elastomap.stages.fem.mesh import Mesh, unique_edges

PRIORS = ("none", "smooth", "tv")
INITIAL_STATES = ("measured", "rest")
TV_DELTA = 0.02  # delta of the TV weights relative to theta0
# A neighbour difference above JUMP_DELTAS delta (TV weight < 0.2) is an edge of the TV partition. On the
# benchmark (h = 2, 20 dB, seed 4) the TV estimate's jumps across the discs' rims are 20-33 kPa and its
# largest difference elsewhere 8 kPa (5.4 delta); cutting at 3, 5 or 10 delta gave the same refit.
JUMP_DELTAS = 5.0
REST_STD = 0.01  # std of the known initial state ("rest") relative to the measurement noise std


def neighbour_pairs(mesh: Mesh) -> np.ndarray:
    """Element pairs that share an edge, shape (n_pairs, 2), each pair (i, j) with i < j."""
    _, element_edges = unique_edges(mesh.elements[:, :3])
    ne = mesh.n_elements
    owner = np.repeat(np.arange(ne), 3)
    edge = element_edges.ravel()
    order = np.argsort(edge, kind="stable")
    edge, owner = edge[order], owner[order]
    shared = np.flatnonzero(edge[1:] == edge[:-1])  # an interior edge belongs to exactly two elements
    return np.sort(np.column_stack([owner[shared], owner[shared + 1]]), axis=1)


def incidence_matrix(pairs: np.ndarray, n_elements: int) -> sp.csr_matrix:
    """D (n_pairs, Ne): (D theta)_p = theta_i - theta_j for pair p = (i, j)."""
    n = len(pairs)
    rows = np.repeat(np.arange(n), 2)
    values = np.tile([1.0, -1.0], n)
    return sp.csr_matrix((values, (rows, pairs.ravel())), shape=(n, n_elements))


def graph_laplacian(pairs: np.ndarray, n_elements: int, weights: np.ndarray | None = None) -> sp.csr_matrix:
    """L_w = D^T diag(w) D, sparse (Ne, Ne); w = 1 when omitted."""
    D = incidence_matrix(pairs, n_elements)
    w = np.ones(len(pairs)) if weights is None else np.asarray(weights, dtype=np.float64)
    if w.shape != (len(pairs),) or np.any(w < 0):
        raise ValueError(f"weights must be {len(pairs)} non-negative numbers, one per neighbour pair")
    return (D.T @ sp.diags(w) @ D).tocsr()


def tv_weights(theta: np.ndarray, pairs: np.ndarray, delta: float) -> np.ndarray:
    """IRLS weights delta / sqrt((theta_i - theta_j)^2 + delta^2) of the TV prior, (n_pairs,) in (0, 1]."""
    if not delta > 0:
        raise ValueError(f"delta must be > 0, got {delta}")
    d = theta[pairs[:, 0]] - theta[pairs[:, 1]]
    return delta / np.sqrt(d * d + delta * delta)


def partition_weights(theta: np.ndarray, pairs: np.ndarray, delta: float) -> np.ndarray:
    """Edge weights of the partition of an estimate theta (Ne,) kPa: 0 on the pairs whose moduli differ
    by more than ``JUMP_DELTAS`` delta (kPa), 1 on the others; (n_pairs,)."""
    if not delta > 0:
        raise ValueError(f"delta must be > 0, got {delta}")
    d = np.abs(theta[pairs[:, 0]] - theta[pairs[:, 1]])
    return (d <= JUMP_DELTAS * delta).astype(np.float64)


def partition_regions(edge_weights: np.ndarray, pairs: np.ndarray, n_elements: int) -> np.ndarray:
    """The region (connected component over the kept pairs) of every element, (Ne,) ints from 0."""
    from scipy.sparse.csgraph import connected_components

    kept = pairs[edge_weights > 0]
    graph = sp.coo_matrix((np.ones(len(kept)), (kept[:, 0], kept[:, 1])), shape=(n_elements, n_elements))
    return connected_components(graph, directed=False)[1]


def merge_unsupported_regions(regions: np.ndarray, pairs: np.ndarray, theta: np.ndarray, fisher,
                              gradient: np.ndarray, n_measurements: int) -> np.ndarray:
    """Regions (Ne,) of a partition, with every boundary the data do not support merged away.

    The region-constant moduli theta = B c (B the (Ne, k) indicator of ``regions``) of the data's
    Gauss-Newton quadratic at theta (Ne,) -- Fisher information ``fisher`` (Ne, Ne), or a callable
    B -> F B for the matrix-free path (called once, with the first partition's k columns), ``gradient``
    g (Ne,) -- solve B^T F B c = B^T (g + F theta). Two adjacent regions whose Wald statistic
    (c_a - c_b)^2 / var(c_a - c_b) is below log(n_measurements) (the BIC's price of the extra
    parameter) are not told apart by the data: of those pairs the one whose mean moduli theta are
    closest is merged, and the test repeated until every boundary left is supported. (h = 4, 20 dB: TV split the 4-element hard disc
    9-10 kPa apart, and the refit on those halves gave 88 and 127 kPa.)
    """
    regions = np.unique(regions, return_inverse=True)[1]
    threshold = np.log(max(n_measurements, 2))
    first = np.zeros((len(regions), int(regions.max()) + 1))
    first[np.arange(len(regions)), regions] = 1.0
    # A merged partition's indicator is the first one's columns summed, so F B follows from F B_first.
    fisher_first = fisher(first) if callable(fisher) else fisher @ first
    origin = regions.copy()  # each element's region of the first partition
    while True:
        k = int(regions.max()) + 1
        merge = np.zeros((first.shape[1], k))
        merge[origin, regions] = 1.0
        B, FB = first @ merge, fisher_first @ merge
        covariance = np.linalg.pinv(B.T @ FB, hermitian=True)
        c = covariance @ (B.T @ gradient + FB.T @ theta)
        a, b = regions[pairs[:, 0]], regions[pairs[:, 1]]
        adjacent = np.unique(np.sort(np.column_stack([a, b])[a != b], axis=1), axis=0)
        if len(adjacent) == 0:
            return regions
        i, j = adjacent[:, 0], adjacent[:, 1]
        variance = covariance[i, i] + covariance[j, j] - 2 * covariance[i, j]
        wald = (c[i] - c[j]) ** 2 / np.maximum(variance, np.finfo(float).tiny)
        # Of the unsupported boundaries, the one between the most alike regions goes first: the data alone
        # may not tell two halves of one region apart, nor one half from its surroundings (the 4-element disc).
        means = np.bincount(regions, weights=theta) / np.bincount(regions)
        unsupported = np.flatnonzero(wald < threshold)
        if len(unsupported) == 0:
            return regions
        first_merge = unsupported[np.argmin(np.abs(means[i[unsupported]] - means[j[unsupported]]))]
        regions = np.unique(np.where(regions == j[first_merge], i[first_merge], regions), return_inverse=True)[1]


def prior_information(
    mesh: Mesh,
    kind: str,
    weight: float,
    q0: float,
    *,
    theta: np.ndarray | None = None,
    delta: float | None = None,
    edge_weights: np.ndarray | None = None,
) -> sp.csr_matrix:
    """Q0 = q0 (eps I + W L_w) of the module docstring, sparse (Ne, Ne).

    Parameters
    ----------
    mesh : Mesh
    kind : {"none", "smooth", "tv"}
    weight : float
        W >= 0 (ignored for ``"none"``).
    q0 : float
        Information of one element's modulus under the independent prior, kPa^-2.
    theta : ndarray, shape (Ne,), optional
        Current estimate for the TV weights (``"tv"`` only; without it TV is the smooth prior).
    delta : float, optional
        TV's delta in kPa (``"tv"`` with ``theta``).
    edge_weights : ndarray, shape (n_pairs,), optional
        Fixed weights of the neighbour pairs (``partition_weights``), in place of the TV or smooth ones.
    """
    ne = mesh.n_elements
    if kind not in PRIORS:
        raise ValueError(f"prior must be one of {PRIORS}, got {kind!r}")
    if not weight >= 0:
        raise ValueError(f"prior weight must be >= 0, got {weight}")
    if kind == "none":
        return q0 * sp.identity(ne, format="csr")
    pairs = neighbour_pairs(mesh)
    w = tv_weights(theta, pairs, delta) if kind == "tv" and theta is not None else None
    w = w if edge_weights is None else edge_weights
    return (q0 * (sp.identity(ne, format="csr") / ne + weight * graph_laplacian(pairs, ne, w))).tocsr()


def parameter_information(mesh: Mesh, settings, weight: float | None = None, theta: np.ndarray | None = None,
                          edge_weights: np.ndarray | None = None) -> sp.csr_matrix:
    """Q0 of ``settings.prior`` in kPa^-2, sparse (Ne, Ne): ``prior_information`` with
    q0 = (prior_std theta0)^-2, W = ``weight`` (default ``settings.prior_weight``) and the TV
    weights at ``theta`` (delta = TV_DELTA theta0), or the fixed ``edge_weights`` of a partition."""
    q0 = (settings.prior_std * settings.theta0) ** -2
    weight = settings.prior_weight if weight is None else weight
    return prior_information(mesh, settings.prior, 0.0 if weight is None else weight, q0,
                             theta=theta, delta=TV_DELTA * settings.theta0, edge_weights=edge_weights)


def initial_state_prior(problem, settings, R: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(x0 (2nf,), diagonal of its covariance (2nf,)) for ``settings.initial_state``.

    ``"rest"`` needs the prescribed dofs at rest at the first frame (zero displacement and
    velocity): otherwise the reference configuration is not the first frame's.
    """
    if settings.initial_state == "measured":
        return problem.measurement(0), np.asarray(R, dtype=np.float64).copy()
    prescribed = np.setdiff1d(np.arange(problem.model.n_dofs), problem.free)
    if problem.boundary_motion is not None:
        up, vp = problem.boundary_motion(problem.times[0])
    else:
        up, vp = problem.U[0, prescribed], problem.V[0, prescribed]
    scale = max(float(np.abs(problem.U[:, prescribed]).max(initial=0.0)), np.finfo(float).tiny)
    if max(np.abs(up).max(initial=0.0), problem.dt * np.abs(vp).max(initial=0.0)) > 1e-9 * scale:
        raise ValueError("initial_state='rest' needs the prescribed boundary at rest at the first frame")
    return np.zeros(2 * problem.n_free), REST_STD**2 * np.asarray(R, dtype=np.float64)


def error_std(P: np.ndarray, Q0: np.ndarray, offset: np.ndarray) -> np.ndarray:
    """The rms error of a regularised estimate, (Ne,): sqrt(diag(P - P Q0 P) + b^2), b = P Q0 offset.

    P (Ne, Ne) is the posterior covariance of the moduli, (F + Q0)^-1 for Fisher information F
    and prior information Q0 (Ne, Ne); offset = theta^ - theta0 (Ne,) the estimate's distance
    from the prior mean. The estimate theta^ = P (F theta + Q0 theta0 + noise) spreads over the
    noise with the covariance P F P = P - P Q0 P (the sandwich) around theta - b, its bias
    b = P Q0 (theta - theta0), estimated here at theta^. P itself, the Bayesian posterior, adds
    the prior's own spread, which a fixed truth does not have. Measured (h = 2, 30 dB, TV prior,
    regularised LS, 2 seeds): +-2 posterior std held 100 % of the errors (rms error / std 0.45),
    +-2 sandwich std 89.5 % (1.23), +-2 of this rms error 96.4 % (1.02).
    """
    P = 0.5 * (P + P.T)
    spread = np.diag(P) - np.einsum("ij,jk,ki->i", P, Q0, P)
    bias = P @ (Q0 @ offset)
    return np.sqrt(np.clip(spread, 0.0, None) + bias * bias)


def log_evidence(F: np.ndarray, g: np.ndarray, chi2: float, offset: np.ndarray, Q: np.ndarray) -> tuple[float, np.ndarray]:
    """Log marginal likelihood (up to a constant) of the linearised problem, and its MAP step.

    The linearised least squares: chi^2(theta + d) ~ chi2 - 2 g^T d + d^T F d (F = J^T R^-1 J,
    g = J^T R^-1 (y - h(theta))); the prior |theta + d - theta0|^2_Q with ``offset`` = theta - theta0.
    The evidence of a Gaussian prior of information Q is

        log p(y | Q) = -1/2 [chi^2(theta + d) + |offset + d|^2_Q] - 1/2 log det(F + Q) + 1/2 log det Q,

    d = (F + Q)^-1 (g - Q offset) the MAP step.
    """
    H = F + Q
    L = np.linalg.cholesky(H)
    d = np.linalg.solve(L.T, np.linalg.solve(L, g - Q @ offset))
    fit = chi2 - 2 * g @ d + d @ F @ d
    sign, logdet_q = np.linalg.slogdet(Q)
    if sign <= 0:
        raise ValueError("the prior information Q must be positive definite")
    value = -0.5 * (fit + (offset + d) @ Q @ (offset + d)) - np.sum(np.log(np.diag(L))) + 0.5 * logdet_q
    return float(value), d
