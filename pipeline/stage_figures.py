"""The stages' debug pictures: one PNG per stage folder, for a person checking that stage.

Built like the report figures (``pipeline.figures``): ``matplotlib.figure.Figure`` on the Agg canvas,
no ``pyplot`` state; image panels in mm (x = column * column spacing, y = row * row spacing, y growing
downward), with the report's colormap, modulus labels, arrows and convergence panel.
"""
from __future__ import annotations

import numpy as np
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure

from elastomap.pipeline.figures import (
    CONTOUR_HALO,
    STIFFNESS_CMAP,
    arrow_caption,
    draw_convergence,
    draw_displacement_arrows,
    stiffness_label,
    zoom_to,
)
from elastomap.stages.fem.mesh import Mesh

DEBUG_DPI = 80
PANEL_INCHES = 5.0


def _figure(n: int = 1, size: float = PANEL_INCHES):
    """A figure of ``n`` square panels side by side, and its axes (n,)."""
    fig = Figure(figsize=(size * n, size), layout="constrained")
    return fig, np.atleast_1d(fig.subplots(1, n))


def _save(fig: Figure, path) -> None:
    FigureCanvasAgg(fig)
    fig.savefig(path, dpi=DEBUG_DPI)


def _extent(sequence):
    H, W = sequence.magnitude.shape[1:]
    r, c = sequence.spacing_mm
    return [-0.5 * c, (W - 0.5) * c, (H - 0.5) * r, -0.5 * r]


def _image_panel(ax, image, sequence, **style):
    """``image`` (H, W) on the study's grid in mm, with axis labels; returns the image artist."""
    art = ax.imshow(image, extent=_extent(sequence), **({"cmap": "gray"} | style))
    ax.set(xlabel="x (mm)", ylabel="y (mm)")
    return art


def debug_load(path, sequence) -> None:
    """Magnitude at the first, middle and last frames, and the in-plane speed at the middle frame when the
    study has velocity (``sequence.velocity`` (T, 2, H, W), mm/s)."""
    T = len(sequence.magnitude)
    has_velocity = sequence.velocity is not None
    fig, axes = _figure(4 if has_velocity else 3)
    for ax, t in zip(axes, (0, T // 2, T - 1)):
        _image_panel(ax, sequence.magnitude[t], sequence)
        ax.set_title(f"magnitude frame {t}")
    if has_velocity:
        speed = np.hypot(*sequence.velocity[T // 2])
        art = _image_panel(axes[3], speed, sequence, cmap="magma")
        fig.colorbar(art, ax=axes[3], shrink=0.8, label="in-plane speed (mm/s)")
        axes[3].set_title(f"velocity frame {T // 2}")
    _save(fig, path)


def debug_segment(path, sequence, masks, contours, phases) -> None:
    """Reference frame with both contours, the fraction of frames each pixel is wall, and the cavity's
    area over the frames with the phases (``stages.phases.CyclePhases``) marked."""
    fig, axes = _figure(3)
    _image_panel(axes[0], sequence.magnitude[0], sequence)
    # Bright, thick and haloed: the epicardium lies on dark background and grey wall, the endocardium on the
    # bright pool; dark red and green vanished on both.
    for poly, color, name in ((contours.endo, "#ff3030", "endocardium"), (contours.epi, "lime", "epicardium")):
        closed = np.vstack([poly, poly[:1]])
        axes[0].plot(closed[:, 0], closed[:, 1], color=color, linewidth=2.0, path_effects=CONTOUR_HALO, label=name)
    axes[0].legend(loc="upper right", fontsize="small", framealpha=0.6)
    axes[0].set_title("reference frame: endocardium (red), epicardium (green)", fontsize="medium")
    art = _image_panel(axes[1], masks.mean(axis=0), sequence, cmap="viridis", vmin=0.0, vmax=1.0)
    fig.colorbar(art, ax=axes[1], shrink=0.8, label="fraction of frames")
    axes[1].set_title("wall mask, fraction of frames")
    _draw_phases(axes[2], phases)
    _save(fig, path)


def _draw_phases(ax, phases) -> None:
    """The cavity area per frame, the systolic and filling windows shaded, ED and ES marked."""
    frames = np.arange(len(phases.cavity_area_mm2))
    ax.plot(frames, phases.cavity_area_mm2, "k.-", label="cavity area")
    for window, color, name in ((phases.systole, "tab:red", "systole: contractility"),
                                (phases.filling, "tab:blue", "filling: stiffness")):
        if window is not None:
            ax.axvspan(window[0] - 0.4, window[1] + 0.4, color=color, alpha=0.15, label=name)
    for frame, name in ((phases.ed, "ED"), (phases.es, "ES")):
        if frame is not None:
            ax.annotate(name, (frame, phases.cavity_area_mm2[frame]), textcoords="offset points", xytext=(0, 8),
                        ha="center", fontsize="small")
    ax.set(xlabel="frame", ylabel="cavity area (mm$^2$)", title=f"phases ({phases.source})")
    ax.legend(loc="best", fontsize="small", framealpha=0.6)


def debug_track(path, sequence, masks, displacement) -> None:
    """The tracked motion (``displacement`` (T, 2, H, W), mm, Lagrangian on the reference wall ``masks[0]``), zoomed
    to the wall: the frame of largest motion's as arrows; the reference wall's edges carried to that
    frame's image, beside that frame's own segmented edges when ``masks`` (T', H, W) holds it; and the
    residual there, that frame sampled at the carried points less the reference frame, inside the wall."""
    fig, axes = _figure(3, 6.0)
    wall = np.asarray(masks[0], bool)
    moved = _motion_per_frame(displacement, wall)
    # The frame of largest motion: a beat's last frame is back at end-diastole, a filling's its largest anyway.
    peak = int(np.argmax(moved))
    _image_panel(axes[0], sequence.magnitude[0], sequence)
    gain = draw_displacement_arrows(axes[0], displacement[peak], wall, sequence.spacing_mm)
    axes[0].set_title(f"displacement frame {peak} ({arrow_caption(gain)})", fontsize="medium")
    _image_panel(axes[1], sequence.magnitude[peak], sequence)
    if len(masks) > peak:
        for line in _edges_mm(np.asarray(masks[peak], bool), sequence.spacing_mm):
            axes[1].plot(line[:, 0], line[:, 1], color="c", lw=0.8)
    for line in _carried_edges_mm(wall, displacement[peak], sequence.spacing_mm):
        axes[1].plot(line[:, 0], line[:, 1], color="y", lw=1.2, ls="--")
    axes[1].set_title(f"frame {peak}: reference edges carried (yellow), its segmented edges (cyan)", fontsize="medium")
    residual = _residual(sequence.magnitude, displacement[peak], peak, wall, sequence.spacing_mm)
    scale = _wall_intensity(sequence, wall)
    art = _image_panel(axes[2], np.where(wall, np.abs(residual), np.nan), sequence, cmap="magma")
    fig.colorbar(art, ax=axes[2], shrink=0.8, label="|residual| (image units)")
    rms = float(np.sqrt(np.nanmean(residual[wall] ** 2))) if wall.any() else 0.0
    axes[2].set_title(f"frame {peak} warped back less frame 0: rms {100 * rms / max(scale, 1e-12):.1f} % of the wall's "
                      "intensity", fontsize="medium")
    for ax in axes:  # the heart, not the whole field of view
        zoom_to(ax, wall, sequence.spacing_mm)
    _save(fig, path)


# Panels of the per-frame picture: a beat's 25-30 frames fit one page at this count; longer
# sequences show frames evenly spaced over them (the first, last and largest-motion frames always).
MAX_FRAME_PANELS = 30
FRAME_COLUMNS = 6


def shown_frames(n_frames: int, peak: int, limit: int = MAX_FRAME_PANELS) -> list[int]:
    """The frames of the per-frame picture: all of them up to ``limit``, else ``limit`` evenly spaced ones
    with the first, the last and ``peak``."""
    if n_frames <= limit:
        return list(range(n_frames))
    # limit - 1 distinct frames (they lie more than one apart), the peak the last panel if it is not one of them
    return sorted(set(np.round(np.linspace(0, n_frames - 1, limit - 1)).astype(int).tolist()) | {int(peak)})


def debug_track_frames(path, sequence, masks, displacement) -> None:
    """Every frame's image zoomed to the wall (or ``shown_frames``'s choice), with the reference wall's edges
    carried to it by ``displacement`` (T, 2, H, W) mm (yellow, dashed) beside that frame's own segmented edges
    (cyan) where ``masks`` (T', H, W) holds it, titled with the rms residual of that frame warped back to the
    reference inside the wall, as a percentage of the wall's intensity: where tracking slips, the two contours part
    and the residual rises."""
    wall = np.asarray(masks[0], bool)
    moved = _motion_per_frame(displacement, wall)
    frames = shown_frames(len(displacement), int(np.argmax(moved)))
    columns = min(FRAME_COLUMNS, len(frames))
    rows = -(-len(frames) // columns)
    fig = Figure(figsize=(2.6 * columns, 2.8 * rows), layout="constrained")
    axes = np.atleast_1d(fig.subplots(rows, columns)).ravel()
    scale = _wall_intensity(sequence, wall)
    for ax, t in zip(axes, frames):
        _image_panel(ax, sequence.magnitude[t], sequence)
        if len(masks) > t:
            for line in _edges_mm(np.asarray(masks[t], bool), sequence.spacing_mm):
                ax.plot(line[:, 0], line[:, 1], color="c", lw=0.7)
        for line in _carried_edges_mm(wall, displacement[t], sequence.spacing_mm):
            ax.plot(line[:, 0], line[:, 1], color="y", lw=0.9, ls="--")
        residual = _residual(sequence.magnitude, displacement[t], t, wall, sequence.spacing_mm)
        rms = float(np.sqrt(np.mean(residual[wall] ** 2))) if wall.any() else 0.0
        ax.set_title(f"frame {t}: residual {100 * rms / max(scale, 1e-12):.1f} %, |u| {moved[t]:.2f} mm", fontsize="small")
        ax.set(xlabel="", ylabel="")
        ax.tick_params(labelsize="x-small")
        zoom_to(ax, wall, sequence.spacing_mm)
    for ax in axes[len(frames):]:
        ax.set_axis_off()
    fig.suptitle("reference edges carried to each frame (yellow), the frame's segmented edges (cyan); "
                 "residual: the frame warped back less frame 0, rms in the wall; axes in mm", fontsize="medium")
    _save(fig, path)


def _motion_per_frame(displacement, wall) -> np.ndarray:
    """(T,) mm: the mean |displacement| (T, 2, H, W) over the reference ``wall`` (zeros without one)."""
    if not wall.any():
        return np.zeros(len(displacement))
    return np.hypot(displacement[:, 0], displacement[:, 1])[:, wall].mean(axis=1)


def _wall_intensity(sequence, wall) -> float:
    """The reference frame's mean |magnitude| in ``wall``, the residuals' scale (1 without a wall)."""
    return float(np.mean(np.abs(sequence.magnitude[0][wall]))) if wall.any() else 1.0


def _edges_mm(mask, spacing_mm) -> list:
    """The boundary polylines (K, 2) of ``mask`` (H, W) in mm (x, y)."""
    from skimage.measure import find_contours

    row_mm, col_mm = spacing_mm
    return [np.column_stack([line[:, 1] * col_mm, line[:, 0] * row_mm]) for line in find_contours(mask.astype(float), 0.5)]


def _carried_edges_mm(wall, displacement, spacing_mm) -> list:
    """The reference wall's boundary polylines moved by ``displacement`` (2, H, W) mm (read from the nearest
    wall pixel where an edge point lies just off the wall), in mm (x, y)."""
    from scipy.ndimage import map_coordinates
    from skimage.measure import find_contours

    from elastomap.stages.track_windows import extend_nearest

    if not wall.any():
        return []
    row_mm, col_mm = spacing_mm
    field = extend_nearest(np.asarray(displacement, np.float64), wall)
    lines = []
    for line in find_contours(wall.astype(float), 0.5):
        u = [map_coordinates(field[c], line.T, order=1, mode="nearest") for c in (0, 1)]
        lines.append(np.column_stack([line[:, 1] * col_mm + u[0], line[:, 0] * row_mm + u[1]]))
    return lines


def _residual(magnitude, displacement, frame, wall, spacing_mm) -> np.ndarray:
    """(H, W): frame ``frame`` sampled at each reference point moved by ``displacement`` (2, H, W) mm, less frame 0."""
    from scipy.ndimage import map_coordinates

    row_mm, col_mm = spacing_mm
    rows, cols = np.mgrid[:wall.shape[0], :wall.shape[1]].astype(np.float64)
    warped = map_coordinates(np.asarray(magnitude[frame], np.float64),
                             [rows + displacement[1] / row_mm, cols + displacement[0] / col_mm], order=1, mode="nearest")
    return warped - np.asarray(magnitude[0], np.float64)


def debug_sample(path, sequence, nodes, triangles, U) -> None:
    """The mesh at the reference and moved by the sampled nodal displacement ``U`` (T, 2N), mm, at the last frame."""
    fig, axes = _figure(1, 6.0)
    u = U[-1].reshape(-1, 2)
    _image_panel(axes[0], sequence.magnitude[-1], sequence)
    axes[0].triplot(nodes[:, 0], nodes[:, 1], triangles[:, :3], color="c", lw=0.3)
    axes[0].triplot(nodes[:, 0] + u[:, 0], nodes[:, 1] + u[:, 1], triangles[:, :3], color="y", lw=0.4)
    axes[0].set_title("mesh: reference (cyan), moved by U, last frame (yellow)", fontsize="medium")
    _save(fig, path)


def debug_identify(path, mesh: Mesh, outcome) -> None:
    """The identified modulus per element and its convergence (``outcome``: ``stages.identify.wall``)."""
    fig, axes = _figure(2, 5.5)
    label = stiffness_label(outcome.scale, outcome.result.settings["theta0"])
    art = axes[0].tripcolor(mesh.nodes[:, 0], mesh.nodes[:, 1], mesh.elements[:, :3], facecolors=outcome.E,
                            cmap=STIFFNESS_CMAP)
    axes[0].set(aspect="equal", title=f"{outcome.result.method.upper()}: E per element ({outcome.scale})",
                xlabel="x (mm)", ylabel="y (mm)")
    axes[0].invert_yaxis()
    fig.colorbar(art, ax=axes[0], shrink=0.8, label=label)
    if len(outcome.history):
        labels = mesh.regions if np.any(mesh.regions == 1) else None
        draw_convergence(axes[1], outcome.history, labels, label=label)
    axes[1].set_title("convergence")
    _save(fig, path)


def debug_mesh(path, sequence, mesh: Mesh) -> None:
    """The mesh over the reference frame, the elements labelled infarct marked at their centroids."""
    fig, axes = _figure(1, 6.0)
    _image_panel(axes[0], sequence.magnitude[0], sequence)
    axes[0].triplot(mesh.nodes[:, 0], mesh.nodes[:, 1], mesh.elements[:, :3], color="c", lw=0.4)
    if np.any(mesh.regions == 1):
        c = mesh.centroids()[mesh.regions == 1]
        axes[0].plot(c[:, 0], c[:, 1], "r.", ms=2)
    axes[0].set_title(f"mesh: {mesh.n_elements} elements (infarct labels red)")
    _save(fig, path)
