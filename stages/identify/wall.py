"""The ``identify`` stage on the ventricular wall: settings in, moduli in kPa out.

The wall's motion is quasi-static (see ``static``). With the cavity pressure known the moduli
are absolute; without it only their ratios are determined (SPEC section 9), so the map is
scaled to a median of ``reference_kpa`` and flagged ``"relative"``.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from elastomap.stages.fem.assembly import ElasticModel
from elastomap.stages.fem.mesh import Mesh
from elastomap.stages.identify.settings import IdentificationResult
from elastomap.stages.identify.static import identify_static, pressure_problem
from elastomap.stages.wall_settings import WallSettings

MYOCARDIUM_DENSITY_KG_MM3 = 1.05e-6
# The measurement noise is estimated from 4th temporal differences (problem.estimate_noise_std): 6 frames at least.
MIN_NOISE_FRAMES = 6
RELATIVE_WARNING = ("the study has no cavity pressure curve (meta.json pressure_kpa): only relative stiffness "
                    "is determined; the map is scaled to a median of {reference:g} kPa")
NOMINAL_WARNING = ("the study has no cavity pressure curve (meta.json pressure_kpa): the wall is loaded by a nominal "
                   "Wiggers-like pressure on the detected phases, so only relative stiffness and contractility are "
                   "determined (stiffness scaled to a median of {reference:g} kPa, contractility to a median of 1)")


@dataclass(frozen=True)
class WallIdentification:
    """E (Ne,) kPa and history (iterations, Ne) kPa after scaling; the identifier's own result;
    ``scale`` "absolute" or "relative" and the factor applied; a warning for the user or ''."""

    E: np.ndarray
    history: np.ndarray
    result: IdentificationResult
    scale: str
    scale_factor: float
    warning: str


def identifier_settings(settings: dict) -> WallSettings:
    """WallSettings from the run settings (``pipeline.config.RUN_DEFAULTS`` keys)."""
    return WallSettings(
        theta0=settings["reference_kpa"],
        gamma=settings["gamma"],
        process_std=settings["process_std"],
        prior_std=settings["prior_std"],
        passes=settings["passes"],
        bounds=tuple(settings["bounds"]),
        prior_length=settings["prior_length_mm"],
        model_error=settings["model_error"],
        ls_residual=settings.get("ls_residual", "equation"),
    )


def data_warnings(U: np.ndarray, pixel_mm: float) -> list[str]:
    """Why a map identified from the nodal displacement U (T, 2N) mm may not mean much, for the user.

    Two limits of the data, not of the method: too few frames after the reference for the noise
    estimate, and a wall that deforms by less than a pixel (``pixel_mm``, the finer spacing), where
    tracking error is as large as the motion. The deformation is measured after removing each frame's
    mean translation, as bulk motion of the heart carries no strain.
    """
    warnings = []
    frames = len(U) - 1
    if frames < MIN_NOISE_FRAMES:
        warnings.append(f"only {frames} frame(s) after the reference: too few to estimate the measurement noise "
                        f"(its 4th differences need {MIN_NOISE_FRAMES}); the map rests on {frames} equilibrium(s) "
                        "and the filters' assumed noise alone")
    nodal = np.asarray(U, dtype=np.float64).reshape(len(U), -1, 2)
    deformation = nodal - nodal.mean(axis=1, keepdims=True)
    peak = float(np.hypot(deformation[..., 0], deformation[..., 1]).max())
    if peak < pixel_mm:
        warnings.append(f"the wall moves at most {peak:.2f} mm apart from translation, less than a pixel "
                        f"({pixel_mm:g} mm): tracking error is as large as the motion, so the map is not meaningful")
    return warnings


def identify_wall(mesh: Mesh, U: np.ndarray, pressure_kpa: np.ndarray | None, settings: dict, *,
                  pressure_is_nominal: bool = False, progress=None) -> WallIdentification:
    """Young's modulus per element of the wall from nodal displacement U (T, 2N) mm.

    Parameters
    ----------
    mesh : Mesh with boundary sets ``endo`` and ``epi`` (mm)
    U : ndarray, shape (T, 2N), relative to the reference (unloaded) frame 0
    pressure_kpa : ndarray, shape (T,), or None
    settings : dict with ``method``, ``poisson`` and the keys of ``identifier_settings``
    pressure_is_nominal : bool
        The pressure is a nominal waveform (``phases.nominal_pressure``), not the study's: the free body
        is loaded by it, and the map's scale is relative.
    """
    model = ElasticModel.build(mesh, nu=settings["poisson"], density=MYOCARDIUM_DENSITY_KG_MM3)
    problem = pressure_problem(model, U, pressure_kpa)
    result = identify_static(settings["method"], problem, identifier_settings(settings), progress=progress)
    if problem.mode == "pressure" and not pressure_is_nominal:
        return WallIdentification(result.E, result.history, result, "absolute", 1.0, "")
    median = float(np.median(result.E))
    factor = settings["reference_kpa"] / median if np.isfinite(median) and median > 0 else 1.0
    # A nominal load's caller says so itself (NOMINAL_WARNING covers both maps).
    warning = "" if pressure_is_nominal else RELATIVE_WARNING.format(reference=settings["reference_kpa"])
    return WallIdentification(factor * result.E, factor * result.history, result, "relative", factor, warning)


@dataclass(frozen=True)
class CycleIdentification:
    """Both maps of a sequence that holds a systole: ``stiffness`` (WallIdentification, from the filling
    window), ``tension`` (Ne,) (kPa at ES, or relative with median 1: ``tension_scale``), its ``tension_std``
    (Ne,) or None, the contractility identifier's ``contractility`` (ContractilityResult), the ``pressure``
    source ("study" or "nominal") and the user's ``warnings``."""

    stiffness: WallIdentification
    tension: np.ndarray
    tension_std: np.ndarray | None
    tension_scale: str
    contractility: object
    pressure: str
    warnings: tuple


def identify_cycle(mesh: Mesh, U: np.ndarray, pressure_kpa: np.ndarray | None, times_s: np.ndarray, phases,
                   settings: dict, *, progress=None) -> CycleIdentification:
    """Passive stiffness from the filling window, then active tension from the systolic window with that
    stiffness (``identify.active``). ``settings["wall_load"]`` "prescribed" fits the filling window with its
    contours' motion imposed (relative stiffness); the tensions always come from the free body.

    Parameters
    ----------
    U : ndarray, shape (T, 2N), mm, relative to frame 0 (the mesh's geometry)
    pressure_kpa : ndarray (T,) or None (then ``phases.nominal_pressure`` loads the free body)
    phases : ``stages.phases.CyclePhases`` with a systole
    """
    from elastomap.stages.identify.active import identify_contractility
    from elastomap.stages.phases import nominal_pressure

    if not phases.has_systole:
        raise ValueError("identify_cycle needs a sequence with a systole; use identify_wall for filling only")
    nominal = pressure_kpa is None
    pressure = nominal_pressure(times_s, phases) if nominal else np.asarray(pressure_kpa, dtype=np.float64)
    warnings = [NOMINAL_WARNING.format(reference=settings["reference_kpa"])] if nominal else []
    model = ElasticModel.build(mesh, nu=settings["poisson"], density=MYOCARDIUM_DENSITY_KG_MM3)
    if phases.filling is not None:
        first, last = phases.filling
        window = slice(first, last + 1)
        # The first filling frame is the passive reference: relaxed, the muscle no longer pulls.
        prescribed = settings.get("wall_load") == "prescribed"
        stiffness = identify_wall(mesh, U[window] - U[first], None if prescribed else pressure[window] - pressure[first],
                                  settings, pressure_is_nominal=nominal, progress=progress)
        E_model = stiffness.E / stiffness.scale_factor  # in the units of the load (nominal or kPa)
    else:
        E_model = np.full(mesh.n_elements, float(settings["reference_kpa"]))
        result = IdentificationResult(settings["method"], E_model, E_model[None, :],
                                      {"diverged": False, "reason": ""}, {})
        stiffness = WallIdentification(E_model, E_model[None, :], result, "relative", 1.0, "")
        warnings.append(f"no filling window: the stiffness is the prior's {settings['reference_kpa']:g} kPa everywhere, "
                        "and the contractility is identified with it")
    ed, es = phases.systole
    method = settings["method"]
    contractility = identify_contractility(method, model, E_model, U[ed:es + 1] - U[ed], pressure[ed:es + 1] - pressure[ed],
                                           identifier_settings(settings), progress=progress)
    tension, std, scale = contractility.tension, contractility.std, "kPa"
    if stiffness.scale == "relative":  # E known only up to a factor: so are the tensions
        median = float(np.median(tension))
        factor = 1.0 / median if np.isfinite(median) and median > 0 else 1.0
        tension, std, scale = factor * tension, None if std is None else factor * std, "relative"
    return CycleIdentification(stiffness, tension, std, scale, contractility, "nominal" if nominal else "study",
                               tuple(warnings))
