"""``elastomap run``: the stages in order, cached, each writing its arrays and a debug picture."""
from __future__ import annotations

import json
import shutil
from dataclasses import asdict
from pathlib import Path

import numpy as np

from elastomap.pipeline.artifacts import ArtifactStore, fingerprint
from elastomap.pipeline.config import RUN_DEFAULTS, STAGE_NAMES, dump_toml, merge_settings
from elastomap.pipeline.load import LOAD_OPTIONS, load_study
from elastomap.pipeline.progress import ProgressBar
from elastomap.stages.fem.mesh import Mesh
from elastomap.stages.segment import SegmentSettings, segment
from elastomap.stages.track import TrackSettings, track_flow, track_velocity, unwrap_velocity
from elastomap.stages.wall_mesh import MeshSettings, WallContours, contours_from_mask, element_angles, label_regions, mesh_wall

IDENTIFY_KEYS = ("method", "reference_kpa", "poisson", "prior_std", "gamma", "process_std", "passes", "bounds",
                 "prior_length_mm", "model_error", "ls_residual")


def study_stamp(path: Path) -> list:
    """Names, sizes and modification times of the study's files (or of the study file): its fingerprint input."""
    if path.is_file():
        return [(path.name, path.stat().st_size, path.stat().st_mtime_ns)]
    return sorted((str(p.relative_to(path)), p.stat().st_size, p.stat().st_mtime_ns) for p in path.rglob("*") if p.is_file())


class Runner:
    """Decides, stage by stage, whether to reuse or recompute, and logs a line per stage."""

    def __init__(self, store: ArtifactStore, settings: dict, log, verbose: bool):
        self.store, self.settings, self.log, self.verbose = store, settings, log, verbose
        self.status: dict = {}
        self.current = "load"
        start = settings.get("from_stage")
        self.first_forced = STAGE_NAMES.index(start) if start else (0 if settings["force"] else len(STAGE_NAMES))

    def needs(self, name: str, key: str) -> bool:
        forced = STAGE_NAMES.index(name) >= self.first_forced
        run = forced or not self.store.is_current(name, key)
        if run and not forced and self.settings.get("from_stage") and self.log is not None:
            # `--from` / `stage` promise to reuse what comes before: say when that cannot be kept.
            reason = "was not computed yet" if not (self.store.root / name).exists() else "is not current for these settings"
            self.log(f"note: {name} {reason}: recomputing it before {self.settings['from_stage']}")
        self.status[name] = "ran" if run else "reused"
        self.current = name
        return run

    def done(self, name: str, summary: str) -> None:
        if self.log is not None:
            # A reused stage took no time now: its old wall time would read as time spent.
            timing = f"{self.store.seconds(name):6.2f} s" if self.status[name] == "ran" else f"{'cached':>8}"
            self.log(f"{name:<8} {self.status[name]:<7} {timing}  {summary}")
            if self.verbose:
                record = json.loads((self.store.root / name / "stage.json").read_text())
                self.log(f"         settings {record['settings']}  fingerprint {record['fingerprint']}")


def run_pipeline(study_path, out, *, log=print, verbose=False, show_progress=False, **settings) -> dict:
    """Run the stages load .. report (``until``), cached; returns {stage: 'ran'|'reused'}.

    ``settings`` are the keys of ``pipeline.config.RUN_DEFAULTS`` (the command line's options);
    the study is read and checked before anything is written to ``out``.
    """
    settings = merge_settings(RUN_DEFAULTS, None, settings)
    until = settings["until"]
    if settings["from_stage"] and STAGE_NAMES.index(settings["from_stage"]) > STAGE_NAMES.index(until):
        raise ValueError(f"--from {settings['from_stage']} comes after --until {until}")
    study_path = Path(study_path)
    check_output_outside(study_path, Path(out))
    load_options = {key: settings[key] for key in LOAD_OPTIONS}
    try:
        sequence = load_study(study_path, **load_options)
    except KeyboardInterrupt:
        raise KeyboardInterrupt("interrupted while reading the study; nothing was written") from None
    if settings["truth_motion"] and not (study_path / "truth" / "displacement.npy").exists():
        raise FileNotFoundError(f"--truth-motion needs {study_path / 'truth' / 'displacement.npy'} (a phantom study)")
    store = ArtifactStore(out)
    (store.root / "run.toml").write_text(dump_toml(settings))
    runner = Runner(store, settings, log, verbose)
    try:
        return run_stages(runner, sequence, study_path, load_options, settings, log=log, show_progress=show_progress)
    except KeyboardInterrupt:
        # Finished stages are on disk (each written atomically); the one in progress left nothing a run trusts.
        raise KeyboardInterrupt(f"interrupted during {runner.current}; the next run resumes there") from None


def check_output_outside(study_path: Path, out: Path) -> None:
    """Refuse an output folder inside the study folder: stage folders must not be written into the input."""
    if study_path.is_dir() and out.resolve().is_relative_to(study_path.resolve()):
        raise ValueError(f"--out {out} is inside the study {study_path}: the run would write its stage folders into "
                         "the input; choose an output folder outside it")


def run_stages(runner: Runner, sequence, study_path: Path, load_options: dict, settings: dict, *, log,
               show_progress: bool) -> dict:
    """The stages load .. ``until`` on a loaded study, each reused when current; {stage: 'ran'|'reused'}."""
    store, until = runner.store, settings["until"]
    stop = STAGE_NAMES.index(until)
    status = runner.status

    # Each key folds in the upstream keys, so a stage is current exactly when everything it
    # depends on is unchanged.
    key_load = fingerprint("load", study_stamp(study_path) if study_path.exists() else str(study_path), load_options)
    if runner.needs("load", key_load):
        with store.stage("load", key_load, load_options) as folder:
            np.save(folder / "magnitude.npy", sequence.magnitude)
            if sequence.velocity is not None:
                np.save(folder / "velocity.npy", sequence.velocity)
            info = {"spacing_mm": sequence.spacing_mm, "frame_times_s": sequence.times.tolist(),
                    "pressure_kpa": None if sequence.pressure_kpa is None else sequence.pressure_kpa.tolist(),
                    "source": sequence.source, "slice": sequence.slice_info, "frames": len(sequence.times),
                    "velocity": sequence.velocity is not None, "warnings": list(sequence.warnings)}
            (folder / "study.json").write_text(json.dumps(info, indent=2))
            from elastomap.pipeline.stage_figures import debug_load  # matplotlib: only when a stage is computed

            debug_load(folder / "load.png", sequence)
            folder.summary = {"frames": len(sequence.times), "pressure": sequence.pressure_kpa is not None}
    chosen = sequence.slice_info
    runner.done("load", f"{len(sequence.times)} frames {sequence.magnitude.shape[1:]}, "
                f"velocity {'yes' if sequence.velocity is not None else 'no'}, "
                f"pressure {'yes' if sequence.pressure_kpa is not None else 'no'}"
                + (f", slice {chosen['index']} (0-based, of 0..{chosen['count'] - 1})" if chosen else ""))
    if log is not None:
        for warning in sequence.warnings:
            log(f"warning: {warning}")
    if stop < 1:
        return status

    use_mask = settings["use_mask"]
    seg_settings = SegmentSettings()
    lv_center = settings["lv_center"]
    key_seg = fingerprint("segment", key_load, asdict(seg_settings), use_mask, lv_center)
    if runner.needs("segment", key_seg):
        with store.stage("segment", key_seg, {**asdict(seg_settings), "use_mask": use_mask, "lv_center": lv_center}) as folder:
            result = segment(sequence.magnitude, seg_settings, spacing_mm=sequence.spacing_mm[1], lv_center=lv_center)
            if result.filled and log is not None:
                frames = ", ".join(map(str, result.filled))
                log(f"warning: segment: no ring of their own in frame(s) {frames} "
                    f"({next(iter(result.filled.values()))}); their contours are interpolated from the neighbouring frames")
            if result.thick_wall and log is not None:
                log("segment: little but background around the bright region at the LV centre: read as a cavity "
                    "inside a thick (hypertrophic) wall; if the wall is not thick, check segment/segment.png")
            masks = result.myocardium
            if use_mask:
                if sequence.myocardium_mask is None:
                    raise FileNotFoundError("--use-mask needs myocardium_mask.png in the study folder")
                masks = masks.copy()
                masks[0] = sequence.myocardium_mask
            contours = contours_from_mask(masks[0], sequence.spacing_mm)
            np.save(folder / "myocardium.npy", masks.astype(np.uint8))
            px = lambda poly: (poly / np.array([sequence.spacing_mm[1], sequence.spacing_mm[0]])).tolist()  # noqa: E731
            (folder / "contours.json").write_text(json.dumps({
                "endo_mm": contours.endo.tolist(), "epi_mm": contours.epi.tolist(),
                "endo_px": px(contours.endo), "epi_px": px(contours.epi)}))
            from elastomap.pipeline.stage_figures import debug_segment  # matplotlib: only when a stage is computed

            debug_segment(folder / "segment.png", sequence, masks, contours)
            folder.summary = {"wall_px": int(masks[0].sum()), "interpolated_frames": list(result.filled),
                              "thick_wall_reading": result.thick_wall}
    masks = np.load(store.root / "segment" / "myocardium.npy").astype(bool)
    runner.done("segment", f"wall {masks[0].sum()} px at the reference frame")
    if stop < 2:
        return status

    tracker = settings["tracker"]
    if tracker == "auto":
        tracker = "velocity" if sequence.velocity is not None else "flow"
        if sequence.velocity is None and log is not None:
            log("note: the study has no velocity maps (magnitude only): tracking with --tracker flow")
    track_settings = TrackSettings(tracker=tracker)
    key_track = fingerprint("track", key_seg, asdict(track_settings))
    if runner.needs("track", key_track):
        with store.stage("track", key_track, asdict(track_settings)) as folder:
            bar = ProgressBar(f"track ({tracker})", enabled=show_progress)
            tracked = track_sequence(sequence, masks, track_settings, progress=bar)
            bar.close()
            np.save(folder / "displacement.npy", tracked.displacement)
            np.save(folder / "velocity.npy", tracked.velocity)
            from elastomap.pipeline.stage_figures import debug_track  # matplotlib: only when a stage is computed

            debug_track(folder / "track.png", sequence, masks, tracked.displacement)
            folder.summary = {"peak_mm": float(np.hypot(*tracked.displacement[:, :, masks[0]].transpose(1, 0, 2)).max())}
    displacement = np.load(store.root / "track" / "displacement.npy")
    peak = np.hypot(displacement[:, 0], displacement[:, 1]).max()
    runner.done("track", f"peak displacement {peak:.2f} mm")
    if stop < 3:
        return status

    mesh_settings = MeshSettings(settings["element_size_mm"], settings["element_order"])
    key_mesh = fingerprint("mesh", key_seg, asdict(mesh_settings))
    if runner.needs("mesh", key_mesh):
        with store.stage("mesh", key_mesh, asdict(mesh_settings)) as folder:
            contour_data = json.loads((store.root / "segment" / "contours.json").read_text())
            contours = WallContours(np.array(contour_data["endo_mm"]), np.array(contour_data["epi_mm"]))
            mesh = mesh_wall(contours, mesh_settings)
            if sequence.infarct_mask is not None:
                mesh = label_regions(mesh, sequence.infarct_mask, sequence.spacing_mm)
            np.savez(folder / "mesh.npz", nodes=mesh.nodes, triangles=mesh.elements, endo=mesh.boundary["endo"],
                     epi=mesh.boundary["epi"], regions=mesh.regions)
            from elastomap.pipeline.export import write_vtu  # meshio: only when a mesh is written

            write_vtu(folder / "mesh.vtu", mesh)
            from elastomap.pipeline.stage_figures import debug_mesh  # matplotlib: only when a stage is computed

            debug_mesh(folder / "mesh.png", sequence, mesh)
            folder.summary = {"nodes": mesh.n_nodes, "elements": mesh.n_elements,
                              "min_angle_deg": float(element_angles(mesh).min())}
    mesh = load_mesh(store.root / "mesh" / "mesh.npz")
    runner.done("mesh", f"{mesh.n_nodes} nodes, {mesh.n_elements} elements")
    if stop < 4:
        return status

    truth_motion = settings["truth_motion"]
    key_sample = fingerprint("sample", key_track, key_mesh, truth_motion)
    if runner.needs("sample", key_sample):
        with store.stage("sample", key_sample, {"truth_motion": truth_motion}) as folder:
            from elastomap.stages.sample import sample_kinematics

            if truth_motion:
                # Debug path: the phantom's true Lagrangian motion in place of the tracked one.
                field = np.load(study_path / "truth" / "displacement.npy").astype(np.float64)
                wall0 = np.load(study_path / "truth" / "myocardium_mask.npy")[0]
                velocity = np.gradient(field, sequence.times, axis=0)
                U, Udot = sample_kinematics(mesh.nodes, field, velocity, wall0, sequence.spacing_mm)
            else:
                velocity = np.load(store.root / "track" / "velocity.npy")
                U, Udot = sample_kinematics(mesh.nodes, displacement, velocity, masks[0], sequence.spacing_mm)
            np.savez(folder / "kinematics.npz", U=U, Udot=Udot)
            from elastomap.pipeline.stage_figures import debug_sample  # matplotlib: only when a stage is computed

            debug_sample(folder / "sample.png", sequence, mesh.nodes, mesh.elements, U)
            folder.summary = {"peak_nodal_mm": float(np.abs(U).max())}
    U = np.load(store.root / "sample" / "kinematics.npz")["U"]
    runner.done("sample", f"peak nodal displacement {np.abs(U).max():.2f} mm"
                + (" (truth motion)" if truth_motion else ""))
    if stop < 5:
        return status

    identify_settings = {key: settings[key] for key in IDENTIFY_KEYS}
    key_identify = fingerprint("identify", key_sample, key_mesh, identify_settings)
    if runner.needs("identify", key_identify):
        with store.stage("identify", key_identify, identify_settings) as folder:
            from elastomap.stages.identify.wall import data_warnings, identify_wall  # scipy.linalg: only when identifying

            bar = ProgressBar(f"identify ({settings['method']})", enabled=show_progress)
            outcome = identify_wall(mesh, U, sequence.pressure_kpa, identify_settings, progress=bar)
            bar.close()
            if outcome.warning and log is not None:
                log(f"warning: {outcome.warning}")
            result = outcome.result
            np.save(folder / "youngs_modulus.npy", outcome.E)
            np.save(folder / "history.npy", outcome.history)
            if result.std is not None:
                np.save(folder / "std.npy", outcome.scale_factor * result.std)
            record = {"method": result.method, "settings": result.settings, "diagnostics": result.diagnostics,
                      "scale": outcome.scale, "warning": outcome.warning, "scale_factor": outcome.scale_factor,
                      "data_warnings": data_warnings(U, min(sequence.spacing_mm))}
            (folder / "identify.json").write_text(json.dumps(record, indent=2, default=float))
            from elastomap.pipeline.stage_figures import debug_identify  # matplotlib: only when a stage is computed

            debug_identify(folder / "identify.png", mesh, outcome)
            folder.summary = {"median_kpa": float(np.median(outcome.E)), "scale": outcome.scale,
                              "diverged": bool(result.diagnostics["diverged"])}
    E = np.load(store.root / "identify" / "youngs_modulus.npy")
    record = json.loads((store.root / "identify" / "identify.json").read_text())
    if log is not None:
        for warning in record.get("data_warnings", []):
            log(f"warning: {warning}")
    if record["diagnostics"]["diverged"] and log is not None:
        log(f"warning: {record['method']} diverged: {record['diagnostics']['reason']}")
    median, p05, p95 = np.median(E), np.percentile(E, 5), np.percentile(E, 95)
    runner.done("identify", f"{record['method']}: E median {median:.1f} kPa (p05 {p05:.1f}, p95 {p95:.1f}), scale absolute"
                if record["scale"] == "absolute" else
                f"{record['method']}: relative stiffness, p05 {p05 / median:.2f} and p95 {p95 / median:.2f} of the median "
                f"(the map is scaled to a median of {median:.0f} kPa)")
    if stop < 6:
        return status

    key_report = fingerprint("report", key_identify)
    if runner.needs("report", key_report):
        with store.stage("report", key_report, {}) as folder:
            report = build_report(store, sequence, study_path, mesh, E, record, folder)
            folder.summary = {k: report["infarct"][k] for k in ("auc", "dice", "ratio")} if report.get("infarct") else {}
        from elastomap.pipeline.export import write_vtu

        # The mesh stage's export gains the modulus; replaced atomically, its fingerprint stays valid.
        write_vtu(store.root / "mesh" / "mesh.vtu", mesh, cell_data={"youngs_modulus_kpa": E})
    report = json.loads((store.root / "report" / "report.json").read_text())
    scores = report.get("infarct")
    runner.done("report", "infarct auc {auc:.3f}, dice {dice:.3f}, ratio {ratio:.2f}".format(**scores) if scores
                else f"{report.get('scores_skipped', 'no infarct mask')}: no scores")
    return status


def run_stage(name: str, source, out, *, log=print, verbose=False, show_progress=False, **settings) -> dict:
    """One stage on the artifacts of the run in ``source``, written to ``out``.

    The stages before ``name`` are copied from ``source`` (and reused when still current);
    ``name`` is recomputed with ``settings`` and the run stops after it.
    """
    source, out = Path(source), Path(out)
    study_json = source / "load" / "study.json"
    missing = [stage for stage in STAGE_NAMES[: STAGE_NAMES.index(name)] if not (source / stage / "stage.json").exists()]
    if missing or not study_json.exists():
        before = STAGE_NAMES[STAGE_NAMES.index(name) - 1] if name != "load" else "load"
        raise FileNotFoundError(f"{source} lacks the stage(s) {', '.join(missing or ['load'])} that {name} needs: "
                                f"run `elastomap run STUDY --out {source} --until {before}` first")
    if source.resolve() != out.resolve():
        out.mkdir(parents=True, exist_ok=True)
        for stage in STAGE_NAMES[: STAGE_NAMES.index(name)]:
            if (source / stage / "stage.json").exists():
                shutil.copytree(source / stage, out / stage, dirs_exist_ok=True)
    study = json.loads(study_json.read_text())["source"]
    # The slice, series, ... the earlier run read, unless given again: else the load stage would read another.
    loaded = json.loads((source / "load" / "stage.json").read_text()).get("settings", {})
    settings = {**settings, **{key: loaded.get(key) for key in LOAD_OPTIONS if settings.get(key) is None}}
    return run_pipeline(study, out, log=log, verbose=verbose, show_progress=show_progress,
                        **{**settings, "from_stage": name, "until": name, "force": False})


def track_sequence(sequence, masks, track_settings, *, progress=None):
    """The chosen tracker on the study's frames, after unwrapping phase-encoded velocity."""
    dt = float(sequence.times[1] - sequence.times[0])
    velocity = sequence.velocity
    if velocity is not None and sequence.venc_mm_s is not None:
        velocity = unwrap_velocity(velocity, masks, sequence.venc_mm_s)
    if track_settings.tracker == "flow":
        return track_flow(sequence.magnitude, masks, dt, sequence.spacing_mm, progress=progress)
    if sequence.velocity is None:
        raise ValueError(f"the {track_settings.tracker} tracker needs phase-contrast velocity frames "
                         "(velocity_x/, velocity_y/); use --tracker flow for magnitude-only studies")
    if track_settings.tracker == "velocity":
        return track_velocity(velocity, masks, dt, sequence.spacing_mm, track_settings, progress=progress)
    from elastomap.stages.track_fused import track_fused

    return track_fused(sequence.magnitude, velocity, masks, dt, sequence.spacing_mm)


def load_mesh(path: Path) -> Mesh:
    data = np.load(path)
    return Mesh(data["nodes"], data["triangles"], {"endo": data["endo"], "epi": data["epi"]}, data["regions"],
                ("remote", "infarct"))


def peak_frame(displacement, wall) -> int:
    """The frame whose mean displacement magnitude over the reference wall is largest."""
    wall = np.asarray(wall).astype(bool)
    return int(np.argmax([np.hypot(d[0][wall], d[1][wall]).mean() for d in displacement]))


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
    std_path = store.root / "identify" / "std.npy"
    if std_path.exists():
        std = np.load(std_path)
        std_map = rasterize_elements(mesh.nodes, mesh.elements, std, shape, spacing)
        np.save(folder / "std_map.npy", std_map)
        report["uncertainty"] = relative_std_summary(E, std)
        write_uncertainty(folder / "uncertainty.png", sequence.magnitude[0], spacing, stiffness_map, std_map,
                          summary=report["uncertainty"], infarct_mask=mask, **labels)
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
                  **labels, **scores)
    return report
