"""``elastomap run``: the stages in order, cached, each writing its arrays and a debug picture."""
from __future__ import annotations

import json
import shutil
from dataclasses import asdict
from pathlib import Path

import numpy as np

from pipeline.artifacts import ArtifactStore, fingerprint
from pipeline.config import RUN_DEFAULTS, dump_toml, merge_settings
from pipeline.export import write_vtu
from pipeline.figures import write_overlay, write_summary, write_uncertainty
from pipeline.progress import ProgressBar
from pipeline.study import LOAD_OPTIONS, load_study
from stages.fem.mesh import Mesh
from stages.identify.wall import identify_wall
from stages.mesh import MeshSettings, WallContours, contours_from_mask, element_angles, label_regions, mesh_wall
from stages.report import infarct_metrics, modulus_summary, rasterize_elements, true_ratio
from stages.sample import sample_kinematics
from stages.segment import SegmentSettings, segment
from stages.track import TrackSettings, track_flow, track_velocity, unwrap_velocity

STAGES = ("load", "segment", "track", "mesh", "sample", "identify", "report")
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
        start = settings.get("from_stage")
        self.first_forced = STAGES.index(start) if start else (0 if settings["force"] else len(STAGES))

    def needs(self, name: str, key: str) -> bool:
        forced = STAGES.index(name) >= self.first_forced
        run = forced or not self.store.is_current(name, key)
        self.status[name] = "ran" if run else "reused"
        return run

    def done(self, name: str, summary: str) -> None:
        if self.log is not None:
            self.log(f"{name:<8} {self.status[name]:<7} {self.store.seconds(name):6.2f} s  {summary}")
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
    if settings["from_stage"] and STAGES.index(settings["from_stage"]) > STAGES.index(until):
        raise ValueError(f"--from {settings['from_stage']} comes after --until {until}")
    study_path = Path(study_path)
    load_options = {key: settings[key] for key in LOAD_OPTIONS}
    sequence = load_study(study_path, **load_options)
    if settings["truth_motion"] and not (study_path / "truth" / "displacement.npy").exists():
        raise FileNotFoundError(f"--truth-motion needs {study_path / 'truth' / 'displacement.npy'} (a phantom study)")
    store = ArtifactStore(out)
    (store.root / "run.toml").write_text(dump_toml(settings))
    runner = Runner(store, settings, log, verbose)
    stop = STAGES.index(until)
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
            debug_load(folder / "load.png", sequence)
            folder.summary = {"frames": len(sequence.times), "pressure": sequence.pressure_kpa is not None}
    chosen = sequence.slice_info
    runner.done("load", f"{len(sequence.times)} frames {sequence.magnitude.shape[1:]}, "
                f"velocity {'yes' if sequence.velocity is not None else 'no'}, "
                f"pressure {'yes' if sequence.pressure_kpa is not None else 'no'}"
                + (f", slice {chosen['index']} of {chosen['count']}" if chosen else ""))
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
            write_vtu(folder / "mesh.vtu", mesh)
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
                      "scale": outcome.scale, "warning": outcome.warning, "scale_factor": outcome.scale_factor}
            (folder / "identify.json").write_text(json.dumps(record, indent=2, default=float))
            debug_identify(folder / "identify.png", mesh, outcome)
            folder.summary = {"median_kpa": float(np.median(outcome.E)), "scale": outcome.scale,
                              "diverged": bool(result.diagnostics["diverged"])}
    E = np.load(store.root / "identify" / "youngs_modulus.npy")
    record = json.loads((store.root / "identify" / "identify.json").read_text())
    if record["diagnostics"]["diverged"] and log is not None:
        log(f"warning: {record['method']} diverged: {record['diagnostics']['reason']}")
    runner.done("identify", f"{record['method']}: E median {np.median(E):.1f} kPa "
                f"(p05 {np.percentile(E, 5):.1f}, p95 {np.percentile(E, 95):.1f}), scale {record['scale']}")
    if stop < 6:
        return status

    key_report = fingerprint("report", key_identify)
    if runner.needs("report", key_report):
        with store.stage("report", key_report, {}) as folder:
            report = build_report(store, sequence, study_path, mesh, E, record, folder)
            folder.summary = {k: report["infarct"][k] for k in ("auc", "dice", "ratio")} if "infarct" in report else {}
        # The mesh stage's export gains the modulus; replaced atomically, its fingerprint stays valid.
        write_vtu(store.root / "mesh" / "mesh.vtu", mesh, cell_data={"youngs_modulus_kpa": E})
    report = json.loads((store.root / "report" / "report.json").read_text())
    scores = report.get("infarct")
    runner.done("report", "infarct auc {auc:.3f}, dice {dice:.3f}, ratio {ratio:.2f}".format(**scores) if scores
                else "no infarct mask: no scores")
    return status


def run_stage(name: str, source, out, *, log=print, verbose=False, show_progress=False, **settings) -> dict:
    """One stage on the artifacts of the run in ``source``, written to ``out``.

    The stages before ``name`` are copied from ``source`` (and reused when still current);
    ``name`` is recomputed with ``settings`` and the run stops after it.
    """
    source, out = Path(source), Path(out)
    study_json = source / "load" / "study.json"
    if not study_json.exists():
        raise FileNotFoundError(f"{source} holds no completed load stage ({study_json} is missing): "
                                "run `elastomap run STUDY --out {source}` first")
    if source.resolve() != out.resolve():
        out.mkdir(parents=True, exist_ok=True)
        for stage in STAGES[: STAGES.index(name)]:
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
    from stages.track_fused import track_fused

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
    """The report stage's files: stiffness map, overlay, summary page and report.json."""
    shape = sequence.magnitude.shape[1:]
    stiffness_map = rasterize_elements(mesh.nodes, mesh.elements, E, shape, sequence.spacing_mm)
    np.save(folder / "stiffness_map.npy", stiffness_map)
    report = {"method": record["method"], "n_nodes": mesh.n_nodes, "n_elements": mesh.n_elements,
              "E_kpa": modulus_summary(E), "scale": record["scale"],
              "stages": {name: store.seconds(name) for name in STAGES[:-1]},
              "diverged": record["diagnostics"]["diverged"], "reason": record["diagnostics"]["reason"]}
    if sequence.infarct_mask is not None:
        report["infarct"] = infarct_metrics(stiffness_map, sequence.infarct_mask, sequence.spacing_mm)
        truth_map = study_path / "truth" / "youngs_modulus.npy"
        if truth_map.exists():
            report["infarct"]["ratio_true"] = true_ratio(np.load(truth_map), sequence.infarct_mask, sequence.spacing_mm)
    (folder / "report.json").write_text(json.dumps(report, indent=2, default=float))
    std_path = store.root / "identify" / "std.npy"
    if std_path.exists():
        std_map = rasterize_elements(mesh.nodes, mesh.elements, np.load(std_path), shape, sequence.spacing_mm)
        np.save(folder / "std_map.npy", std_map)
        write_uncertainty(folder / "uncertainty.png", sequence.magnitude[0], sequence.spacing_mm, stiffness_map, std_map)
        relative = np.load(std_path) / E
        report["uncertainty"] = {"median_relative_std": float(np.median(relative)),
                                 "poorly_identified_fraction": float(np.mean(relative > 0.5))}
        (folder / "report.json").write_text(json.dumps(report, indent=2, default=float))
    write_overlay(folder / "overlay.png", sequence.magnitude[0], sequence.spacing_mm, stiffness_map,
                  infarct_mask=sequence.infarct_mask, nodes=mesh.nodes, triangles=mesh.elements, scale=record["scale"])
    contours = json.loads((store.root / "segment" / "contours.json").read_text())
    displacement = np.load(store.root / "track" / "displacement.npy", mmap_mode="r")
    masks = np.load(store.root / "segment" / "myocardium.npy", mmap_mode="r")
    history = np.load(store.root / "identify" / "history.npy")
    write_summary(folder / "summary.png", magnitude=sequence.magnitude[0], spacing_mm=sequence.spacing_mm,
                  endo_mm=np.array(contours["endo_mm"]), epi_mm=np.array(contours["epi_mm"]),
                  displacement=np.asarray(displacement[peak_frame(displacement, masks[0])]), wall=np.asarray(masks[0]).astype(bool), nodes=mesh.nodes,
                  triangles=mesh.elements, stiffness_map=stiffness_map, infarct_mask=sequence.infarct_mask,
                  history=history, element_labels=mesh.regions if sequence.infarct_mask is not None else None,
                  title=f"{Path(sequence.source).name}: {record['method'].upper()}, scale {record['scale']}")
    return report


def _figure(n=1, size=(5, 5)):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, n, figsize=(size[0] * n, size[1]))
    return plt, fig, np.atleast_1d(axes)


def _extent(sequence):
    H, W = sequence.magnitude.shape[1:]
    r, c = sequence.spacing_mm
    return [-0.5 * c, (W - 0.5) * c, (H - 0.5) * r, -0.5 * r]


def debug_load(path, sequence):
    plt, fig, axes = _figure(3)
    T = len(sequence.magnitude)
    for ax, t in zip(axes, (0, T // 2, T - 1)):
        ax.imshow(sequence.magnitude[t], cmap="gray", extent=_extent(sequence))
        ax.set(title=f"magnitude frame {t}", xlabel="x (mm)", ylabel="y (mm)")
    fig.tight_layout()
    fig.savefig(path, dpi=80)
    plt.close(fig)


def debug_segment(path, sequence, masks, contours):
    plt, fig, axes = _figure(2)
    axes[0].imshow(sequence.magnitude[0], cmap="gray", extent=_extent(sequence))
    for poly, color in ((contours.endo, "r"), (contours.epi, "g")):
        closed = np.vstack([poly, poly[:1]])
        axes[0].plot(closed[:, 0], closed[:, 1], color, lw=1)
    axes[0].set_title("reference frame: endo (red), epi (green)")
    axes[1].imshow(masks.mean(axis=0), cmap="viridis", extent=_extent(sequence))
    axes[1].set_title("wall mask, fraction of frames")
    fig.tight_layout()
    fig.savefig(path, dpi=80)
    plt.close(fig)


def debug_track(path, sequence, masks, displacement):
    plt, fig, axes = _figure(1, (6, 6))
    t = len(displacement) - 1
    r, c = sequence.spacing_mm
    rows, cols = np.nonzero(masks[0])
    keep = (rows % 3 == 0) & (cols % 3 == 0)
    axes[0].imshow(sequence.magnitude[0], cmap="gray", extent=_extent(sequence))
    axes[0].quiver(cols[keep] * c, rows[keep] * r, displacement[t, 0, rows[keep], cols[keep]],
                   displacement[t, 1, rows[keep], cols[keep]], color="y", angles="xy", scale_units="xy", scale=0.25)
    axes[0].set_title(f"displacement frame {t} (arrows x4)")
    fig.tight_layout()
    fig.savefig(path, dpi=80)
    plt.close(fig)


def debug_sample(path, sequence, nodes, triangles, U):
    plt, fig, axes = _figure(1, (6, 6))
    u = U[-1].reshape(-1, 2)
    axes[0].imshow(sequence.magnitude[-1], cmap="gray", extent=_extent(sequence))
    axes[0].triplot(nodes[:, 0], nodes[:, 1], triangles[:, :3], color="c", lw=0.3)
    axes[0].triplot(nodes[:, 0] + u[:, 0], nodes[:, 1] + u[:, 1], triangles[:, :3], color="y", lw=0.4)
    axes[0].set_title("mesh: reference (cyan), moved by U, last frame (yellow)", fontsize=10)
    fig.tight_layout()
    fig.savefig(path, dpi=80)
    plt.close(fig)


def debug_identify(path, mesh: Mesh, outcome):
    plt, fig, axes = _figure(2, (6, 5))
    art = axes[0].tripcolor(mesh.nodes[:, 0], mesh.nodes[:, 1], mesh.elements[:, :3], facecolors=outcome.E,
                            cmap="inferno")
    axes[0].set(aspect="equal", title=f"{outcome.result.method.upper()}: E per element ({outcome.scale})",
                xlabel="x (mm)", ylabel="y (mm)")
    axes[0].invert_yaxis()
    fig.colorbar(art, ax=axes[0], label="E (kPa)")
    history = outcome.history
    if len(history):
        steps = np.arange(1, len(history) + 1)
        if np.any(mesh.regions == 1):
            for label, name, color in ((1, "infarct", "r"), (0, "remote", "b")):
                axes[1].plot(steps, np.median(history[:, mesh.regions == label], axis=1), color, label=f"{name} median")
        else:
            axes[1].plot(steps, np.median(history, axis=1), "k", label="median")
        axes[1].fill_between(steps, *np.percentile(history, [5, 95], axis=1), color="0.85", label="5-95 %")
        axes[1].legend()
    axes[1].set(title="convergence", xlabel="update (frame x pass)", ylabel="E (kPa)")
    fig.tight_layout()
    fig.savefig(path, dpi=80)
    plt.close(fig)


def debug_mesh(path, sequence, mesh: Mesh):
    plt, fig, axes = _figure(1, (6, 6))
    axes[0].imshow(sequence.magnitude[0], cmap="gray", extent=_extent(sequence))
    axes[0].triplot(mesh.nodes[:, 0], mesh.nodes[:, 1], mesh.elements[:, :3], color="c", lw=0.4)
    if np.any(mesh.regions == 1):
        c = mesh.centroids()[mesh.regions == 1]
        axes[0].plot(c[:, 0], c[:, 1], "r.", ms=2)
    axes[0].set_title(f"mesh: {mesh.n_elements} elements (infarct labels red)")
    fig.tight_layout()
    fig.savefig(path, dpi=80)
    plt.close(fig)
