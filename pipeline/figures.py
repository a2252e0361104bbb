"""Report figures: the stiffness overlay and the one-page summary of a run.

Figures are built on ``matplotlib.figure.Figure`` with the Agg canvas, never through ``pyplot``, so no
global figure state is created or leaked. Image panels are drawn in mm (x = column * column spacing,
y = row * row spacing, pixel centres at integer indices, y growing downward) and zoomed to the wall
plus a margin. ``spacing_mm`` is ``(row spacing, column spacing)``. The stage debug pictures
(``pipeline.stage_figures``) share this module's colormap, labels, arrows and convergence panel.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np
from matplotlib import colormaps, colors, patheffects
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.cm import ScalarMappable
from matplotlib.figure import Figure
from matplotlib.ticker import MaxNLocator, PercentFormatter
from skimage import measure

from elastomap.stages.conventions import pixel_spacing
from elastomap.stages.report import POORLY_IDENTIFIED, infarct_in_wall

OVERLAY_FIGSIZE = (7.0, 5.6)  # inches; at OVERLAY_DPI: 700 x 560 px
UNCERTAINTY_FIGSIZE = (12.0, 5.6)  # inches, two panels; at OVERLAY_DPI: 1200 x 560 px
OVERLAY_DPI = 100
SUMMARY_FIGSIZE = (15.0, 9.5)  # inches; at SUMMARY_DPI: 2250 x 1425 px
SUMMARY_DPI = 150
STIFFNESS_CMAP = "turbo"  # the modulus's colormap in every picture, report and debug
STIFFNESS_ALPHA = 0.85
# Contractility in another colormap than stiffness, so that the two maps are never read for each other;
# perceptually uniform, dark where the muscle does not pull (where an infarct is expected).
CONTRACTILITY_CMAP = "viridis"
INFARCT_COLOR = "cyan"  # the infarct mask's outline in every picture
MARGIN_MM = 10.0  # around the wall's bounding box in image panels
# One arrow per 4 mm: a 10 mm wall then shows 2-3 arrows across and a 100 mm field of view about 25,
# and neighbouring arrows are nearly independent samples (the trackers smooth over about 1 mm).
ARROW_SPACING_MM = 4.0
# A dark rim keeps a bright contour legible over colours near its own (cyan over turbo's middle).
CONTOUR_HALO = [patheffects.Stroke(linewidth=3.0, foreground="black", alpha=0.7), patheffects.Normal()]


def stiffness_label(scale: str = "absolute", reference_kpa: float = 75.0) -> str:
    """The modulus's label in every colour bar, axis and table: absolute kPa, or relative to its reference median.

    A relative map (no pressure curve) is only known up to a factor; it is scaled so that its median is
    ``reference_kpa``, and its numbers must not read as kPa.
    """
    if scale == "absolute":
        return "Young's modulus (kPa)"
    if scale == "relative":
        return f"relative stiffness (scaled to median {reference_kpa:g} kPa)"
    raise ValueError(f"scale must be 'absolute' or 'relative', got {scale!r}")


def contractility_label(scale: str = "kPa") -> str:
    """The active tension's label: kPa at end-systole (the study's pressure), or relative to the wall's median."""
    if scale == "kPa":
        return "active tension at ES (kPa)"
    if scale == "relative":
        return "relative contractility (wall median 1)"
    raise ValueError(f"contractility scale must be 'kPa' or 'relative', got {scale!r}")


def scores_text(scores: dict | None, skipped: str | None = None) -> str:
    """One line of the infarct scores (``stages.report.infarct_metrics``), or why there are none.

    ``scores`` holds ``auc``, ``dice``, ``ratio`` and optionally ``ratio_true``; ``skipped`` is the reason
    (``stages.report.skipped_scores_reason``) where ``scores`` is None.
    """
    if scores is None:
        return f"no scores: {skipped}" if skipped else ""
    text = f"AUC {scores['auc']:.3f}, Dice {scores['dice']:.3f}, ratio {scores['ratio']:.2f}"
    if scores.get("ratio_true") is not None:
        text += f" (true {scores['ratio_true']:.2f})"
    return text


def _image(name: str, array, shape=None) -> np.ndarray:
    array = np.asarray(array)
    if array.ndim != 2:
        raise ValueError(f"{name} must be one image (H, W), got shape {array.shape}")
    if shape is not None and array.shape != shape:
        raise ValueError(f"{name} has shape {array.shape}, expected the magnitude image's {shape}")
    return array


def _mesh(nodes, triangles) -> tuple[np.ndarray, np.ndarray] | None:
    if nodes is None and triangles is None:
        return None
    if nodes is None or triangles is None:
        raise ValueError("give both nodes and triangles to draw the mesh, or neither")
    nodes = np.asarray(nodes, dtype=np.float64)
    triangles = np.asarray(triangles)
    if nodes.ndim != 2 or nodes.shape[1] != 2:
        raise ValueError(f"nodes must have shape (N, 2), got {nodes.shape}")
    if triangles.ndim != 2 or triangles.shape[1] not in (3, 6):
        raise ValueError(f"triangles must have shape (Ne, 3) or (Ne, 6), got {triangles.shape}")
    return nodes, triangles[:, :3]


def _extent(shape, spacing) -> tuple[float, float, float, float]:
    """imshow extent (left, right, bottom, top) in mm with pixel centres at integer indices, origin top-left."""
    (H, W), (sy, sx) = shape, spacing
    return (-0.5 * sx, (W - 0.5) * sx, (H - 0.5) * sy, -0.5 * sy)


def _show_magnitude(ax, magnitude, spacing) -> None:
    finite = magnitude[np.isfinite(magnitude)]
    lo, hi = np.percentile(finite, [1.0, 99.5]) if finite.size else (0.0, 1.0)
    ax.imshow(magnitude, cmap="gray", vmin=lo, vmax=hi if hi > lo else lo + 1.0,
              extent=_extent(magnitude.shape, spacing), origin="upper", interpolation="nearest")
    ax.set_xlabel("x (mm)")
    ax.set_ylabel("y (mm)")


def zoom_to(ax, region, spacing, margin_mm: float = MARGIN_MM) -> None:
    """Limit the view to the bounding box of ``region`` (H, W) bool plus a margin, within the image."""
    left, right, bottom, top = _extent(region.shape, spacing)
    rows, cols = np.nonzero(region)
    if rows.size:
        sy, sx = spacing
        left = max(left, cols.min() * sx - margin_mm)
        right = min(right, cols.max() * sx + margin_mm)
        top = max(top, rows.min() * sy - margin_mm)
        bottom = min(bottom, rows.max() * sy + margin_mm)
    ax.set_xlim(left, right)
    ax.set_ylim(bottom, top)


def _stiffness_norm(stiffness_map) -> colors.Normalize:
    """Colour range over the 1st-99th percentile of the map, so a few outlying elements do not wash it out."""
    finite = stiffness_map[np.isfinite(stiffness_map)]
    if finite.size == 0:
        return colors.Normalize(0.0, 1.0)
    lo, hi = np.percentile(finite, [1.0, 99.0])
    if hi <= lo:
        pad = max(abs(lo) * 0.05, 1e-6)
        lo, hi = lo - pad, hi + pad
    return colors.Normalize(lo, hi)


def _show_stiffness(fig, ax, stiffness_map, spacing, label: str, cmap: str = STIFFNESS_CMAP) -> None:
    norm = _stiffness_norm(stiffness_map)
    ax.imshow(np.ma.masked_invalid(stiffness_map), cmap=cmap, norm=norm, alpha=STIFFNESS_ALPHA,
              extent=_extent(stiffness_map.shape, spacing), origin="upper", interpolation="nearest")
    finite = stiffness_map[np.isfinite(stiffness_map)]
    extend = "neither"
    if finite.size:
        extend = {(False, False): "neither", (True, False): "min", (False, True): "max", (True, True): "both"}[
            (bool(finite.min() < norm.vmin), bool(finite.max() > norm.vmax))
        ]
    bar = fig.colorbar(ScalarMappable(norm=norm, cmap=cmap), ax=ax, extend=extend, shrink=0.9)
    bar.set_label(label)


def _draw_contours(ax, mask, spacing, *, label=None, **style) -> None:
    """Outline of ``mask`` (H, W) at the half level between pixel centres, drawn in mm; ``label`` on the first piece.

    The mask is padded by one pixel so that a region touching the image border still gets a closed outline.
    """
    sy, sx = spacing
    for contour in measure.find_contours(np.pad(mask.astype(float), 1), 0.5):
        rows, cols = contour[:, 0] - 1, contour[:, 1] - 1
        ax.plot(cols * sx, rows * sy, label=label, path_effects=CONTOUR_HALO, **style)
        label = None


def _draw_mesh(ax, mesh, **style) -> None:
    nodes, triangles = mesh
    ax.triplot(nodes[:, 0], nodes[:, 1], triangles, **style)


def _save(fig: Figure, path, dpi: int) -> Path:
    path = Path(path)
    FigureCanvasAgg(fig)
    fig.savefig(path, dpi=dpi, format="png")
    return path


def _title_lines(*lines: str) -> str:
    return "\n".join(line for line in lines if line)


def write_overlay(path, magnitude, spacing_mm, stiffness_map, *, infarct_mask=None, nodes=None, triangles=None,
                  scale: str = "absolute", reference_kpa: float = 75.0, method: str = "", scores: dict | None = None,
                  scores_skipped: str | None = None) -> Path:
    """Write the stiffness map over the reference magnitude image as a PNG (about 100 dpi, 700 x 560 px).

    The title names the method and the scale, and gives the infarct scores (or why there are none).

    Parameters
    ----------
    path : str or Path
        Output PNG.
    magnitude : ndarray, shape (H, W)
        Reference-frame magnitude image (grey).
    spacing_mm : float or (float, float)
        Pixel spacing ``(row, column)``, mm.
    stiffness_map : ndarray, shape (H, W)
        Young's modulus, kPa, NaN outside the wall (transparent).
    infarct_mask : ndarray, shape (H, W), optional
        Nonzero = infarct; its contour is drawn in cyan.
    nodes : ndarray, shape (N, 2), optional
        Mesh nodes (x, y), mm; with ``triangles``, the mesh is drawn faintly.
    triangles : ndarray of int, shape (Ne, 3) or (Ne, 6), optional
    scale : {"absolute", "relative"}
        Whether the modulus is absolute or only relative (scaled so its median is ``reference_kpa``).
    reference_kpa : float
        The median of a relative map, kPa (only in the colour-bar label).
    method : str
        The identification method (``"npfsi"``, ...), named in the title.
    scores : dict, optional
        ``stages.report.infarct_metrics`` (and ``ratio_true``), shown in the title.
    scores_skipped : str, optional
        Why there are no scores (``stages.report.skipped_scores_reason``), shown instead.

    Returns
    -------
    path : Path
    """
    return _write_map(path, magnitude, spacing_mm, ("stiffness_map", stiffness_map), stiffness_label(scale, reference_kpa),
                      STIFFNESS_CMAP,
                      f"{method.upper()} stiffness map, {scale} scale".strip(), infarct_mask=infarct_mask, nodes=nodes,
                      triangles=triangles, scores=scores, scores_skipped=scores_skipped)


def write_contractility(path, magnitude, spacing_mm, contractility_map, *, infarct_mask=None, nodes=None,
                        triangles=None, scale: str = "kPa", method: str = "", scores: dict | None = None,
                        scores_skipped: str | None = None) -> Path:
    """Write the contractility map (active tension at ES, kPa or relative: ``scale``; NaN outside the wall)
    over the reference magnitude image, as :func:`write_overlay` does the stiffness map; ``scores`` are
    ``stages.report.contractility_metrics`` (low contractility as the infarct's score)."""
    return _write_map(path, magnitude, spacing_mm, ("contractility_map", contractility_map), contractility_label(scale),
                      CONTRACTILITY_CMAP,
                      f"{method.upper()} contractility map, {scale} scale".strip(), infarct_mask=infarct_mask,
                      nodes=nodes, triangles=triangles, scores=scores, scores_skipped=scores_skipped)


def _write_map(path, magnitude, spacing_mm, named_map, label, cmap, title, *, infarct_mask, nodes, triangles, scores,
               scores_skipped) -> Path:
    """One map (``named_map``: its name for errors and the (H, W) array) over the magnitude image."""
    spacing = pixel_spacing(spacing_mm)
    magnitude = _image("magnitude", magnitude)
    value_map = _image(named_map[0], named_map[1], magnitude.shape).astype(np.float64)
    mesh = _mesh(nodes, triangles)
    mask = None if infarct_mask is None else _image("infarct_mask", infarct_mask, magnitude.shape) != 0

    fig = Figure(figsize=OVERLAY_FIGSIZE, layout="constrained")
    ax = fig.add_subplot()
    _show_magnitude(ax, magnitude, spacing)
    _show_stiffness(fig, ax, value_map, spacing, label, cmap)
    if mesh is not None:
        _draw_mesh(ax, mesh, color="white", linewidth=0.4, alpha=0.25)
    if mask is not None:
        _draw_contours(ax, mask, spacing, color=INFARCT_COLOR, linewidth=1.5, label="infarct")
        if mask.any():
            ax.legend(loc="upper right", fontsize="small", framealpha=0.6)
    zoom_to(ax, np.isfinite(value_map), spacing)
    ax.set_title(_title_lines(title, scores_text(scores, scores_skipped)), fontsize="medium")
    return _save(fig, path, OVERLAY_DPI)


def _arrow_magnification(lengths_mm, step_mm: float) -> float:
    """A round factor (1, 2, 5 x 10^k) that makes the 95th-percentile arrow about 1.5 grid steps long."""
    p95 = float(np.percentile(lengths_mm, 95.0)) if lengths_mm.size else 0.0
    if p95 <= 0:
        return 1.0
    target = 1.5 * step_mm / p95
    exponent = np.floor(np.log10(target))
    mantissa = max(m for m in (1.0, 2.0, 5.0) if m <= target / 10.0**exponent)
    return float(mantissa * 10.0**exponent)


def draw_displacement_arrows(ax, displacement, wall, spacing_mm) -> float:
    """Displacement arrows in the wall, one per ``ARROW_SPACING_MM``, magnified by one rule; returns the factor.

    Every picture of the motion (summary, track stage) draws its arrows here, so their spacing and
    magnification (:func:`_arrow_magnification`) agree; the caller states the returned factor.

    Parameters
    ----------
    ax : matplotlib Axes
        An image panel in mm (as drawn by this module).
    displacement : ndarray, shape (2, H, W)
        Displacement, mm; component 0 along columns (x), 1 along rows (y).
    wall : ndarray of bool, shape (H, W)
        Pixels that get arrows (on the grid).
    spacing_mm : float or (float, float)
        Pixel spacing ``(row, column)``, mm.

    Returns
    -------
    magnification : float
        Arrow length / displacement.
    """
    sy, sx = pixel_spacing(spacing_mm)
    wall = np.asarray(wall, dtype=bool)
    displacement = np.asarray(displacement, dtype=np.float64)
    if displacement.shape != (2, *wall.shape):
        raise ValueError(f"displacement must have shape (2, H, W) = (2, {wall.shape[0]}, {wall.shape[1]}), "
                         f"got {displacement.shape}")
    grid = np.zeros(wall.shape, dtype=bool)
    grid[:: max(1, round(ARROW_SPACING_MM / sy)), :: max(1, round(ARROW_SPACING_MM / sx))] = True
    rows, cols = np.nonzero(grid & wall)
    u, v = displacement[0, rows, cols], displacement[1, rows, cols]
    gain = _arrow_magnification(np.hypot(u, v), ARROW_SPACING_MM)
    if rows.size:
        ax.quiver(cols * sx, rows * sy, gain * u, gain * v, angles="xy", scale_units="xy", scale=1.0,
                  color="yellow", width=0.004, headwidth=3.5, headlength=4.0)
    return gain


def arrow_caption(gain: float) -> str:
    """How the arrows of :func:`draw_displacement_arrows` are drawn, for a title."""
    return f"arrows x{gain:g}, one per {ARROW_SPACING_MM:g} mm"


def draw_convergence(ax, history, element_labels=None, *, label: str = "Young's modulus (kPa)",
                     truth_kpa: dict | None = None) -> None:
    """The modulus after each update of the identifier: per-group medians, or the median and 5-95 percentiles.

    Parameters
    ----------
    ax : matplotlib Axes
    history : ndarray, shape (iterations, Ne)
        Modulus estimate after each update (row k after update k + 1).
    element_labels : ndarray of int, shape (Ne,), optional
        1 = infarct, 0 = remote: one median per group.
    label : str
        The modulus's axis label (:func:`stiffness_label`).
    truth_kpa : dict, optional
        ``{"infarct", "remote"}`` true moduli (None where unknown), drawn as dashed lines.
    """
    history = np.asarray(history, dtype=np.float64)
    if history.ndim != 2 or history.shape[0] == 0:
        raise ValueError(f"history must have shape (iterations, Ne), got {history.shape}")
    updates = np.arange(1, history.shape[0] + 1)
    marker = "o" if history.shape[0] < 3 else None
    groups = ((1, "infarct", "tab:red"), (0, "remote", "tab:blue"))
    if element_labels is not None:
        element_labels = np.asarray(element_labels)
        if element_labels.shape != (history.shape[1],):
            raise ValueError(
                f"element_labels must have shape (Ne,) = ({history.shape[1]},), got {element_labels.shape}"
            )
        for value, name, color in groups:
            group = element_labels == value
            if group.any():
                ax.plot(updates, np.median(history[:, group], axis=1), color=color, marker=marker,
                        label=f"{name} median ({int(group.sum())} elements)")
    else:
        p05, median, p95 = np.percentile(history, [5.0, 50.0, 95.0], axis=1)
        ax.fill_between(updates, p05, p95, color="tab:blue", alpha=0.25, label="5-95 percentile")
        ax.plot(updates, median, color="tab:blue", marker=marker, label=f"median ({history.shape[1]} elements)")
    for _, name, color in groups:
        value = (truth_kpa or {}).get(name)
        if value is not None:
            ax.axhline(value, color=color, linestyle="--", linewidth=1.2, label=f"true {name} {value:.3g} kPa")
    ax.xaxis.set_major_locator(MaxNLocator(integer=True))
    ax.set_xlabel("update (frame x pass)")
    ax.set_ylabel(label)
    ax.grid(alpha=0.3)
    ax.legend(loc="best", fontsize="small")


def write_summary(path, *, magnitude, spacing_mm, endo_mm, epi_mm, displacement, wall, nodes, triangles,
                  stiffness_map, infarct_mask, history, element_labels=None, title: str = "",
                  scale: str = "absolute", reference_kpa: float = 75.0, scores: dict | None = None,
                  scores_skipped: str | None = None, truth_kpa: dict | None = None,
                  contractility_map=None, contractility_scale: str = "kPa", contractility_scores: dict | None = None) -> Path:
    """Write a one-page 2 x 3 summary of a run as a PNG (150 dpi, 2250 x 1425 px).

    Panels: (a) reference frame with endocardial (red) and epicardial (green) contours, (b) displacement
    arrows in the wall (:func:`draw_displacement_arrows`), (c) the mesh, (d) the stiffness map, (e) the
    infarct pixels of the wall (``stages.report.infarct_in_wall``, the pixels the scores count) with the
    wall outline, (f) convergence of the modulus over the identifier's updates. The title line carries
    the scores. With a ``contractility_map`` (H, W) (a sequence with a systole), (e) is that map beside the
    stiffness map, the infarct outlined in both, and its ``contractility_scores`` join the title.

    Parameters
    ----------
    path : str or Path
        Output PNG.
    magnitude : ndarray, shape (H, W)
        Reference-frame magnitude image.
    spacing_mm : float or (float, float)
        Pixel spacing ``(row, column)``, mm.
    endo_mm, epi_mm : ndarray, shape (K, 2)
        Closed contours (x, y), mm (first point not repeated).
    displacement : ndarray, shape (2, H, W)
        Displacement of one frame relative to the reference, mm; component 0 along columns (x), 1 along rows (y).
    wall : ndarray of bool, shape (H, W)
        Reference-frame myocardium mask.
    nodes : ndarray, shape (N, 2)
        Mesh nodes (x, y), mm.
    triangles : ndarray of int, shape (Ne, 3) or (Ne, 6)
    stiffness_map : ndarray, shape (H, W)
        Young's modulus, kPa, NaN outside the wall.
    infarct_mask : ndarray, shape (H, W) or None
        Nonzero = infarct.
    history : ndarray, shape (iterations, Ne)
        Modulus estimate after each update, kPa.
    element_labels : ndarray of int, shape (Ne,), optional
        1 = infarct, 0 = remote; the convergence panel then shows each group's median.
    title : str
        Figure title.
    scale : {"absolute", "relative"}
        As in :func:`write_overlay`.
    reference_kpa : float
        As in :func:`write_overlay`.
    scores, scores_skipped
        As in :func:`write_overlay`.
    truth_kpa : dict, optional
        ``{"infarct", "remote"}`` true moduli, kPa (``stages.report.true_group_moduli``): dashed lines in
        (f), for an absolute map only (a relative one is not in kPa).

    Returns
    -------
    path : Path
    """
    spacing = pixel_spacing(spacing_mm)
    magnitude = _image("magnitude", magnitude)
    shape = magnitude.shape
    wall = _image("wall", wall, shape).astype(bool)
    stiffness_map = _image("stiffness_map", stiffness_map, shape).astype(np.float64)
    mask = None if infarct_mask is None else _image("infarct_mask", infarct_mask, shape) != 0
    displacement = np.asarray(displacement, dtype=np.float64)
    if displacement.shape != (2, *shape):
        raise ValueError(
            f"displacement must have shape (2, H, W) = (2, {shape[0]}, {shape[1]}), got {displacement.shape}"
        )
    contours = {}
    for name, polygon in (("endo_mm", endo_mm), ("epi_mm", epi_mm)):
        polygon = np.asarray(polygon, dtype=np.float64)
        if polygon.ndim != 2 or polygon.shape[1] != 2 or len(polygon) < 3:
            raise ValueError(f"{name} must be a closed polygon (K >= 3, 2) as (x, y) mm, got shape {polygon.shape}")
        contours[name] = np.vstack([polygon, polygon[:1]])
    mesh = _mesh(nodes, triangles)
    label = stiffness_label(scale, reference_kpa)
    view = wall | np.isfinite(stiffness_map)

    fig = Figure(figsize=SUMMARY_FIGSIZE, layout="constrained")
    axes = fig.subplots(2, 3)
    (ax_a, ax_b, ax_c), (ax_d, ax_e, ax_f) = axes
    contractility_line = ("" if contractility_scores is None
                          else "contractility: " + scores_text(contractility_scores))
    heading = _title_lines(title, ("stiffness: " if contractility_line else "") + scores_text(scores, scores_skipped),
                           contractility_line)
    if heading:
        fig.suptitle(heading, fontsize="x-large")

    _show_magnitude(ax_a, magnitude, spacing)
    ax_a.plot(*contours["endo_mm"].T, color="red", linewidth=1.5, label="endocardium")
    ax_a.plot(*contours["epi_mm"].T, color="lime", linewidth=1.5, label="epicardium")
    ax_a.legend(loc="upper right", fontsize="small", framealpha=0.6)
    ax_a.set_title("(a) reference frame and contours")

    _show_magnitude(ax_b, magnitude, spacing)
    gain = draw_displacement_arrows(ax_b, displacement, wall, spacing)
    peak = float(np.hypot(*displacement[:, wall]).max()) if wall.any() else 0.0
    ax_b.set_title(f"(b) displacement, max {peak:.2g} mm ({arrow_caption(gain)})")

    _show_magnitude(ax_c, magnitude, spacing)
    if mesh is None:
        ax_c.set_title("(c) mesh: none given")
    else:
        _draw_mesh(ax_c, mesh, color="cyan", linewidth=0.5, alpha=0.8)
        ax_c.set_title(f"(c) mesh: {len(mesh[0])} nodes, {len(mesh[1])} elements")

    _show_magnitude(ax_d, magnitude, spacing)
    _show_stiffness(fig, ax_d, stiffness_map, spacing, label)
    if mask is not None:
        _draw_contours(ax_d, mask, spacing, color="cyan", linewidth=1.2)
    ax_d.set_title("(d) stiffness map" + (" (relative)" if scale == "relative" else ""))

    _show_magnitude(ax_e, magnitude, spacing)
    in_wall = None if mask is None else infarct_in_wall(stiffness_map, mask)
    if contractility_map is not None:
        contractility_map = _image("contractility_map", contractility_map, shape).astype(np.float64)
        _show_stiffness(fig, ax_e, contractility_map, spacing, contractility_label(contractility_scale), CONTRACTILITY_CMAP)
        if mask is not None:
            _draw_contours(ax_e, mask, spacing, color="red", linewidth=1.2)
        ax_e.set_title("(e) contractility map" + (" (relative)" if contractility_scale == "relative" else ""))
    elif in_wall is None or not in_wall.any():
        _draw_contours(ax_e, wall, spacing, color="lime", linewidth=1.2, label="wall")
        note = scores_skipped or ("no infarct mask" if mask is None else "no infarct pixel in the wall")
        ax_e.text(0.5, 0.5, note, transform=ax_e.transAxes, ha="center", va="center", wrap=True,
                  fontsize="large", color="white", bbox={"facecolor": "black", "alpha": 0.6})
    else:
        _draw_contours(ax_e, wall, spacing, color="lime", linewidth=1.2, label="wall")
        ax_e.imshow(np.ma.masked_where(~in_wall, in_wall.astype(float)), cmap=colors.ListedColormap(["tab:red"]),
                    alpha=0.6, extent=_extent(shape, spacing), origin="upper", interpolation="nearest")
        _draw_contours(ax_e, in_wall, spacing, color="cyan", linewidth=1.2,
                       label=f"infarct in the mapped wall ({int(in_wall.sum())} px)")
    if contractility_map is None:
        ax_e.legend(loc="upper right", fontsize="small", framealpha=0.6)
        ax_e.set_title("(e) infarct mask and wall")

    for ax in (ax_a, ax_b, ax_c, ax_d, ax_e):
        zoom_to(ax, view, spacing)

    draw_convergence(ax_f, history, element_labels, label=label, truth_kpa=truth_kpa if scale == "absolute" else None)
    ax_f.set_title("(f) convergence of the modulus")
    return _save(fig, path, SUMMARY_DPI)


def write_uncertainty(path, magnitude, spacing_mm, stiffness_map, std_map, *, summary: dict, infarct_mask=None,
                      scale: str = "absolute", reference_kpa: float = 75.0) -> Path:
    """Write the stiffness map beside its posterior relative std (std / E, in %) as a PNG (1200 x 560 px).

    Regions with std above ``stages.report.POORLY_IDENTIFIED`` of E are outlined in white, the
    infarct in cyan on both panels. The title gives the figures of ``summary`` (per element, as in
    ``report.json``).

    Parameters
    ----------
    path : str or Path
        Output PNG.
    magnitude : ndarray, shape (H, W)
        Reference-frame magnitude image.
    spacing_mm : float or (float, float)
        Pixel spacing ``(row, column)``, mm.
    stiffness_map, std_map : ndarray, shape (H, W)
        Modulus and its std (the rms error estimate), kPa, NaN outside the wall.
    summary : dict
        ``stages.report.relative_std_summary``: ``median_relative_std``, ``poorly_identified_fraction``.
    infarct_mask : ndarray, shape (H, W), optional
        Nonzero = infarct.
    scale, reference_kpa
        As in :func:`write_overlay`.

    Returns
    -------
    path : Path
    """
    spacing = pixel_spacing(spacing_mm)
    magnitude = _image("magnitude", magnitude)
    stiffness_map = _image("stiffness_map", stiffness_map, magnitude.shape).astype(np.float64)
    std_map = _image("std_map", std_map, magnitude.shape).astype(np.float64)
    mask = None if infarct_mask is None else _image("infarct_mask", infarct_mask, magnitude.shape) != 0
    with np.errstate(divide="ignore", invalid="ignore"):
        relative_pct = 100.0 * std_map / stiffness_map
    fig = Figure(figsize=UNCERTAINTY_FIGSIZE, layout="constrained")
    ax_map, ax_std = fig.subplots(1, 2)

    _show_magnitude(ax_map, magnitude, spacing)
    _show_stiffness(fig, ax_map, stiffness_map, spacing, stiffness_label(scale, reference_kpa))
    ax_map.set_title("stiffness map" + (" (relative)" if scale == "relative" else ""))

    _show_magnitude(ax_std, magnitude, spacing)
    finite = relative_pct[np.isfinite(relative_pct)]
    threshold_pct = 100.0 * POORLY_IDENTIFIED
    top = max(float(np.percentile(finite, 99)) if finite.size else threshold_pct, threshold_pct)
    norm = colors.Normalize(0.0, top)
    ax_std.imshow(np.ma.masked_invalid(relative_pct), cmap="viridis", norm=norm, alpha=STIFFNESS_ALPHA,
                  extent=_extent(relative_pct.shape, spacing), origin="upper", interpolation="nearest")
    bar = fig.colorbar(ScalarMappable(norm=norm, cmap="viridis"), ax=ax_std, shrink=0.9,
                       format=PercentFormatter(decimals=0))
    bar.set_label("relative std, std / E (rms error estimate)")
    weak = np.isfinite(relative_pct) & (relative_pct > threshold_pct)
    if weak.any():
        _draw_contours(ax_std, weak, spacing, color="white", linewidth=1.2, label=f"std > {threshold_pct:.0f} % of E")
    ax_std.set_title("relative std of the modulus")

    for ax in (ax_map, ax_std):
        if mask is not None and mask.any():
            _draw_contours(ax, mask, spacing, color=INFARCT_COLOR, linewidth=1.5, label="infarct")
        if ax.get_legend_handles_labels()[0]:
            ax.legend(loc="upper right", fontsize="small", framealpha=0.6)
        zoom_to(ax, np.isfinite(stiffness_map), spacing)
    fig.suptitle(f"uncertainty: median std / E {100 * summary['median_relative_std']:.1f} % per element, "
                 f"{100 * summary['poorly_identified_fraction']:.0f} % of the elements poorly identified "
                 f"(std > {threshold_pct:.0f} % of E)")
    return _save(fig, path, OVERLAY_DPI)


# The bull's-eye's rings (inner, outer radius) and each segment's first angle (deg, counter-clockwise from
# the right, the standard display: anterior up, septum left): 6 x 60 deg basal and mid, 4 x 90 deg apical.
BULLSEYE_RINGS = {"basal": (2.0, 3.0), "mid": (1.0, 2.0), "apical": (0.25, 1.0)}
BULLSEYE_START = {1: 60, 2: 120, 3: 180, 4: 240, 5: 300, 6: 0, 7: 60, 8: 120, 9: 180, 10: 240, 11: 300, 12: 0,
                  13: 45, 14: 135, 15: 225, 16: 315}


def write_bullseye(path, rows: list[dict], *, stiffness_scale: str = "absolute", reference_kpa: float = 75.0,
                   infarct_fraction: float = 0.5) -> Path:
    """The AHA 16-segment bull's-eye of the segment medians (``pipeline.aha`` rows): stiffness and, where the
    slices hold a systole, contractility; empty segments grey, poorly identified ones hatched, and segments
    whose ``infarct_fraction`` reaches ``infarct_fraction`` (an infarct mask was given) outlined."""
    from matplotlib.patches import Wedge

    maps = [("stiffness_median", stiffness_label(stiffness_scale, reference_kpa), STIFFNESS_CMAP)]
    if any(row["contractility_median"] is not None for row in rows):
        maps.append(("contractility_median", "contractility (per-slice median 1)", CONTRACTILITY_CMAP))
    fig = Figure(figsize=(6.5 * len(maps), 6.0), layout="constrained")
    axes = np.atleast_1d(fig.subplots(1, len(maps)))
    for ax, (key, label, cmap_name) in zip(axes, maps):
        values = [row[key] for row in rows if row[key] is not None]
        norm = colors.Normalize(min(values), max(values)) if values else colors.Normalize(0, 1)
        cmap = colormaps[cmap_name]
        for row in rows:
            inner, outer = BULLSEYE_RINGS[row["level"]]
            width = 90 if row["level"] == "apical" else 60
            start = BULLSEYE_START[row["segment"]]
            value = row[key]
            face = "0.8" if value is None else cmap(norm(value))
            ax.add_patch(Wedge((0, 0), outer, start, start + width, width=outer - inner, facecolor=face,
                               edgecolor="black", linewidth=1.0, hatch="//" if row["poorly_identified"] else None))
            scar = row.get("infarct_fraction")
            if scar is not None and scar >= infarct_fraction:
                ax.add_patch(Wedge((0, 0), outer, start, start + width, width=outer - inner, fill=False,
                                   edgecolor=INFARCT_COLOR, linewidth=3.0, zorder=3, path_effects=CONTOUR_HALO))
            middle = np.radians(start + width / 2)
            radius = 0.5 * (inner + outer)
            ax.text(radius * np.cos(middle), radius * np.sin(middle), str(row["segment"]), ha="center", va="center",
                    fontsize=10, path_effects=CONTOUR_HALO, color="white")
        ax.set(xlim=(-3.2, 3.2), ylim=(-3.2, 3.2), aspect="equal")
        ax.axis("off")
        ax.text(0, 3.15, "anterior", ha="center", va="bottom")
        ax.text(-3.15, 0, "septal", ha="right", va="center", rotation=90)
        fig.colorbar(ScalarMappable(norm=norm, cmap=cmap), ax=ax, shrink=0.8, label=label)
        ax.set_title(label.split(" (")[0] + " per AHA segment", fontsize="medium", pad=18)
    masked = any(row.get("infarct_fraction") is not None for row in rows)
    fig.suptitle("segment medians; grey: no element, hatched: poorly identified"
                 + (f"; outlined: infarct mask over >= {100 * infarct_fraction:.0f} % of the segment" if masked else ""),
                 fontsize="small")
    return _save(fig, path, OVERLAY_DPI)

