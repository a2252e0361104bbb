"""Settings and result of the dynamic identifiers (LS, EKF, FSDI and NPFSI of ``bench rect``); the wall's
quasi-static family has its own, ``stages.wall_settings.WallSettings``."""
from __future__ import annotations

from dataclasses import asdict, dataclass, field

import numpy as np

from elastomap.stages.identify.problem import IdentificationProblem, estimate_noise_std
from elastomap.stages.names import METHODS  # noqa: F401  (re-exported: the identifiers' names)
from elastomap.stages.settings_checks import check_shared_settings

# What the output-error fit and the spatial prior need to work, made their defaults: the model's
# motion started from the first frame's noisy displacement strains it with noise that nu = 0.49
# multiplies by lambda / mu ~ 50 (chi^2 27 per measurement at the true moduli against 1.01 from
# rest: ``priors``), and the filters with the prior then want a small state noise (the TV weights
# and the prior carry what process noise otherwise absorbs). Measured on the rect benchmark (h = 2,
# 30 dB): ``--prior tv`` without these gave region RMSE 24-67 kPa, with them 1.2-2.1 (issue 16).
# The filters' regressor then takes the model's noise-free motion (``regressor_motion``): the
# filtered state's noise in the regressor diluted the hard region's contrast (20 dB Poisson, seed 7:
# EKF hard mean 101.0 kPa, 102.8 on the model's motion, 102.8 on the true motion). The state noise
# stays at 0.01: less of it brings the hard disc's mean to the output-error LS's (20 dB Gaussian,
# seed 4, EKF: 100.9 kPa at 0.01, 102.4 at 0.001, the LS's 102.5) but takes the filters towards
# NPFSI's existence limit (it fails at 0 on seeds 4 and 7), and at 0.001 the soft disc's scatter
# grew past the target on one draw of ten (seed 5: NPFSI region RMSE 6.91 kPa against 2.24 at 0.01).
# (Those figures predate the filters' linearisation about the reference motion, ``filtering.transition``,
# which removed the low bias that less state noise had reduced: 30 dB Poisson, seed 9, hard disc EKF
# 99.2 -> 104.9 kPa at 0.01.)
PRIOR_COMPANIONS = {"initial_state": "rest", "process_std": 0.01, "regressor_motion": "model"}
PAPER_DEFAULTS = {"initial_state": "measured", "process_std": 0.1, "regressor_motion": "filtered"}


@dataclass(frozen=True)
class IdentifierSettings:
    """Weights and options of the identifiers, in the paper's terms.

    Attributes
    ----------
    theta0 : float
        Initial (prior) Young's modulus of every element, kPa (> 0).
    gamma : float
        H-infinity attenuation level (FSDI, NPFSI), > 1.
    measurement_std : (float, float) or None
        Std of the displacement and velocity measurement noise (R_e); None estimates
        them from the data (``estimate_noise_std``).
    process_std : float or None
        Std of the model error per frame on the state (Q_v for the EKF, the state
        disturbance weight for NPFSI), relative to the measurement std. None: the
        companion of the prior (``PRIOR_COMPANIONS``), else 0.1.
    prior_std : float
        Std of the initial modulus error relative to theta0: P0 = (prior_std theta0)^2 I
        for the EKF, Q0 = P0^-1 for FSDI and NPFSI.
    error_weight : float
        NPFSI's estimation-error weight Q: relative to each step's parameter information
        (``q_form="information"``) or to Q0 (``"fixed"``).
    q_form : {"information", "fixed"}
        NPFSI's form of Q (see ``npfsi``).
    npfsi_regressor : {"estimate", "measured"}
        Where NPFSI evaluates A_c: on its own model-propagated estimate, or on the
        measurements as the paper's eq. (20) (see ``npfsi``).
    npfsi_path : {"auto", "sparse", "dense"}
        NPFSI's implementation: ``"sparse"`` keeps Sigma in its sparse blocks (cost linear
        in the mesh; needs ``npfsi_regressor="measured"``, see ``npfsi_sparse``), ``"dense"``
        the dense information form; ``"auto"`` the sparse one where the settings allow it,
        otherwise the dense one with a warning naming the setting.
    passes : int or None
        Passes over the frames; each pass restarts the state from the first measurement
        and the parameter prior around the latest estimate (with ``prior="tv"``: at theta0,
        with the TV weights of the latest estimate). None: the method's default.
    bounds : (float, float)
        Modulus range relative to theta0 onto which the filters project their estimate.
    substeps : int
        Newmark steps per frame interval of the model's motion between frames (EKF
        prediction; LS and FSDI with ``quadrature="model"``).
    max_iterations : int
        Gauss-Newton iterations of LS with the model quadrature.
    quadrature : {"model", "hermite"}
        How LS and FSDI integrate the displacement between frames: by the model's
        Newmark bridge at the current estimate (exact for Newmark data with the same
        substeps), or by the cubic Hermite interpolant of the frames.
    prior : {"none", "smooth", "tv"}
        Prior on how the moduli vary between neighbour elements (``priors``): the paper's
        independent elements, the graph Laplacian, or edge-preserving total variation (IRLS:
        its weights refreshed between the filters' passes and the Gauss-Newton steps of LS).
        The filters' passes then restart at theta0 with the new weights.
    prior_weight : float or None
        W of Q0 = q0 (I / Ne + W L): a neighbour difference held with the std
        prior_std theta0 / sqrt(W). None: chosen from the data by the evidence of the
        regularised output-error LS (``weight_choice``; the filters run that LS first).
    tv_refit : bool
        With ``prior="tv"`` and W from the data: refit on the TV estimate's partition (``priors``,
        the smooth prior on the pairs TV did not cut, its W by the evidence again), and the filters
        run two passes with that fixed graph and W. False: the TV estimate, and the filters' IRLS passes.
    robust : bool
        Huber weights on the innovation per measurement component in the EKF and NPFSI
        updates (``robust``).
    log_modulus : bool
        EKF and NPFSI estimate phi with theta = theta0 exp(phi) (``parametrisation``).
    initial_state : {"measured", "rest"} or None
        Prior on the filters' (and output-error LS's) initial state: the first measurement
        with covariance R (the paper's), or at rest, known (``priors.initial_state_prior``).
        None: ``"rest"`` with a spatial prior or the output-error LS (``PRIOR_COMPANIONS``),
        else ``"measured"``.
    ls_residual : {"equation", "output"}
        What LS fits when ``prior`` is set or this is ``"output"``: the paper's equation
        error or the measurements against the model's motion (``ls_regularised``).
    regressor_motion : {"filtered", "model"} or None
        What the EKF and NPFSI (``npfsi_regressor="estimate"``) linearise their transition about: the
        filter's own state and estimate (the paper's extended filters), or the model's noise-free
        motion from the initial state at the previous pass's estimate (the first pass: the
        output-error LS estimate that chose W), the mean and both Jacobians
        (``filtering.transition``). The filtered state carries measurement noise, and noise in a
        regressor biases its coefficients towards the prior (regression dilution, growing with the
        noise variance); the model's motion is an instrument free of it (the bootstrap instrumental
        variable: Young 1976, doi:10.1080/00207177608922186; Soderstrom and Stoica 1983). Linearised
        about it, the augmented system is linear and a pass is a Gauss-Newton step of the output
        error. None: ``"model"`` with a
        spatial prior or the output-error LS (``PRIOR_COMPANIONS``) where NPFSI's regressor is
        its estimate, else ``"filtered"``.
    """

    theta0: float = 75.0
    gamma: float = 3.0
    measurement_std: tuple | None = None
    process_std: float | None = None
    prior_std: float = 0.5
    error_weight: float = 1.0
    q_form: str = "information"
    npfsi_regressor: str = "estimate"
    npfsi_path: str = "auto"
    passes: int | None = None
    bounds: tuple = (0.01, 100.0)
    substeps: int = 10
    quadrature: str = "model"
    max_iterations: int = 8
    prior: str = "none"
    prior_weight: float | None = None
    tv_refit: bool = True
    robust: bool = False
    log_modulus: bool = False
    initial_state: str | None = None
    ls_residual: str = "equation"
    regressor_motion: str | None = None

    def __post_init__(self):
        beyond = self.prior != "none" or self.ls_residual == "output"
        if self.regressor_motion == "model" and self.npfsi_regressor == "measured":
            raise ValueError("regressor_motion 'model' needs npfsi_regressor 'estimate' (the measured regressor "
                             "takes the measurements, not a motion)")
        for name, value in PRIOR_COMPANIONS.items():
            if getattr(self, name) is None:
                companion = beyond and not (name == "regressor_motion" and self.npfsi_regressor == "measured")
                object.__setattr__(self, name, value if companion else PAPER_DEFAULTS[name])
        if self.regressor_motion not in ("filtered", "model"):
            raise ValueError(f"regressor_motion must be 'filtered' or 'model', got {self.regressor_motion!r}")
        check_shared_settings(self)
        if self.npfsi_regressor not in ("estimate", "measured"):
            raise ValueError(f"npfsi_regressor must be 'estimate' or 'measured', got {self.npfsi_regressor!r}")
        if self.npfsi_path not in ("auto", "sparse", "dense"):
            raise ValueError(f"npfsi_path must be 'auto', 'sparse' or 'dense', got {self.npfsi_path!r}")
        if self.quadrature not in ("model", "hermite"):
            raise ValueError(f"quadrature must be 'model' or 'hermite', got {self.quadrature!r}")
        if self.substeps < 1:
            raise ValueError(f"substeps must be >= 1, got {self.substeps}")
        if self.prior not in ("none", "smooth", "tv"):
            raise ValueError(f"prior must be 'none', 'smooth' or 'tv', got {self.prior!r}")
        if self.prior_weight is not None and not (np.isfinite(self.prior_weight) and self.prior_weight >= 0):
            raise ValueError(f"prior_weight must be a number >= 0 or None (from the data), got {self.prior_weight}")
        if self.initial_state not in ("measured", "rest"):
            raise ValueError(f"initial_state must be 'measured' or 'rest', got {self.initial_state!r}")
        if self.ls_residual not in ("equation", "output"):
            raise ValueError(f"ls_residual must be 'equation' or 'output', got {self.ls_residual!r}")

    def to_dict(self) -> dict:
        return asdict(self)


@dataclass
class IdentificationResult:
    """What an identifier returns.

    Attributes
    ----------
    method : str
    E : ndarray, shape (Ne,)
        Final estimate, kPa.
    history : ndarray, shape (iterations, Ne)
        The estimate after each update (frames times passes for the filters).
    diagnostics : dict
        ``diverged`` (bool), ``reason`` (str), and method-specific figures.
    settings : dict
    std : ndarray, shape (Ne,), optional
        Each element's uncertainty where the method provides one, kPa: the rms error of the
        estimate (``priors.error_std``), except on the sparse NPFSI path, which gives the
        posterior std (it never forms the (Ne, Ne) block the rms error needs).
    posterior_std : ndarray, shape (Ne,), optional
        The Bayesian posterior std sqrt(diag P) of the filters, kPa.
    """

    method: str
    E: np.ndarray
    history: np.ndarray
    diagnostics: dict = field(default_factory=dict)
    settings: dict = field(default_factory=dict)
    std: np.ndarray | None = None
    posterior_std: np.ndarray | None = None


@dataclass(frozen=True)
class PriorChoice:
    """The spatial prior a filter runs with, chosen once per problem (``ls_regularised.choose_prior``).

    Attributes
    ----------
    weight : float or None
        W, dimensionless (``priors``); None without a spatial prior.
    diagnostics : dict
        How W was chosen (``prior_weight``, ``prior_weight_source``, and from the evidence
        ``prior_weights_tried``, ``discrepancy_weight``, ``prior_weight_warnings``).
    estimate : ndarray, shape (Ne,), optional
        The output-error LS estimate at that W, kPa, whose TV edge weights the filters' first
        pass takes; None where W was given.
    edge_weights : ndarray, shape (n_pairs,), optional
        The fixed weights of the neighbour pairs (``priors.partition_weights``) when the LS refitted
        on the TV partition: the filters then run ``filtering.FIXED_GRAPH_PASSES`` passes with them, nothing reweighted.
    """

    weight: float | None
    diagnostics: dict = field(default_factory=dict)
    estimate: np.ndarray | None = None
    edge_weights: np.ndarray | None = None


def measurement_noise(problem: IdentificationProblem, settings: IdentifierSettings) -> tuple[float, float]:
    """(sigma_U, sigma_V): the given ones, or estimated, floored at 1e-6 of the signal rms."""
    if settings.measurement_std is not None:
        return tuple(float(s) for s in settings.measurement_std)
    out = []
    for series in (problem.U[:, problem.free], problem.V[:, problem.free]):
        rms = float(np.sqrt(np.mean(series**2))) or 1.0
        out.append(max(estimate_noise_std(series), 1e-6 * rms))
    return tuple(out)


def check_estimate(theta: np.ndarray, frame: int, pass_index: int) -> str:
    """Reason the estimate is unusable, or '' when it is finite."""
    if not np.all(np.isfinite(theta)):
        return f"estimate became non-finite at frame {frame} of pass {pass_index + 1}"
    return ""
