"""The ``identify`` stage on the ventricular wall: settings in, moduli in kPa out.

The wall's motion is quasi-static (see ``static``). With the cavity pressure known the moduli
are absolute; without it only their ratios are determined (SPEC section 9), so the map is
scaled to a median of ``reference_kpa`` and flagged ``"relative"``.
"""
from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np

from elastomap.stages.fem.assembly import ElasticModel
from elastomap.stages.fem.mesh import Mesh
from elastomap.stages.identify.output_error_scale import identify_static_filter_matrix_free, identify_static_output_gn
from elastomap.stages.identify.settings import IdentificationResult
from elastomap.stages.identify.static import (
    MISFIT_LIMIT,
    StaticModel,
    StaticProblem,
    displacement_noise_std,
    identify_static,
    load_course,
    measured_rows,
    pressure_problem,
    rms_misfit,
)
from elastomap.stages.identify.temporal_noise import MIN_RESIDUAL_FRAMES, whitening_in_time
from elastomap.stages.identify.wall_prior import choose_tv_prior, tv_ls_result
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
    ``scale`` "absolute" or "relative" and the factor applied; a warning for the user or ''; ``load_scale``,
    the factor a nominal pressure was scaled by (``nominal_load_scale``; 1 for the study's own)."""

    E: np.ndarray
    history: np.ndarray
    result: IdentificationResult
    scale: str
    scale_factor: float
    warning: str
    load_scale: float = 1.0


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
        prior=settings.get("wall_prior", "tv"),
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


# Above this many elements the wall's identifiers run matrix-free (``output_error_scale``): the dense paths form
# dofs x Ne tangents and an Ne x Ne information, O(Ne^2.6) (NPFSI 3.6 s at 960 elements, 24 s at 1,764, 193 s
# at 3,800); the matrix-free filter wins from about 1,000 (``python scripts/bench_wall_scale.py``). Below it the
# dense paths keep the documented figures.
SCALE_ELEMENTS = 1000


def wall_prior_kind(method: str, problem: StaticProblem, settings: WallSettings) -> str:
    """The prior between elements that ``method`` uses on ``problem``: "none" for the paper's equation-error
    LS and FSDI; "tv" for the others with ``settings.prior`` "tv" unless ``tv_unavailable`` says why not;
    else "gaussian"."""
    if not (method in ("ekf", "npfsi") or (method == "ls" and settings.ls_residual == "output")):
        return "none"
    return "tv" if settings.prior == "tv" and tv_unavailable(problem) is None else "gaussian"


def tv_unavailable(problem: StaticProblem) -> str | None:
    """Why the TV prior cannot be used on ``problem`` (the Gaussian kernel then stands in), or None.

    Its weight is chosen by the evidence, which weighs the data's misfit by their noise level, so the frames
    must tell it: under a load, what the load's course leaves must hold the two variances of the tracking
    error's make-up (``temporal_noise.MIN_RESIDUAL_FRAMES``; one frame after the reference leaves none, and
    there the evidence took the weakest weight and 12 moduli to their bounds on a real basal slice). A
    prescribed boundary has no load course: its noise is the 4th differences' white part or the model-error
    floor, and on a noise-free ring at that floor the evidence took the moduli to one level (ratio 1.00 of
    3; the Gaussian kernel 2.83)."""
    if problem.mode != "pressure":
        return ("the contours' motion is prescribed: without a load course the frames cannot tell their noise "
                "level, which the TV prior's weight is chosen against")
    if len(problem.frames) - 1 < MIN_RESIDUAL_FRAMES:
        return (f"{len(problem.frames)} frame(s) after the reference cannot tell their own noise level, which the "
                "TV prior's weight is chosen against")
    return None


def identify_wall_problem(method: str, problem, settings: WallSettings, *, progress=None):
    """``static.identify_static``, matrix-free above ``SCALE_ELEMENTS`` elements (``output_error_scale``; its
    ``diagnostics["solver"]`` says so): LS on the output error, and the EKF and NPFSI in their plain form
    (one pass, one linearisation per update, NPFSI's information form) which the matrix-free filter follows.
    Where ``wall_prior_kind`` is "tv", the TV prior of ``wall_prior.choose_tv_prior`` at the noise the data
    show (matrix-free above the size too); ``diagnostics["prior"]`` says which prior was used."""
    kind = wall_prior_kind(method, problem, settings)
    at_scale = problem.n_elements > SCALE_ELEMENTS
    filter_at_scale = at_scale and method in ("ekf", "npfsi") and settings.passes in (None, 1) and (
        settings.update_iterations == 1 and (method == "ekf" or settings.q_form == "information"))
    if kind != "tv":
        if at_scale and method == "ls" and settings.ls_residual == "output":
            result = identify_static_output_gn(problem, settings, progress=progress)
        elif filter_at_scale:
            result = identify_static_filter_matrix_free(method, problem, settings, progress=progress)
        else:
            result = identify_static(method, problem, settings, progress=progress)
        return _with_prior_note(result, kind, problem, settings)
    sigma_u = displacement_noise_std(problem, settings)
    prior = choose_tv_prior(problem, settings, sigma_u, matrix_free=at_scale, progress=progress)
    measured = replace(settings, measurement_std=(sigma_u, 1.0))
    if method == "ls":
        result = tv_ls_result(problem, settings, prior)
    elif filter_at_scale:
        result = identify_static_filter_matrix_free(method, problem, measured, prior=prior.information,
                                                    reference=prior.theta, progress=progress)
    else:
        information = prior.information.toarray() if at_scale else prior.information
        result = identify_static(method, problem, measured, progress=progress, prior_information=information,
                                 reference=prior.theta)
    if settings.measurement_std is None:
        result.settings["measurement_std"] = None  # the noise was the data's estimate, not the user's
    result.diagnostics.update(prior.diagnostics)
    return _with_prior_note(result, kind, problem, settings)


def _with_prior_note(result: IdentificationResult, prior: str, problem: StaticProblem,
                     settings: WallSettings) -> IdentificationResult:
    result.diagnostics["prior"] = prior
    if settings.prior == "tv" and prior == "gaussian":
        result.diagnostics["prior_fallback"] = tv_unavailable(problem)  # why the Gaussian kernel stood in
    return result


def whitened_in_time(problem: StaticProblem) -> tuple[StaticProblem, dict]:
    """The loaded problem with its frames mixed so that their tracking errors are independent, and the error's
    make-up (``temporal_noise.whitening_in_time``, as the systolic window's tensions are identified).

    A tracker that integrates velocity along the path (or solves the sequence with temporal smoothness)
    accumulates its error from the reference frame: read as independent, its frames overstate the data's
    information by about their number, and the identifiers fit the drift with moduli. Mixing the frames by
    the inverse Cholesky factor of the error's covariance keeps the model linear in the loads,
    K (M U)_k = (M R)_k, so the problem stays a static one. The prescribed-boundary problem has no load
    course to separate the error from the motion by (``identify_wall`` does not call this for it)."""
    if problem.mode != "pressure":
        raise ValueError("only a loaded problem's frames can be whitened in time: it needs the load's course")
    frames = problem.frames
    M, temporal = whitening_in_time(measured_rows(problem)[frames], load_course(problem), frames)
    U, loads = problem.U.copy(), problem.loads.copy()
    U[frames], loads[frames] = M @ U[frames], M @ loads[frames]
    return StaticProblem(problem.model, U, loads=loads, frames=frames), temporal


# Below this share of the motion's variance explained by the fitted wall, the misfit (tracking error, physics the
# model lacks) carries more of the data than the fit does, and the prior shapes much of the map. Measured (one-off):
# velocity-tracked cycle phantoms 0.46-0.94 (the 15 dB one lowest), flow-tracked 0.05-0.67, the shared real
# patient's magnitude-only slices 0.15-0.30, the filling sample 0.999.
MIN_EXPLAINED = 0.5


def fit_quality(problem: StaticProblem, misfit: float) -> dict:
    """``explained_motion``: 1 - misfit^2 / rms^2 of the measured rows over the problem's frames, ``misfit`` (mm)
    the model's rms misfit at the estimate (``rms_misfit``; the frames as the identifier saw them, whitened or not),
    and ``fit_warning`` for the user where it is below ``MIN_EXPLAINED``."""
    rows = measured_rows(problem)[problem.frames]
    rms = float(np.sqrt(np.mean(rows**2)))
    if not (np.isfinite(misfit) and rms > 0):
        return {}
    explained = 1.0 - (misfit / rms) ** 2
    quality = {"explained_motion": round(explained, 4)}
    if explained < MIN_EXPLAINED:
        quality["fit_warning"] = (
            f"the wall model explains only {100 * max(explained, 0.0):.0f} % of the filling window's motion (misfit "
            f"{misfit:.3g} mm against {rms:.3g} mm rms): the rest is tracking error or physics the model lacks, so "
            "the stiffness map rests on little of the data and its prior shapes much of it")
    return quality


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
    load_scale = 1.0
    if pressure_kpa is not None and pressure_is_nominal:
        load_scale = nominal_load_scale(model, U, pressure_kpa, settings["reference_kpa"])
        pressure_kpa = load_scale * np.asarray(pressure_kpa, dtype=np.float64)
    problem = pressure_problem(model, U, pressure_kpa)
    wall_settings = identifier_settings(settings)
    temporal = {}
    if wall_prior_kind(settings["method"], problem, wall_settings) == "tv":
        # The TV prior's weight comes from the evidence, which is only as right as the noise model: read as
        # independent, frames that carry an accumulated tracking error took it to the weakest weight tried on every
        # cycle phantom. The Gaussian kernel's fixed weight was set on the frames as they are (docs/cycle.md).
        problem, temporal = whitened_in_time(problem)
    result = identify_wall_problem(settings["method"], problem, wall_settings, progress=progress)
    assumed, misfit = result.diagnostics.get("noise_std"), rms_misfit(problem, result.E)
    if assumed and np.isfinite(misfit) and misfit > MISFIT_LIMIT * assumed:
        # The model cannot come near the data at the noise it assumed (model error: plane strain, through-plane
        # motion, a nominal load's shape): identified again at the noise its own misfit shows (the
        # discrepancy principle), so that the prior, not the misfit, shapes what the data cannot decide.
        result = identify_wall_problem(settings["method"], problem, replace(wall_settings, measurement_std=(misfit, 1.0)),
                                       progress=progress)
        result.diagnostics.update(noise_std_assumed_first=assumed, misfit_first=misfit)
        misfit = rms_misfit(problem, result.E)
    result.diagnostics.update(temporal)
    result.diagnostics.update(fit_quality(problem, misfit))
    median = float(np.median(result.E))
    if not median > 0 and not result.diagnostics.get("diverged"):
        # No modulus field has a non-positive median: a failed estimate, reported as such, not a map.
        result.diagnostics.update(diverged=True, reason=(
            f"the moduli's median is {median:.3g} kPa, not positive: the estimate failed (the equation-error LS is "
            "biased by noise in the tracked displacement; --ls-residual output or the filters fit the displacement)"))
    if problem.mode == "pressure" and not pressure_is_nominal:
        return WallIdentification(result.E, result.history, result, "absolute", 1.0, "")
    factor = settings["reference_kpa"] / median if np.isfinite(median) and median > 0 else 1.0
    # A nominal load's caller says so itself (NOMINAL_WARNING covers both maps).
    warning = "" if pressure_is_nominal else RELATIVE_WARNING.format(reference=settings["reference_kpa"])
    return WallIdentification(factor * result.E, factor * result.history, result, "relative", factor, warning, load_scale)


def nominal_load_scale(model: ElasticModel, U: np.ndarray, pressure_kpa: np.ndarray, reference_kpa: float) -> float:
    """The factor c that a nominal pressure (T,) is scaled by so that a uniform wall of ``reference_kpa``
    explains the displacement U (T, 2N) best: c = <y, h> / <h, h>, h the uniform wall's response.

    A nominal load knows its shape, not its size; left unscaled, the identifiers' prior (centred on the
    reference modulus) would pull against the data's own scale, and a map that is only relative would
    carry that tug as spread. 1 where the response does not correlate positively with the data.
    """
    problem = pressure_problem(model, U, pressure_kpa)
    uniform = StaticModel(problem, np.full(model.mesh.n_elements, float(reference_kpa)))
    y = measured_rows(problem)[problem.frames]
    h = np.array([uniform.displacement(k)[uniform.rows] for k in problem.frames])
    c = float(np.sum(y * h) / np.sum(h * h)) if np.sum(h * h) > 0 else 0.0
    return c if c > 0 else 1.0


@dataclass(frozen=True)
class CycleIdentification:
    """Both maps of a sequence that holds a systole: ``stiffness`` (WallIdentification, from the filling
    window), ``tension`` (Ne,) (kPa at ES, or relative with median 1: ``tension_scale``), its ``tension_std``
    (Ne,) or None, the contractility identifier's ``contractility`` (ContractilityResult), the ``pressure``
    source ("study" or "nominal") and the user's ``warnings``. Where the systole shows no contraction the
    tension, its std and the contractility result are None, ``tension_scale`` "none", and a warning says why."""

    stiffness: WallIdentification
    tension: np.ndarray
    tension_std: np.ndarray | None
    tension_scale: str
    contractility: object
    pressure: str
    warnings: tuple


def identify_cycle(mesh: Mesh, U: np.ndarray, pressure_kpa: np.ndarray | None, times_s: np.ndarray, phases,
                   settings: dict, *, along_wall_std_ratio: float = 1.0, progress=None) -> CycleIdentification:
    """Passive stiffness from the filling window, then active tension from the systolic window with that
    stiffness (``identify.active``). ``settings["wall_load"]`` "prescribed" fits the filling window with its
    contours' motion imposed (relative stiffness); the tensions always come from the free body.

    Parameters
    ----------
    U : ndarray, shape (T, 2N), mm, relative to frame 0 (the mesh's geometry)
    pressure_kpa : ndarray (T,) or None (then ``phases.nominal_pressure`` loads the free body)
    phases : ``stages.phases.CyclePhases`` with a systole
    along_wall_std_ratio : for the tensions (``identify.active``, ``identify.aperture``): 1 for phase-contrast
        velocity or the true motion, an image tracker's from its reference frame
    """
    from elastomap.stages.identify.active import NoContraction, identify_contractility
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
                                      {"diverged": False, "reason": ""}, identifier_settings(settings).to_dict())
        stiffness = WallIdentification(E_model, E_model[None, :], result, "relative", 1.0, "")
        warnings.append(f"no filling window: the stiffness is the prior's {settings['reference_kpa']:g} kPa everywhere, "
                        "and the contractility is identified with it")
    if stiffness.result.diagnostics.get("diverged") or not np.all(E_model > 0):
        # A failed or non-positive stiffness cannot carry the systole's equilibrium (K(E) must be positive).
        warnings.append(f"the stiffness estimate failed ({stiffness.result.diagnostics.get('reason') or 'moduli <= 0'}): "
                        f"the contractility is identified with the prior's {settings['reference_kpa']:g} kPa everywhere")
        E_model = np.full(mesh.n_elements, float(settings["reference_kpa"]))  # fits the scaled nominal load
    ed, es = phases.systole
    pressure = stiffness.load_scale * pressure  # a nominal pressure at the size the filling window gave it
    try:
        contractility = identify_contractility(settings["method"], model, E_model, U[ed:es + 1] - U[ed],
                                               pressure[ed:es + 1] - pressure[ed], identifier_settings(settings),
                                               along_wall_std_ratio=along_wall_std_ratio, progress=progress)
    except NoContraction as error:
        warnings.append(f"no contractility map: {error}")
        return CycleIdentification(stiffness, None, None, "none", None, "nominal" if nominal else "study", tuple(warnings))
    tension, std, scale = contractility.tension, contractility.std, "kPa"
    if stiffness.scale == "relative":  # E known only up to a factor: so are the tensions
        median = float(np.median(tension))
        factor = 1.0 / median if np.isfinite(median) and median > 0 else 1.0
        tension, std, scale = factor * tension, None if std is None else factor * std, "relative"
    return CycleIdentification(stiffness, tension, std, scale, contractility, "nominal" if nominal else "study",
                               tuple(warnings))
