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
    """Displacement of the last frame (``displacement`` (T, 2, H, W), mm) as arrows in the reference wall."""
    fig, axes = _figure(1, 6.0)
    t = len(displacement) - 1
    _image_panel(axes[0], sequence.magnitude[0], sequence)
    gain = draw_displacement_arrows(axes[0], displacement[t], masks[0], sequence.spacing_mm)
    axes[0].set_title(f"displacement frame {t} ({arrow_caption(gain)})", fontsize="medium")
    _save(fig, path)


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
