"""The seven stages of ``elastomap run`` as one abstraction (``Stage``), in order (``STAGES``).

A stage says what its fingerprint folds in (the upstream stages' keys and its own settings), what
it records as its settings, how it computes and writes its folder, and how its products are read
back for the stages after it, with the line the run's log shows. The science is in ``stages/``;
everything here is the application's: files, logs, progress and debug pictures. The runner
(``run.run_stages``) is a loop over ``STAGES``.
"""
from __future__ import annotations

import json
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Callable

import numpy as np

from elastomap.pipeline.artifacts import ArtifactStore, fingerprint
from elastomap.pipeline.config import STAGE_NAMES
from elastomap.pipeline.progress import ProgressBar
from elastomap.stages.fem.mesh import Mesh
from elastomap.stages.segment import SegmentSettings, segment
from elastomap.stages.track import TrackSettings
from elastomap.stages.trackers import FILLING_RETRACKED, MAGNITUDE_TRACKERS, track_sequence
from elastomap.stages.wall_mesh import MeshSettings, WallContours, contours_from_mask, element_angles, label_regions, mesh_wall

NOMINAL_FILLING_WARNING = ("the study has no cavity pressure curve (meta.json pressure_kpa): the free wall is loaded by a "
                           "nominal diastolic filling pressure, so only relative stiffness is determined; the map is "
                           "scaled to a median of {reference:g} kPa (--wall-load prescribed imposes the measured "
                           "contour motion instead)")
IDENTIFY_KEYS = ("method", "reference_kpa", "poisson", "prior_std", "gamma", "process_std", "passes", "bounds",
                 "prior_length_mm", "model_error", "ls_residual", "wall_load", "wall_prior")


@dataclass
class RunContext:
    """What the stages of one run share: the loaded study (an ``ImageSequence``), its path, the run's
    settings (``RUN_DEFAULTS`` keys), the artifact store, the log (a callable or None), and, as the
    stages go, each stage's fingerprint (``keys``) and the products read back (``products``)."""

    sequence: object
    study_path: Path
    settings: dict
    store: ArtifactStore
    log: Callable | None
    show_progress: bool
    load_options: dict
    keys: dict = field(default_factory=dict)
    products: dict = field(default_factory=dict)

    def say(self, line: str) -> None:
        if self.log is not None:
            self.log(line)


@dataclass(frozen=True)
class Stage:
    """One stage: ``key(ctx)`` its fingerprint, ``settings(ctx)`` what ``stage.json`` records,
    ``compute(ctx, folder)`` writes the folder's files and returns the summary, ``read(ctx)`` loads the
    products into ``ctx.products`` and returns the log line (warnings it logs itself),
    ``committed(ctx)``, where given, what follows a computed stage once its folder is in place, and
    ``notes(ctx)``, where given, what is logged after the stage's line."""

    name: str
    key: Callable[[RunContext], str]
    settings: Callable[[RunContext], dict]
    compute: Callable[[RunContext, Path], dict]
    read: Callable[[RunContext], str]
    committed: Callable[[RunContext], None] | None = None
    notes: Callable[[RunContext], None] | None = None


def study_stamp(path: Path) -> list:
    """Names, sizes and modification times of the study's files (or of the study file): its fingerprint input."""
    if path.is_file():
        return [(path.name, path.stat().st_size, path.stat().st_mtime_ns)]
    return sorted((str(p.relative_to(path)), p.stat().st_size, p.stat().st_mtime_ns) for p in path.rglob("*") if p.is_file())


def load_mesh(path: Path) -> Mesh:
    data = np.load(path)
    return Mesh(data["nodes"], data["triangles"], {"endo": data["endo"], "epi": data["epi"]}, data["regions"],
                ("remote", "infarct"))


# ----------------------------------------------------------------------------- load

def _load_key(ctx: RunContext) -> str:
    path = ctx.study_path
    mask = ctx.load_options.get("infarct_mask")
    mask_stamp = [study_stamp(Path(mask))] if mask and Path(mask).exists() else []
    return fingerprint("load", study_stamp(path) if path.exists() else str(path), ctx.load_options, *mask_stamp)


def _load_compute(ctx: RunContext, folder: Path) -> dict:
    sequence = ctx.sequence
    np.save(folder / "magnitude.npy", sequence.magnitude)
    if sequence.velocity is not None:
        np.save(folder / "velocity.npy", sequence.velocity)
    if sequence.infarct_mask is not None:
        np.save(folder / "infarct_mask.npy", sequence.infarct_mask)
    info = {"spacing_mm": sequence.spacing_mm, "frame_times_s": sequence.times.tolist(),
            "pressure_kpa": None if sequence.pressure_kpa is None else sequence.pressure_kpa.tolist(),
            "source": sequence.source, "slice": sequence.slice_info, "frames": len(sequence.times),
            "velocity": sequence.velocity is not None, "warnings": list(sequence.warnings)}
    (folder / "study.json").write_text(json.dumps(info, indent=2))
    from elastomap.pipeline.stage_figures import debug_load  # matplotlib: only when a stage is computed

    debug_load(folder / "load.png", sequence)
    return {"frames": len(sequence.times), "pressure": sequence.pressure_kpa is not None}


def _load_read(ctx: RunContext) -> str:
    sequence, chosen = ctx.sequence, ctx.sequence.slice_info
    return (f"{len(sequence.times)} frames {sequence.magnitude.shape[1:]}, "
            f"velocity {'yes' if sequence.velocity is not None else 'no'}, "
            f"pressure {'yes' if sequence.pressure_kpa is not None else 'no'}"
            + (f", slice {chosen['index']} (0-based, of 0..{chosen['count'] - 1})" if chosen else ""))


def _load_warnings(ctx: RunContext) -> None:
    for warning in ctx.sequence.warnings:
        ctx.say(f"warning: {warning}")


# ----------------------------------------------------------------------------- segment

def _segmenter(ctx: RunContext) -> SegmentSettings:
    return SegmentSettings(**ctx.settings.get("segment", {}))


def _segment_settings(ctx: RunContext) -> dict:
    return {**asdict(_segmenter(ctx)), "use_mask": ctx.settings["use_mask"], "lv_center": ctx.settings["lv_center"],
            "ed_frame": ctx.settings["ed_frame"], "es_frame": ctx.settings["es_frame"]}


# The segment folder's layout: 2 added phases.json. A folder of an older layout has another key, so a run
# over it recomputes the stage (and those after it) rather than trust files it lacks.
SEGMENT_LAYOUT = 2


def _segment_key(ctx: RunContext) -> str:
    given = _given_phases(ctx)  # in the key only when given: a run without them keeps the key of a run before them
    return fingerprint("segment", ctx.keys["load"], asdict(_segmenter(ctx)), ctx.settings["use_mask"], ctx.settings["lv_center"],
                       SEGMENT_LAYOUT, *([given] if given else []))


def _masks_key(ctx: RunContext) -> str:
    """The wall masks' own fingerprint: the segment stage's without the given ED / ES, which change phases.json
    alone (a stack's first pass segments every slice before the stack's phases are known)."""
    return fingerprint("segment masks", ctx.keys["load"], asdict(_segmenter(ctx)), ctx.settings["use_mask"],
                       ctx.settings["lv_center"], SEGMENT_LAYOUT)


def _segmentation_before(ctx: RunContext) -> tuple[np.ndarray, dict] | None:
    """(masks (T, H, W) bool, the stage summary) of the segment folder in place when its masks are the ones this
    run would compute (same ``_masks_key``), else None."""
    folder = ctx.store.root / "segment"
    try:
        summary = json.loads((folder / "stage.json").read_text())["summary"]
        if summary.get("masks_key") != _masks_key(ctx):
            return None
        return np.load(folder / "myocardium.npy").astype(bool), summary
    except (OSError, KeyError, ValueError):
        return None


def _given_phases(ctx: RunContext) -> dict:
    """The run's ED / ES settings that are given (``--ed-frame``, ``--es-frame``, a stack's volume curve)."""
    return {key: ctx.settings[key] for key in ("ed_frame", "es_frame") if ctx.settings[key] is not None}


def _segment_compute(ctx: RunContext, folder: Path) -> dict:
    sequence = ctx.sequence
    before = _segmentation_before(ctx)
    if before is not None:
        masks, summary = before
        notes = {key: summary[key] for key in ("interpolated_frames", "thick_wall_reading", "confidence")}
        ctx.say("segment: the wall of the run before kept (only the ED / ES given changed); the phases computed anew")
    else:
        masks, notes = _segmented(ctx)
    contours = contours_from_mask(masks[0], sequence.spacing_mm)
    phases = _phases(ctx, masks)
    (folder / "phases.json").write_text(json.dumps(phases.to_dict(), indent=2))
    np.save(folder / "myocardium.npy", masks.astype(np.uint8))
    px = lambda poly: (poly / np.array([sequence.spacing_mm[1], sequence.spacing_mm[0]])).tolist()  # noqa: E731
    (folder / "contours.json").write_text(json.dumps({
        "endo_mm": contours.endo.tolist(), "epi_mm": contours.epi.tolist(),
        "endo_px": px(contours.endo), "epi_px": px(contours.epi)}))
    from elastomap.pipeline.stage_figures import debug_segment  # matplotlib: only when a stage is computed

    debug_segment(folder / "segment.png", sequence, masks, contours, phases)
    return {"wall_px": int(masks[0].sum()), **notes, "ed": phases.ed, "es": phases.es, "systole": phases.systole,
            "filling": phases.filling, "masks_key": _masks_key(ctx)}


def _segmented(ctx: RunContext) -> tuple[np.ndarray, dict]:
    """(masks (T, H, W) bool, the notes for the stage summary) of the segmenter on the sequence (the study's
    own mask at frame 0 with ``--use-mask``); its warnings logged."""
    sequence = ctx.sequence
    result = segment(sequence.magnitude, _segmenter(ctx), spacing_mm=sequence.spacing_mm[1], lv_center=ctx.settings["lv_center"])
    if result.filled:
        frames = ", ".join(map(str, result.filled))
        ctx.say(f"warning: segment: no ring of their own in frame(s) {frames} "
                f"({next(iter(result.filled.values()))}); their contours are interpolated from the neighbouring frames")
    if result.thick_wall:
        ctx.say("segment: little but background around the bright region at the LV centre: read as a cavity "
                "inside a thick (hypertrophic) wall; if the wall is not thick, check segment/segment.png")
    masks = result.myocardium
    if ctx.settings["use_mask"]:
        if sequence.myocardium_mask is None:
            raise FileNotFoundError("--use-mask needs myocardium_mask.png in the study folder")
        masks = masks.copy()
        masks[0] = sequence.myocardium_mask
    # Per frame, the fraction of rays along which the epicardium met an edge (0: frame interpolated).
    return masks, {"interpolated_frames": list(result.filled), "thick_wall_reading": result.thick_wall,
                   "confidence": [round(float(c), 3) for c in result.confidence]}


def _phases(ctx: RunContext, masks: np.ndarray):
    """The cycle's phases from the segmented cavity's area (``stages.phases``), meta.json's hints first."""
    from elastomap.pipeline.sequence import StudyError
    from elastomap.stages.phases import cavity_areas, detect_phases

    hints, given_by, given = dict(ctx.sequence.cycle or {}), "meta.json", _given_phases(ctx)
    if given:  # the run's own frames first
        hints, given_by = {**hints, **given}, "the run's settings"
    try:
        return detect_phases(cavity_areas(masks, ctx.sequence.spacing_mm), ctx.sequence.times, phase=hints.get("phase"),
                             ed_frame=hints.get("ed_frame"), es_frame=hints.get("es_frame"), given_by=given_by)
    except ValueError as error:
        raise StudyError(f"segment: {error}") from None


def _segment_read(ctx: RunContext) -> str:
    from elastomap.stages.phases import CyclePhases

    masks = np.load(ctx.store.root / "segment" / "myocardium.npy").astype(bool)
    ctx.products["masks"] = masks
    phases = CyclePhases.from_dict(json.loads((ctx.store.root / "segment" / "phases.json").read_text()))
    ctx.products["phases"] = phases
    for warning in phases.warnings:
        ctx.say(f"warning: segment: {warning}")
    return f"wall {masks[0].sum()} px at the reference frame; {phases.describe()}"


# ----------------------------------------------------------------------------- track

def _track_settings(ctx: RunContext) -> TrackSettings:
    tracker = ctx.settings["tracker"]
    if tracker == "auto":
        tracker = "velocity" if ctx.sequence.velocity is not None else "flow"
    return TrackSettings(tracker=tracker)


def _track_key(ctx: RunContext) -> str:
    if ctx.settings["tracker"] == "auto" and ctx.sequence.velocity is None:
        ctx.say("note: the study has no velocity maps (magnitude only): tracking with --tracker flow")
    settings = _track_settings(ctx)
    # A beat's filling window is tracked again from its own first frame by the register tracker
    # (``stages.trackers.FILLING_RETRACKED``): a key of its own, so a folder tracked before is not reused.
    if settings.tracker in FILLING_RETRACKED:
        return fingerprint("track", ctx.keys["segment"], asdict(settings), "filling window re-tracked")
    return fingerprint("track", ctx.keys["segment"], asdict(settings))


def _track_compute(ctx: RunContext, folder: Path) -> dict:
    settings, masks = _track_settings(ctx), ctx.products["masks"]
    bar = ProgressBar(f"track ({settings.tracker})", enabled=ctx.show_progress)
    sequence, phases = ctx.sequence, ctx.products["phases"]
    filling = phases.filling if phases.has_systole else None
    tracked = track_sequence(sequence.magnitude, sequence.velocity, sequence.venc_mm_s, sequence.times, sequence.spacing_mm,
                             masks, settings, periodic=phases.has_systole, filling=filling, progress=bar)
    bar.close()
    np.save(folder / "displacement.npy", tracked.displacement)
    np.save(folder / "velocity.npy", tracked.velocity)
    from elastomap.pipeline.stage_figures import debug_track, debug_track_frames  # matplotlib: only when computed

    debug_track(folder / "track.png", ctx.sequence, masks, tracked.displacement)
    debug_track_frames(folder / "frames.png", ctx.sequence, masks, tracked.displacement)
    retracked = list(filling) if filling is not None and settings.tracker in FILLING_RETRACKED else None
    if retracked:
        ctx.say(f"track: the filling window (frames {retracked[0]}-{retracked[1]}) tracked again from its first frame")
    smoothing = list(tracked.smoothing_mm) if tracked.smoothing_mm is not None else None
    if smoothing:
        ctx.say(f"track: velocity maps smoothed over {min(smoothing):g}-{max(smoothing):g} mm, each frame at the scale "
                "of least estimated error (stage.json velocity_smoothing_mm)")
    return {"peak_mm": float(np.hypot(*tracked.displacement[:, :, masks[0]].transpose(1, 0, 2)).max()),
            "filling_window_retracked": retracked, "velocity_smoothing_mm": smoothing}


def _track_read(ctx: RunContext) -> str:
    displacement = np.load(ctx.store.root / "track" / "displacement.npy")
    ctx.products["displacement"] = displacement
    return f"peak displacement {np.hypot(displacement[:, 0], displacement[:, 1]).max():.2f} mm"


# ----------------------------------------------------------------------------- mesh

def _mesh_settings(ctx: RunContext) -> MeshSettings:
    return MeshSettings(ctx.settings["element_size_mm"], ctx.settings["element_order"])


def _mesh_compute(ctx: RunContext, folder: Path) -> dict:
    sequence = ctx.sequence
    contour_data = json.loads((ctx.store.root / "segment" / "contours.json").read_text())
    contours = WallContours(np.array(contour_data["endo_mm"]), np.array(contour_data["epi_mm"]))
    mesh = mesh_wall(contours, _mesh_settings(ctx))
    if sequence.infarct_mask is not None:
        mesh = label_regions(mesh, sequence.infarct_mask, sequence.spacing_mm)
    np.savez(folder / "mesh.npz", nodes=mesh.nodes, triangles=mesh.elements, endo=mesh.boundary["endo"],
             epi=mesh.boundary["epi"], regions=mesh.regions)
    from elastomap.pipeline.export import write_vtu  # meshio: only when a mesh is written

    write_vtu(folder / "mesh.vtu", mesh)
    from elastomap.pipeline.stage_figures import debug_mesh  # matplotlib: only when a stage is computed

    debug_mesh(folder / "mesh.png", sequence, mesh)
    return {"nodes": mesh.n_nodes, "elements": mesh.n_elements, "min_angle_deg": float(element_angles(mesh).min())}


def _mesh_read(ctx: RunContext) -> str:
    mesh = load_mesh(ctx.store.root / "mesh" / "mesh.npz")
    ctx.products["mesh"] = mesh
    return f"{mesh.n_nodes} nodes, {mesh.n_elements} elements"


# ----------------------------------------------------------------------------- sample

def _sample_compute(ctx: RunContext, folder: Path) -> dict:
    from elastomap.stages.sample import sample_kinematics

    sequence, mesh = ctx.sequence, ctx.products["mesh"]
    if ctx.settings["truth_motion"]:
        # Debug path: the phantom's true Lagrangian motion in place of the tracked one.
        field_mm = np.load(ctx.study_path / "truth" / "displacement.npy").astype(np.float64)
        wall0 = np.load(ctx.study_path / "truth" / "myocardium_mask.npy")[0]
        velocity = np.gradient(field_mm, sequence.times, axis=0)
        U, Udot = sample_kinematics(mesh.nodes, field_mm, velocity, wall0, sequence.spacing_mm)
    else:
        velocity = np.load(ctx.store.root / "track" / "velocity.npy")
        U, Udot = sample_kinematics(mesh.nodes, ctx.products["displacement"], velocity, ctx.products["masks"][0],
                                    sequence.spacing_mm)
    np.savez(folder / "kinematics.npz", U=U, Udot=Udot)
    from elastomap.pipeline.stage_figures import debug_sample  # matplotlib: only when a stage is computed

    debug_sample(folder / "sample.png", sequence, mesh.nodes, mesh.elements, U)
    return {"peak_nodal_mm": float(np.abs(U).max())}


def _sample_read(ctx: RunContext) -> str:
    U = np.load(ctx.store.root / "sample" / "kinematics.npz")["U"]
    ctx.products["U"] = U
    return f"peak nodal displacement {np.abs(U).max():.2f} mm" + (" (truth motion)" if ctx.settings["truth_motion"] else "")


# ----------------------------------------------------------------------------- identify

def _identify_settings(ctx: RunContext) -> dict:
    return {key: ctx.settings[key] for key in IDENTIFY_KEYS}


def _along_wall_std_ratio(ctx: RunContext, mesh) -> float:
    """How much worse an image tracker sees the motion along the wall than across it (``identify.aperture``); 1
    for phase-contrast velocity (its noise is isotropic) and for the phantom's true motion."""
    tracker = _track_settings(ctx).tracker
    if ctx.settings["truth_motion"] or tracker not in MAGNITUDE_TRACKERS:
        return 1.0
    from elastomap.stages.fem.active import ring_center
    from elastomap.stages.identify.aperture import along_wall_std_ratio

    return along_wall_std_ratio(ctx.sequence.magnitude, ctx.products["masks"][0], ring_center(mesh),
                                ctx.sequence.spacing_mm)


def _identify_compute(ctx: RunContext, folder: Path) -> dict:
    # scipy.linalg: only when identifying
    from elastomap.stages.identify.wall import data_warnings, identify_cycle, identify_wall

    mesh, U, settings = ctx.products["mesh"], ctx.products["U"], _identify_settings(ctx)
    phases, sequence = ctx.products["phases"], ctx.sequence
    bar = ProgressBar(f"identify ({settings['method']})", enabled=ctx.show_progress)
    cycle = None
    if phases.has_systole:
        cycle = identify_cycle(mesh, U, sequence.pressure_kpa, sequence.times, phases, settings,
                               along_wall_std_ratio=_along_wall_std_ratio(ctx, mesh), progress=bar)
        outcome = cycle.stiffness
    elif settings["wall_load"] == "prescribed":
        outcome = identify_wall(mesh, U, None, settings, progress=bar)
    elif sequence.pressure_kpa is None:
        from elastomap.stages.phases import nominal_pressure

        outcome = identify_wall(mesh, U, nominal_pressure(sequence.times, phases), settings, pressure_is_nominal=True,
                                progress=bar)
        outcome = replace(outcome, warning=NOMINAL_FILLING_WARNING.format(reference=settings["reference_kpa"]))
    else:
        outcome = identify_wall(mesh, U, sequence.pressure_kpa, settings, progress=bar)
    bar.close()
    warnings = ([outcome.warning] if outcome.warning else []) + (list(cycle.warnings) if cycle else [])
    if "fit_warning" in outcome.result.diagnostics:
        warnings.append(outcome.result.diagnostics["fit_warning"])
    for warning in warnings:
        ctx.say(f"warning: {warning}")
    result = outcome.result
    np.save(folder / "youngs_modulus.npy", outcome.E)
    np.save(folder / "history.npy", outcome.history)
    if result.std is not None:
        np.save(folder / "std.npy", outcome.scale_factor * result.std)
    record = {"method": result.method, "settings": result.settings, "diagnostics": result.diagnostics,
              "scale": outcome.scale, "warning": " ".join(warnings), "scale_factor": outcome.scale_factor,
              "data_warnings": data_warnings(U, min(sequence.spacing_mm)),
              "frames": {"stiffness": list(phases.filling) if phases.filling else None,
                         "contractility": list(phases.systole) if phases.systole else None}}
    if cycle is not None and cycle.tension is not None:
        np.save(folder / "active_tension.npy", cycle.tension)
        if cycle.tension_std is not None:
            np.save(folder / "active_tension_std.npy", cycle.tension_std)
        record["contractility"] = {"method": cycle.contractility.method, "scale": cycle.tension_scale,
                                   "pressure": cycle.pressure, "twitch": [round(float(v), 4) for v in cycle.contractility.twitch],
                                   "diagnostics": cycle.contractility.diagnostics}
    elif cycle is not None:
        record["contractility_skipped"] = cycle.warnings[-1]
    if outcome.load_scale != 1.0:
        record["nominal_load_scale"] = outcome.load_scale
    (folder / "identify.json").write_text(json.dumps(record, indent=2, default=float))
    from elastomap.pipeline.stage_figures import debug_identify  # matplotlib: only when a stage is computed

    debug_identify(folder / "identify.png", mesh, outcome)
    summary = {"median_kpa": float(np.median(outcome.E)), "scale": outcome.scale, "diverged": bool(result.diagnostics["diverged"])}
    if "contractility" in record:
        summary.update(contractility_median=float(np.median(cycle.tension)), contractility_scale=cycle.tension_scale)
    return summary


def _identify_read(ctx: RunContext) -> str:
    E = np.load(ctx.store.root / "identify" / "youngs_modulus.npy")
    record = json.loads((ctx.store.root / "identify" / "identify.json").read_text())
    ctx.products.update(E=E, record=record)
    for warning in record.get("data_warnings", []):
        ctx.say(f"warning: {warning}")
    if record["diagnostics"]["diverged"]:
        ctx.say(f"warning: {record['method']} diverged: {record['diagnostics']['reason']}")
    median, p05, p95 = np.median(E), np.percentile(E, 5), np.percentile(E, 95)
    if record["scale"] == "absolute":
        line = f"{record['method']}: E median {median:.1f} kPa (p05 {p05:.1f}, p95 {p95:.1f}), scale absolute"
    else:
        line = (f"{record['method']}: relative stiffness, p05 {p05 / median:.2f} and p95 {p95 / median:.2f} of the "
                f"median (the map is scaled to a median of {median:.0f} kPa)")
    line += prior_phrase(record["diagnostics"])
    if "contractility" in record:
        tension = np.load(ctx.store.root / "identify" / "active_tension.npy")
        unit = " kPa" if record["contractility"]["scale"] == "kPa" else " (relative)"
        line += (f"; contractility median {np.median(tension):.3g}{unit} "
                 f"(p05 {np.percentile(tension, 5):.3g}, p95 {np.percentile(tension, 95):.3g})")
    return line


def prior_phrase(diagnostics: dict) -> str:
    """What the identify line says of the stiffness prior (``identify.json`` diagnostics), '' when it had none."""
    prior = diagnostics.get("prior")
    if prior == "tv":
        return f", TV prior (W {diagnostics['prior_weight']:.3g} by the evidence)"
    if prior == "gaussian":
        fallback = diagnostics.get("prior_fallback")
        return ", Gaussian prior" + (f" in place of TV: {fallback}" if fallback else "")
    return ""


# ----------------------------------------------------------------------------- report

def _report_compute(ctx: RunContext, folder: Path) -> dict:
    report = build_report(ctx.store, ctx.sequence, ctx.study_path, ctx.products["mesh"], ctx.products["E"],
                          ctx.products["record"], folder)
    return {k: report["infarct"][k] for k in ("auc", "dice", "ratio")} if report.get("infarct") else {}


def _report_committed(ctx: RunContext) -> None:
    from elastomap.pipeline.export import write_vtu

    # The mesh stage's export gains the modulus; replaced atomically, its fingerprint stays valid.
    write_vtu(ctx.store.root / "mesh" / "mesh.vtu", ctx.products["mesh"], cell_data={"youngs_modulus_kpa": ctx.products["E"]})


def _report_read(ctx: RunContext) -> str:
    report = json.loads((ctx.store.root / "report" / "report.json").read_text())
    scores = report.get("infarct")
    line = ("infarct auc {auc:.3f}, dice {dice:.3f}, ratio {ratio:.2f}".format(**scores) if scores
            else f"{report.get('scores_skipped', 'no infarct mask')}: no scores")
    active = report.get("infarct_contractility")
    if active:
        line += "; contractility auc {auc:.3f}, dice {dice:.3f}, ratio {ratio:.2f}".format(**active)
        line += " (low systolic motion alone: auc {auc:.3f})".format(**report["infarct_systolic_motion"])
    return line


def build_report(store, sequence, study_path, mesh, E, record, folder) -> dict:
    """The report stage's files: stiffness map, overlay, uncertainty and summary pages, report.json.

    Where no infarct scores can be computed (no mask, or an empty one: a healthy control) the report
    has no ``infarct`` entry and ``scores_skipped`` says why.
    """
    # matplotlib and scipy.stats: imported only when a report is drawn, so that a cached rerun stays quick.
    from elastomap.pipeline.figures import write_overlay, write_summary, write_uncertainty
    from elastomap.stages.report import (
        infarct_metrics,
        modulus_summary,
        peak_frame,
        rasterize_elements,
        relative_std_summary,
        skipped_scores_reason,
        true_group_moduli,
        true_ratio,
    )

    shape, spacing, mask = sequence.magnitude.shape[1:], sequence.spacing_mm, sequence.infarct_mask
    stiffness_map = rasterize_elements(mesh.nodes, mesh.elements, E, shape, spacing)
    np.save(folder / "stiffness_map.npy", stiffness_map)
    # The median a relative map was scaled to: the identify stage's own setting.
    reference_kpa = json.loads((store.root / "identify" / "stage.json").read_text())["settings"]["reference_kpa"]
    labels = {"scale": record["scale"], "reference_kpa": reference_kpa}
    report = {"method": record["method"], "n_nodes": mesh.n_nodes, "n_elements": mesh.n_elements,
              "E_kpa": modulus_summary(E), "scale": record["scale"],
              "stages": {name: store.seconds(name) for name in STAGE_NAMES[:-1]},
              "diverged": record["diagnostics"]["diverged"], "reason": record["diagnostics"]["reason"],
              "warnings": list(record.get("data_warnings", []))}
    truth_path = study_path / "truth" / "youngs_modulus.npy"
    truth_map = np.load(truth_path) if truth_path.exists() else None
    skipped = skipped_scores_reason(mask)
    if skipped is None:
        report["infarct"] = infarct_metrics(stiffness_map, mask, spacing)
        if truth_map is not None:
            report["infarct"]["ratio_true"] = true_ratio(truth_map, mask, spacing)
    else:
        report["scores_skipped"] = skipped
    std_map = None
    std_path = store.root / "identify" / "std.npy"
    if std_path.exists():
        std = np.load(std_path)
        std_map = rasterize_elements(mesh.nodes, mesh.elements, std, shape, spacing)
        np.save(folder / "std_map.npy", std_map)
        report["uncertainty"] = relative_std_summary(E, std)
        write_uncertainty(folder / "uncertainty.png", sequence.magnitude[0], spacing, stiffness_map, std_map,
                          summary=report["uncertainty"], infarct_mask=mask, **labels)
    contractility = _report_contractility(store, sequence, study_path, mesh, record, folder, report)
    from elastomap.pipeline.nifti_maps import write_report_niftis  # nibabel: only where the slice has scanner geometry

    report["nifti"] = write_report_niftis(folder, sequence.slice_info, spacing, {
        "stiffness_map": stiffness_map, "std_map": std_map, "contractility_map": contractility.get("contractility_map")})
    (folder / "report.json").write_text(json.dumps(report, indent=2, default=float))
    scores = {"scores": report.get("infarct"), "scores_skipped": skipped}
    write_overlay(folder / "overlay.png", sequence.magnitude[0], spacing, stiffness_map, infarct_mask=mask,
                  nodes=mesh.nodes, triangles=mesh.elements, method=record["method"], **labels, **scores)
    contours = json.loads((store.root / "segment" / "contours.json").read_text())
    displacement = np.load(store.root / "track" / "displacement.npy", mmap_mode="r")
    masks = np.load(store.root / "segment" / "myocardium.npy", mmap_mode="r")
    history = np.load(store.root / "identify" / "history.npy")
    truth_kpa = None if truth_map is None or mask is None else true_group_moduli(truth_map, mask, spacing)
    write_summary(folder / "summary.png", magnitude=sequence.magnitude[0], spacing_mm=spacing,
                  endo_mm=np.array(contours["endo_mm"]), epi_mm=np.array(contours["epi_mm"]),
                  displacement=np.asarray(displacement[peak_frame(displacement, masks[0])]),
                  wall=np.asarray(masks[0]).astype(bool), nodes=mesh.nodes, triangles=mesh.elements,
                  stiffness_map=stiffness_map, infarct_mask=mask, history=history,
                  element_labels=mesh.regions if mask is not None else None, truth_kpa=truth_kpa,
                  title=f"{Path(sequence.source).name}: {record['method'].upper()}, scale {record['scale']}",
                  **labels, **scores, **contractility)
    return report


def _report_contractility(store, sequence, study_path, mesh, record, folder, report) -> dict:
    """The contractility map, its picture and scores (into ``report``) where identify found a systole;
    returns the summary page's contractility arguments ({} when there is none)."""
    if "contractility" not in record:
        if "contractility_skipped" in record:
            report["contractility_skipped"] = record["contractility_skipped"]
        return {}
    from elastomap.pipeline.figures import write_contractility
    from elastomap.stages.report import contractility_metrics, modulus_summary, rasterize_elements, skipped_scores_reason

    shape, spacing, mask = sequence.magnitude.shape[1:], sequence.spacing_mm, sequence.infarct_mask
    tension = np.load(store.root / "identify" / "active_tension.npy")
    scale = record["contractility"]["scale"]
    value_map = rasterize_elements(mesh.nodes, mesh.elements, tension, shape, spacing).astype(np.float32)
    np.save(folder / "contractility_map.npy", value_map)
    report["contractility_scale"] = "kPa" if scale == "kPa" else "relative: scaled so that the wall's median is 1"
    report["contractility"] = modulus_summary(tension)
    std_path = store.root / "identify" / "active_tension_std.npy"
    if std_path.exists():
        # The tension's rms error against the wall's median tension (an infarct's own tension is near 0).
        std = np.load(std_path)
        report["contractility_uncertainty"] = {"median_std": float(np.median(std)),
                                               "median_std_over_wall_median": float(np.median(std) / abs(np.median(tension)))}
    report["pressure"] = record["contractility"]["pressure"]
    report["frames"] = record.get("frames")
    scores = None
    if skipped_scores_reason(mask) is None:
        scores = contractility_metrics(value_map, mask, spacing)
        truth_path = study_path / "truth" / "contractility.npy"
        if truth_path.exists():
            scores["ratio_true"] = contractility_metrics(np.load(truth_path), mask, spacing)["ratio"]
        report["infarct_contractility"] = scores
        report["infarct_systolic_motion"] = systolic_motion_scores(store, mask, spacing, record["frames"]["contractility"])
    write_contractility(folder / "contractility.png", sequence.magnitude[0], spacing, value_map, infarct_mask=mask,
                        nodes=mesh.nodes, triangles=mesh.elements, scale=scale, method=record["contractility"]["method"],
                        scores=scores, scores_skipped=report.get("scores_skipped"))
    return {"contractility_map": value_map, "contractility_scale": scale, "contractility_scores": scores}


def systolic_motion_scores(store, mask, spacing, systole) -> dict:
    """The model-free baseline beside the contractility map: the scores of *low* tracked motion |u| (mm)
    at end-systole in the reference wall (``infarct_metrics`` on -|u|; ratio of the |u| medians), which
    says how much of the infarct the motion alone shows, before any mechanics."""
    from elastomap.stages.report import contractility_metrics

    displacement = np.load(store.root / "track" / "displacement.npy", mmap_mode="r")
    wall = np.load(store.root / "segment" / "myocardium.npy", mmap_mode="r")[0].astype(bool)
    ed, es = systole
    motion = np.hypot(*(np.asarray(displacement[es]) - np.asarray(displacement[ed])))
    return contractility_metrics(np.where(wall, motion, np.nan), mask, spacing)


STAGES = (
    Stage("load", _load_key, lambda ctx: ctx.load_options, _load_compute, _load_read, notes=_load_warnings),
    Stage("segment", _segment_key, _segment_settings, _segment_compute, _segment_read),
    Stage("track", _track_key, lambda ctx: asdict(_track_settings(ctx)), _track_compute, _track_read),
    Stage("mesh", lambda ctx: fingerprint("mesh", ctx.keys["segment"], asdict(_mesh_settings(ctx))),
          lambda ctx: asdict(_mesh_settings(ctx)), _mesh_compute, _mesh_read),
    Stage("sample", lambda ctx: fingerprint("sample", ctx.keys["track"], ctx.keys["mesh"], ctx.settings["truth_motion"]),
          lambda ctx: {"truth_motion": ctx.settings["truth_motion"]}, _sample_compute, _sample_read),
    Stage("identify", lambda ctx: fingerprint("identify", ctx.keys["sample"], ctx.keys["mesh"], _identify_settings(ctx)),
          _identify_settings, _identify_compute, _identify_read),
    Stage("report", lambda ctx: fingerprint("report", ctx.keys["identify"]), lambda ctx: {}, _report_compute, _report_read,
          committed=_report_committed),
)
assert tuple(stage.name for stage in STAGES) == STAGE_NAMES
