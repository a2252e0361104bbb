"""Settings of the wall's quasi-static identification: the pipeline's ``identify`` stage.

The quasi-static family (``identify.static``) has its own settings, apart from the dynamic
``IdentifierSettings`` of ``bench rect``, so that neither takes options that only the other uses;
their defaults are stated here once (``pipeline.config.RUN_DEFAULTS`` takes them from here).
Plain Python, so that the CLI's ``--help`` stays light.
"""
from __future__ import annotations

from dataclasses import asdict, dataclass

from elastomap.stages.settings_checks import check_shared_settings

WALL_PRIORS = ("tv", "gaussian")


@dataclass(frozen=True)
class WallSettings:
    """Weights and options of the quasi-static identifiers of the wall.

    Attributes
    ----------
    theta0 : float
        Initial (prior) Young's modulus of every element, kPa (> 0); without a cavity pressure
        the map's median is scaled to it (the run's ``reference_kpa``).
    gamma : float
        H-infinity attenuation level (FSDI, NPFSI), > 1.
    measurement_std : (float, float) or None
        Std of the displacement measurement noise, mm (the second number is unused by the
        quasi-static form); None estimates it from the data (``displacement_noise_std``).
    process_std : float
        Model error per frame relative to the measurement std (>= 0), added to the noise the
        filters assume.
    prior_std : float
        Std of the initial modulus error relative to theta0 (> 0).
    error_weight : float
        NPFSI's estimation-error weight Q (> 0).
    q_form : {"information", "fixed"}
        NPFSI's form of Q.
    passes : int or None
        Passes over the frames of the filters, each continuing from the previous estimate;
        None: one.
    bounds : (float, float)
        Modulus range relative to theta0 onto which the filters project their estimate:
        0 < low < 1 < high.
    max_iterations : int
        Gauss-Newton iterations of the output-error LS.
    update_iterations : int
        Linearisations per measurement update of the EKF and NPFSI (1: the extended filter;
        more: the iterated filter).
    prior : {"tv", "gaussian"}
        The prior between elements of the stiffness map (``identify.wall_prior``): ``"tv"``, edge
        preserving, its weight chosen by the evidence; ``"gaussian"``, the kernel of ``prior_length``.
    prior_length : float
        Correlation length of the Gaussian prior on the moduli, mm (also the tensions' prior): 0 keeps
        the paper's independent elements; a few element sizes couple neighbours
        (``static.spatial_prior_precision``). The default, 6 mm, is about the thickness of a healthy
        left-ventricular wall: two elements that far apart share much of their stiffness.
    model_error : float
        Floor of the displacement noise std, relative to the rms measured displacement (>= 0):
        the model's own error (plane strain, linear elasticity) that the data's noise
        estimate does not see (``static.displacement_noise_std``).
    ls_residual : {"equation", "output"}
        What LS fits: the equilibrium equations' residual or the measured displacement against
        the model's.
    """

    theta0: float = 75.0
    gamma: float = 3.0
    measurement_std: tuple | None = None
    process_std: float = 0.0
    prior_std: float = 0.5
    error_weight: float = 1.0
    q_form: str = "information"
    passes: int | None = None
    bounds: tuple = (0.05, 20.0)
    max_iterations: int = 8
    update_iterations: int = 1
    prior: str = "tv"
    prior_length: float = 6.0
    model_error: float = 0.03
    ls_residual: str = "equation"

    def __post_init__(self):
        check_shared_settings(self)
        for name in ("model_error", "prior_length"):
            if not getattr(self, name) >= 0:
                raise ValueError(f"{name} must be >= 0, got {getattr(self, name)}")
        for name in ("max_iterations", "update_iterations"):
            value = getattr(self, name)
            if int(value) != value or value < 1:
                raise ValueError(f"{name} must be a positive integer, got {value}")
        if self.prior not in WALL_PRIORS:
            raise ValueError(f"prior must be one of {', '.join(WALL_PRIORS)}, got {self.prior!r}")
        if self.ls_residual not in ("equation", "output"):
            raise ValueError(f"ls_residual must be 'equation' or 'output', got {self.ls_residual!r}")

    def to_dict(self) -> dict:
        return asdict(self)
