"""``elastomap run``: the stages in order, cached, each writing its arrays and a debug picture."""
from __future__ import annotations

import json
from dataclasses import asdict
from pathlib import Path

import numpy as np

from pipeline.artifacts import ArtifactStore, fingerprint
from pipeline.export import write_vtu
from pipeline.study import load_study
from stages.fem.mesh import Mesh
from stages.mesh import MeshSettings, WallContours, contours_from_mask, label_regions, mesh_wall
from stages.sample import sample_kinematics
from stages.segment import SegmentSettings, segment
from stages.track import TrackSettings, track_flow, track_velocity, unwrap_velocity

STAGES = ("load", "segment", "track", "mesh", "sample")


def study_stamp(path: Path) -> list:
    """Names, sizes and modification times of the study's files: its fingerprint input."""
    return sorted((str(p.relative_to(path)), p.stat().st_size, p.stat().st_mtime_ns) for p in path.rglob("*") if p.is_file())


def run_pipeline(study_path, out, *, until="mesh", force=False, use_mask=False, tracker="velocity",
                 element_size_mm=3.0, element_order=1, log=print) -> dict:
    """Run load -> segment -> track -> mesh up to ``until``; returns {stage: 'ran'|'reused'}."""
    if until not in STAGES:
        raise ValueError(f"--until must be one of {STAGES}, got {until!r}")
    study_path = Path(study_path)
    store = ArtifactStore(out)
    status = {}
    stop = STAGES.index(until)

    # Each key folds in the upstream keys, so a stage is current exactly when everything it
    # depends on is unchanged.
    key_load = fingerprint("load", study_stamp(study_path) if study_path.is_dir() else str(study_path))
    sequence = load_study(study_path)
    if force or not store.is_current("load", key_load):
        with store.stage("load", key_load, {}) as folder:
            np.save(folder / "magnitude.npy", sequence.magnitude)
            if sequence.velocity is not None:
                np.save(folder / "velocity.npy", sequence.velocity)
            info = {"spacing_mm": sequence.spacing_mm, "frame_times_s": sequence.times.tolist(),
                    "pressure_kpa": None if sequence.pressure_kpa is None else sequence.pressure_kpa.tolist(),
                    "source": sequence.source, "slice": None, "frames": len(sequence.times),
                    "velocity": sequence.velocity is not None}
            (folder / "study.json").write_text(json.dumps(info, indent=2))
            debug_load(folder / "load.png", sequence)
        status["load"] = "ran"
    else:
        status["load"] = "reused"
    log_stage(log, "load", status, store, f"{len(sequence.times)} frames {sequence.magnitude.shape[1:]}, "
              f"velocity {'yes' if sequence.velocity is not None else 'no'}")
    if stop < 1:
        return status

    seg_settings = SegmentSettings()
    key_seg = fingerprint("segment", key_load, asdict(seg_settings), use_mask)
    if force or not store.is_current("segment", key_seg):
        result = segment(sequence.magnitude, seg_settings, spacing_mm=sequence.spacing_mm[1])
        masks = result.myocardium
        if use_mask:
            if sequence.myocardium_mask is None:
                raise FileNotFoundError("--use-mask needs myocardium_mask.png in the study folder")
            masks = masks.copy()
            masks[0] = sequence.myocardium_mask
        contours = contours_from_mask(masks[0], sequence.spacing_mm)
        with store.stage("segment", key_seg, {**asdict(seg_settings), "use_mask": use_mask}) as folder:
            np.save(folder / "myocardium.npy", masks.astype(np.uint8))
            px = lambda poly: (poly / np.array([sequence.spacing_mm[1], sequence.spacing_mm[0]])).tolist()  # noqa: E731
            (folder / "contours.json").write_text(json.dumps({
                "endo_mm": contours.endo.tolist(), "epi_mm": contours.epi.tolist(),
                "endo_px": px(contours.endo), "epi_px": px(contours.epi)}))
            debug_segment(folder / "segment.png", sequence, masks, contours)
        status["segment"] = "ran"
    else:
        status["segment"] = "reused"
    masks = np.load(store.root / "segment" / "myocardium.npy").astype(bool)
    log_stage(log, "segment", status, store, f"wall {masks[0].sum()} px at the reference frame")
    if stop < 2:
        return status

    track_settings = TrackSettings(tracker=tracker)
    key_track = fingerprint("track", key_seg, asdict(track_settings))
    if force or not store.is_current("track", key_track):
        dt = float(sequence.times[1] - sequence.times[0])
        velocity = sequence.velocity
        if velocity is not None and sequence.venc_mm_s is not None:
            velocity = unwrap_velocity(velocity, masks, sequence.venc_mm_s)
        if tracker == "velocity":
            if sequence.velocity is None:
                raise ValueError("the velocity tracker needs phase-contrast velocity frames (velocity_x/, velocity_y/); "
                                 "use --tracker flow for magnitude-only studies")
            tracked = track_velocity(velocity, masks, dt, sequence.spacing_mm, track_settings)
        elif tracker == "flow":
            tracked = track_flow(sequence.magnitude, masks, dt, sequence.spacing_mm)
        else:
            if sequence.velocity is None:
                raise ValueError("the fused tracker needs phase-contrast velocity frames; use --tracker flow")
            from stages.track_fused import track_fused

            tracked = track_fused(sequence.magnitude, velocity, masks, dt, sequence.spacing_mm)
        with store.stage("track", key_track, asdict(track_settings)) as folder:
            np.save(folder / "displacement.npy", tracked.displacement)
            np.save(folder / "velocity.npy", tracked.velocity)
            debug_track(folder / "track.png", sequence, masks, tracked.displacement)
        status["track"] = "ran"
    else:
        status["track"] = "reused"
    displacement = np.load(store.root / "track" / "displacement.npy")
    peak = np.hypot(displacement[:, 0], displacement[:, 1]).max()
    log_stage(log, "track", status, store, f"peak displacement {peak:.2f} mm")
    if stop < 3:
        return status

    mesh_settings = MeshSettings(element_size_mm, element_order)
    key_mesh = fingerprint("mesh", key_seg, asdict(mesh_settings))
    if force or not store.is_current("mesh", key_mesh):
        contour_data = json.loads((store.root / "segment" / "contours.json").read_text())
        contours = WallContours(np.array(contour_data["endo_mm"]), np.array(contour_data["epi_mm"]))
        mesh = mesh_wall(contours, mesh_settings)
        if sequence.infarct_mask is not None:
            mesh = label_regions(mesh, sequence.infarct_mask, sequence.spacing_mm)
        with store.stage("mesh", key_mesh, asdict(mesh_settings)) as folder:
            np.savez(folder / "mesh.npz", nodes=mesh.nodes, triangles=mesh.elements, endo=mesh.boundary["endo"],
                     epi=mesh.boundary["epi"], regions=mesh.regions)
            write_vtu(folder / "mesh.vtu", mesh)
            debug_mesh(folder / "mesh.png", sequence, mesh)
        status["mesh"] = "ran"
    else:
        status["mesh"] = "reused"
    data = np.load(store.root / "mesh" / "mesh.npz")
    log_stage(log, "mesh", status, store, f"{len(data['nodes'])} nodes, {len(data['triangles'])} elements")
    if stop < 4:
        return status

    key_sample = fingerprint("sample", key_track, key_mesh)
    if force or not store.is_current("sample", key_sample):
        velocity = np.load(store.root / "track" / "velocity.npy")
        U, Udot = sample_kinematics(data["nodes"], displacement, velocity, masks[0], sequence.spacing_mm)
        with store.stage("sample", key_sample, {}) as folder:
            np.savez(folder / "kinematics.npz", U=U, Udot=Udot)
            debug_sample(folder / "sample.png", sequence, data["nodes"], data["triangles"], U)
        status["sample"] = "ran"
    else:
        status["sample"] = "reused"
    U = np.load(store.root / "sample" / "kinematics.npz")["U"]
    log_stage(log, "sample", status, store, f"peak nodal displacement {np.abs(U).max():.2f} mm")
    return status


def log_stage(log, name, status, store, summary):
    if log is not None:
        log(f"{name:<8} {status[name]:<7} {store.seconds(name):6.2f} s  {summary}")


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
