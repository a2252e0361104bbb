"""``elastomap phantom OUT``: render a synthetic study folder (SPEC sections 4 and 7)."""
from __future__ import annotations

import json
import shutil
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path

import imageio.v3 as iio
import numpy as np

from elastomap.pipeline.artifacts import make_folder
from elastomap.stages.phantom.anatomy import CYCLE_DURATION_S, CYCLE_FRAMES
from elastomap.stages.phantom.physics import (
    DENSITY_KG_MM3,
    ENDO_RADIUS_MM,
    EPI_RADIUS_MM,
    NORMAL_KPA,
    POISSON,
    PhantomGeometry,
    simulate_filling,
)
from elastomap.stages.phantom.render import RenderSettings, element_map, render_frames
from elastomap.stages.velocity_encoding import encode_velocity_png

MAGNITUDE_FULL_SCALE = 1.5  # magnitude value stored as 65535 in the 16-bit PNGs
DESCRIPTION = "elastomap synthetic short-axis phantom"
# What a phantom study consists of: the only entries ``make_phantom`` ever replaces in an existing folder.
STUDY_ENTRIES = ("meta.json", "magnitude", "velocity_x", "velocity_y", "infarct_mask.png", "myocardium_mask.png",
                 "truth", "preview.png")
TRUTH_NOTES = {
    "truth_displacement": "Lagrangian: displacement (mm) of the material point at each frame-0 pixel centre, "
    "relative to frame 0, on the reference grid (zero outside the frame-0 wall)",
    "truth_velocity": "Eulerian: tissue velocity (mm/s) at each pixel centre of frame t inside the frame-t wall",
    "truth_myocardium_mask": "Eulerian: pixel centres inside the deformed wall at each frame",
    "truth_precision": "displacement and velocity stored as float16 (relative resolution 5e-4)",
    "fem": "6-node triangles, Newmark average acceleration, statically determinate epicardial support",
}
CYCLE_NOTES = {
    "fem": "6-node triangles, quasi-static free body (linear, about the ED geometry): U = (p - p_ED) U_p + s(t) U_a",
    "truth_contractility": "per reference-wall pixel, the active tension as a fraction of the healthy wall's (1 = healthy)",
}


@dataclass
class PhantomRender:
    """One simulated and rendered phantom slice: the rendered ``study`` (``render.RenderedStudy``), the
    FEM ``motion``, the parameters written to truth/params.json, the true contractility map (H, W) of a
    beat (None for filling), the infarct mask of frame 0 (H, W) and the seconds of each step."""

    study: object
    motion: object
    params: dict
    contractility: np.ndarray | None
    infarct: np.ndarray
    times: dict


def render_phantom(
    *,
    size: int = 112,
    spacing: float = 1.0,
    frames: int | None = None,
    frame_interval_s: float | None = None,
    infarct_center_deg: float = 45.0,
    infarct_width_deg: float = 80.0,
    infarct_ratio: float = 3.0,
    shape_irregularity: float = 0.0,
    endo_radius_mm: float = ENDO_RADIUS_MM,
    epi_radius_mm: float = EPI_RADIUS_MM,
    snr_db: float = 25.0,
    tags: bool = False,
    realistic: bool = False,
    venc_mm_s: float | None = None,
    seed: int = 0,
    cycle: bool = False,
    infarct_contractility: float = 0.0,
) -> PhantomRender:
    """Simulate and render one phantom slice (``make_phantom``'s parameters), without writing it."""
    # Passive filling: 20 frames 40 ms apart; a beat: CYCLE_FRAMES over CYCLE_DURATION_S, as a clinical cine.
    frames = frames if frames is not None else (CYCLE_FRAMES if cycle else 20)
    if frame_interval_s is None:
        frame_interval_s = CYCLE_DURATION_S / frames if cycle else 0.04
    if infarct_contractility and not cycle:
        raise ValueError("--infarct-contractility needs --cycle: a passive filling phantom does not contract")
    if size * spacing < 2 * epi_radius_mm * 1.35:
        raise ValueError(
            f"--size {size} at --spacing {spacing} mm covers {size * spacing:g} mm: too small for a ring of "
            f"{2 * epi_radius_mm:g} mm diameter and its motion (need at least {2 * epi_radius_mm * 1.35:.0f} mm)"
        )
    times = {}
    start = time.perf_counter()
    center = ((size - 1) * spacing / 2, (size - 1) * spacing / 2)
    geometry = PhantomGeometry(center, infarct_center_deg, infarct_width_deg, infarct_ratio, shape_irregularity,
                               endo_radius_mm, epi_radius_mm)
    beat = contractility = None
    if cycle:
        from elastomap.stages.phantom.cycle import simulate_cycle

        beat = simulate_cycle(geometry, frames=frames, duration_s=frames * frame_interval_s,
                              infarct_contractility=infarct_contractility)
        motion = beat.motion
    else:
        motion = simulate_filling(geometry, frames=frames, frame_interval_s=frame_interval_s)
    times["fem"] = time.perf_counter() - start
    start = time.perf_counter()
    settings = RenderSettings(size=size, spacing_mm=spacing, snr_db=snr_db, tags=tags, venc_mm_s=venc_mm_s,
                              right_ventricle=realistic, fat=0.85 if realistic else 0.0,
                              coil_shading=0.3 if realistic else 0.0)
    mesh = motion.mesh
    study = render_frames(
        mesh.nodes, mesh.elements, mesh.boundary["endo"], mesh.boundary["epi"], motion.U, motion.V,
        settings, rng=np.random.default_rng(seed), E_element=motion.E,
    )
    times["render"] = time.perf_counter() - start
    params = {
        "size": size, "spacing_mm": spacing, "frames": frames, "frame_interval_s": frame_interval_s,
        "infarct_center_deg": infarct_center_deg, "infarct_width_deg": infarct_width_deg,
        "infarct_ratio": infarct_ratio, "shape_irregularity": shape_irregularity, "snr_db": snr_db,
        "tags": tags, "realistic": realistic, "venc_mm_s": study.venc_mm_s, "seed": seed,
        "normal_modulus_kpa": NORMAL_KPA, "poisson_ratio": POISSON, "density_kg_mm3": DENSITY_KG_MM3,
        "endo_radius_mm": endo_radius_mm, "epi_radius_mm": epi_radius_mm, "center_mm": list(center),
        "peak_pressure_kpa": float(motion.pressure_kpa.max()),
        **TRUTH_NOTES,
    }
    if beat is not None:
        params.update(CYCLE_NOTES, cycle=True, infarct_contractility=infarct_contractility,
                      healthy_tension_kpa=float(beat.tension_kpa.max()), ed_frame=beat.ed, es_frame=beat.es)
        contractility = element_map(mesh.nodes, mesh.elements, beat.tension_kpa / beat.tension_kpa.max(), size, spacing)
    infarct = study.myocardium_mask[0] & (np.abs(np.nan_to_num(study.modulus_map) - NORMAL_KPA) > 1e-6 * NORMAL_KPA)
    return PhantomRender(study, motion, params, contractility, infarct, times)


def make_phantom(out: str | Path, *, force: bool = False, progress=None, **parameters) -> dict:
    """Simulate, render and write one study; returns the timings (s) of the three steps.

    ``parameters`` are ``render_phantom``'s: ``endo_radius_mm``, ``epi_radius_mm``, the ring's reference
    radii (a small cavity and a thick wall for a hypertrophic ventricle); ``cycle``, an ED-triggered beat
    (``stages.phantom.cycle``: contraction, relaxation, filling back to ED) instead of passive filling
    from rest, the infarct contracting with ``infarct_contractility`` times the healthy tension
    (``frames`` then spans the beat, ``frame_interval_s`` x ``frames`` its duration; by default 25 frames
    over 0.85 s, and 20 frames 40 ms apart for filling). ``progress(done, total)`` is called as the
    frames are written.
    An existing ``out`` is written over only when it is a phantom study written by elastomap, or with
    ``force``; either way only the study's own entries (``STUDY_ENTRIES``) are replaced there.
    """
    out = Path(out)
    check_destination(out, force=force)
    rendered = render_phantom(**parameters)
    start = time.perf_counter()
    make_folder(out.parent, "folder")
    # A fresh hidden name beside OUT: never a folder of the user's, removed again on any failure.
    tmp = Path(tempfile.mkdtemp(prefix=f".{out.name}.", suffix=".partial", dir=out.parent))
    try:
        write_study(tmp, rendered, progress=progress)
        install(tmp, out)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return {**rendered.times, "write": time.perf_counter() - start}


def is_phantom_study(folder: Path) -> bool:
    """Whether ``folder`` holds a study that ``make_phantom`` wrote (its meta.json and truth/params.json)."""
    try:
        meta = json.loads((folder / "meta.json").read_text())
    except (OSError, ValueError):
        return False
    return str(meta.get("description", "")).startswith(DESCRIPTION) and (folder / "truth" / "params.json").is_file()


def check_destination(out: Path, *, force: bool) -> None:
    """Refuse to write over anything that is not a phantom of ours, before minutes of simulation."""
    if out.exists() and not out.is_dir():
        raise ValueError(f"{out} is a file, not a folder: choose another folder for the phantom study")
    make_folder(out.parent, "folder")
    if out.is_dir() and any(out.iterdir()) and not force and not is_phantom_study(out):
        raise ValueError(f"{out} exists and is not a phantom study written by elastomap: choose a new folder, or add "
                         f"--force to write the study's files into it ({', '.join(STUDY_ENTRIES)} are replaced, "
                         "nothing else there is touched)")


def install(tmp: Path, out: Path, entries: tuple = STUDY_ENTRIES) -> None:
    """Move the finished study from ``tmp`` to ``out``: all at once if ``out`` is new, else entry by entry,
    replacing only the study's own ``entries`` (a user's notes beside them stay)."""
    if not out.exists():
        tmp.rename(out)
        return
    for entry in entries:
        target = out / entry
        if target.is_dir() and not target.is_symlink():
            shutil.rmtree(target)
        elif target.exists() or target.is_symlink():
            target.unlink()
        (tmp / entry).rename(target)
    tmp.rmdir()


def write_study(tmp: Path, rendered: PhantomRender, *, progress=None) -> None:
    """The study's files (SPEC sections 4 and 7) into the empty folder ``tmp``; a beat's (``params["cycle"]``)
    with its true contractility map (H, W) and phases."""
    study, motion, params, contractility = rendered.study, rendered.motion, rendered.params, rendered.contractility
    mesh, frames, spacing = motion.mesh, params["frames"], params["spacing_mm"]
    for sub in ("magnitude", "velocity_x", "velocity_y", "truth"):
        (tmp / sub).mkdir(parents=True)
    magnitude16 = np.clip(np.rint(study.magnitude / MAGNITUDE_FULL_SCALE * 65535), 0, 65535).astype(np.uint16)
    vx = encode_velocity_png(study.velocity[:, 0], study.venc_mm_s)
    vy = encode_velocity_png(study.velocity[:, 1], study.venc_mm_s)
    for t in range(frames):
        iio.imwrite(tmp / "magnitude" / f"frame_{t:03d}.png", magnitude16[t])
        iio.imwrite(tmp / "velocity_x" / f"frame_{t:03d}.png", vx[t])
        iio.imwrite(tmp / "velocity_y" / f"frame_{t:03d}.png", vy[t])
        if progress is not None:
            progress(t + 1, frames)
    wall0, infarct = study.myocardium_mask[0], rendered.infarct
    iio.imwrite(tmp / "infarct_mask.png", (infarct * 255).astype(np.uint8))
    iio.imwrite(tmp / "myocardium_mask.png", (wall0 * 255).astype(np.uint8))
    meta = {
        "pixel_spacing_mm": [spacing, spacing],
        "frame_interval_s": params["frame_interval_s"],
        "venc_mm_s": study.venc_mm_s,
        "pressure_kpa": [float(p) for p in motion.pressure_kpa],
        "reference_frame": 0,
        "phase": "cycle" if params.get("cycle") else "filling",
        "description": DESCRIPTION + (": an ED-triggered beat of a ring with a stiff, non-contracting infarct"
                                      if params.get("cycle") else ": passive filling of a ring with a stiff infarct"),
    }
    (tmp / "meta.json").write_text(json.dumps(meta, indent=2))
    np.save(tmp / "truth" / "myocardium_mask.npy", study.myocardium_mask)
    # float16 keeps the committed sample study under 5 MB; its relative resolution (5e-4, i.e.
    # 2 um of a 4 mm displacement) is far below any tracking tolerance.
    np.save(tmp / "truth" / "displacement.npy", study.truth_displacement.astype(np.float16))
    np.save(tmp / "truth" / "velocity.npy", study.truth_velocity.astype(np.float16))
    np.save(tmp / "truth" / "youngs_modulus.npy", study.modulus_map.astype(np.float32))
    np.savez(tmp / "truth" / "mesh.npz", nodes=mesh.nodes, triangles=mesh.elements, E=motion.E,
             endo=mesh.boundary["endo"], epi=mesh.boundary["epi"])
    (tmp / "truth" / "params.json").write_text(json.dumps(params, indent=2))
    if contractility is not None:
        from elastomap.stages.phases import detect_phases

        np.save(tmp / "truth" / "contractility.npy", contractility)
        # The true phases: the true cavity (blood pool) area through the beat, and the beat's own ED and ES.
        area = study.blood_mask.sum(axis=(1, 2)) * spacing**2
        truth = detect_phases(area, motion.times, ed_frame=params["ed_frame"], es_frame=params["es_frame"])
        (tmp / "truth" / "phases.json").write_text(json.dumps({**truth.to_dict(), "source": "phantom"}, indent=2))
    key_frames = (0, params["es_frame"], frames - 1) if params.get("cycle") else (0, frames // 2, frames - 1)
    write_preview(tmp / "preview.png", study, infarct, spacing, key_frames)


def write_preview(path: Path, study, infarct: np.ndarray, spacing: float, key_frames: tuple) -> None:
    """One picture of the study: magnitude, velocity and truth at three ``key_frames`` (first, middle or
    end-systole, last); the displacement at the middle one."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from elastomap.pipeline.figures import STIFFNESS_CMAP

    frames = list(key_frames)
    middle = frames[1]
    extent = [-0.5 * spacing, (study.magnitude.shape[2] - 0.5) * spacing, (study.magnitude.shape[1] - 0.5) * spacing, -0.5 * spacing]
    fig, axes = plt.subplots(2, 4, figsize=(16, 8))
    for ax, t in zip(axes[0, :3], frames):
        ax.imshow(study.magnitude[t], cmap="gray", extent=extent)
        ax.set_title(f"magnitude, frame {t}")
    v = study.velocity[middle]
    vmax = study.venc_mm_s
    im = axes[0, 3].imshow(v[0], cmap="RdBu_r", vmin=-vmax, vmax=vmax, extent=extent)
    axes[0, 3].set_title(f"velocity x, frame {middle} (mm/s)")
    fig.colorbar(im, ax=axes[0, 3], fraction=0.046)
    # The report's modulus colormap, the infarct outlined in the report's cyan: legible over any of its colours.
    im = axes[1, 0].imshow(study.modulus_map, cmap=STIFFNESS_CMAP, extent=extent)
    if infarct.any():
        axes[1, 0].contour(np.arange(infarct.shape[1]) * spacing, np.arange(infarct.shape[0]) * spacing, infarct,
                           levels=[0.5], colors="cyan", linewidths=1.5)
    axes[1, 0].set_title("truth modulus (kPa), infarct outlined in cyan" if infarct.any()
                         else "truth modulus (kPa), no infarct")
    fig.colorbar(im, ax=axes[1, 0], fraction=0.046)
    disp = np.hypot(*study.truth_displacement[middle])
    disp[~study.myocardium_mask[0]] = np.nan
    im = axes[1, 1].imshow(disp, cmap="magma", extent=extent)
    axes[1, 1].set_title(f"truth |displacement|, frame {middle} (mm)")
    fig.colorbar(im, ax=axes[1, 1], fraction=0.046)
    axes[1, 2].imshow(study.magnitude[0], cmap="gray", extent=extent)
    for t, color in zip(frames, ("c", "y", "m")):
        axes[1, 2].contour(np.arange(infarct.shape[1]) * spacing, np.arange(infarct.shape[0]) * spacing,
                           study.myocardium_mask[t], levels=[0.5], colors=color, linewidths=0.8)
    axes[1, 2].set_title("wall outline at frames " + ", ".join(map(str, frames)))
    speed = np.hypot(*study.truth_velocity[middle])
    speed[~study.myocardium_mask[middle]] = np.nan
    im = axes[1, 3].imshow(speed, cmap="magma", extent=extent)
    axes[1, 3].set_title(f"truth |velocity|, frame {middle} (mm/s)")
    fig.colorbar(im, ax=axes[1, 3], fraction=0.046)
    for ax in axes.ravel():
        ax.set(xlabel="x (mm)", ylabel="y (mm)")
    fig.tight_layout()
    fig.savefig(path, dpi=80)
    plt.close(fig)
