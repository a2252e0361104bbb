"""What the report and stage pictures say: labels, titles, counts, scores, arrows, colormap.

Each picture's ``Figure`` is caught as it is saved and read back (titles, colour-bar labels, legend
entries, tick values, artists), never its pixels. The expected values are computed here from the
inputs: pixel counts by hand, arrow grids from the 4 mm spacing, relative std as std / E.
"""
from types import SimpleNamespace

import numpy as np
import pytest
from matplotlib import colors
from matplotlib.quiver import Quiver

from elastomap.pipeline import figures, stage_figures
from elastomap.pipeline.sequence import ImageSequence
from elastomap.stages.fem.mesh import Mesh
from elastomap.stages.phases import CyclePhases
from elastomap.stages.report import infarct_metrics, rasterize_elements
from tests.conftest import grid_wall_mesh

SPACING = (0.8, 1.0)  # (row, column) mm
SHAPE = (40, 48)
SCORES = {"auc": 0.9871, "dice": 0.8123, "ratio": 2.734, "ratio_true": 3.0}


@pytest.fixture()
def saved(monkeypatch):
    """The figures written through ``pipeline.figures`` and ``pipeline.stage_figures``, in order."""
    caught = []
    save_report, save_stage = figures._save, stage_figures._save

    def report(fig, path, dpi):
        caught.append(fig)
        return save_report(fig, path, dpi)

    def stage(fig, path):
        caught.append(fig)
        return save_stage(fig, path)

    monkeypatch.setattr(figures, "_save", report)
    monkeypatch.setattr(stage_figures, "_save", stage)
    return caught


@pytest.fixture(scope="module")
def case():
    """A rectangular wall around a cavity, meshed with grid triangles; an infarct mask that overhangs the wall."""
    rng = np.random.default_rng(0)
    nodes, triangles = grid_wall_mesh()
    labels = (nodes[triangles].mean(axis=1)[:, 0] > 30.0).astype(int)
    E = np.where(labels == 1, 90.0, 30.0) * rng.uniform(0.9, 1.1, len(triangles))
    stiffness = rasterize_elements(nodes, triangles, E, SHAPE, SPACING)
    wall = np.isfinite(stiffness)
    rows, cols = np.mgrid[0:SHAPE[0], 0:SHAPE[1]]
    # The mask reaches 3 columns past the mapped wall, as a mask drawn on the image may: those pixels are no score's.
    infarct = (cols * SPACING[1] > 30.0) & (cols * SPACING[1] <= 43.0) & (rows * SPACING[0] >= 6.0) \
        & (rows * SPACING[0] <= 26.0)
    displacement = np.stack([0.05 * (cols - 24.0), 0.03 * (rows - 20.0)]) * wall
    history = 50.0 + (E - 50.0) * (1.0 - np.exp(-np.arange(20)[:, None] / 5.0))
    return SimpleNamespace(
        magnitude=rng.random(SHAPE) + wall, wall=wall, nodes=nodes, triangles=triangles, E=E, labels=labels,
        stiffness_map=stiffness, infarct_mask=infarct, displacement=displacement, history=history,
        endo_mm=np.array([[14.0, 10.0], [34.0, 10.0], [34.0, 22.0], [14.0, 22.0]]),
        epi_mm=np.array([[8.0, 6.0], [40.0, 6.0], [40.0, 26.0], [8.0, 26.0]]),
    )


def summary(path, case, **options):
    return figures.write_summary(
        path, magnitude=case.magnitude, spacing_mm=SPACING, endo_mm=case.endo_mm, epi_mm=case.epi_mm,
        displacement=case.displacement, wall=case.wall, nodes=case.nodes, triangles=case.triangles,
        stiffness_map=case.stiffness_map, infarct_mask=case.infarct_mask, history=case.history,
        element_labels=case.labels, title="case", **options)


def colour_bar_labels(fig) -> list[str]:
    return [ax.get_ylabel() for ax in fig.axes if ax.get_label() == "<colorbar>"]


def image_axes(fig):
    return [ax for ax in fig.axes if ax.get_label() != "<colorbar>"]


def legend_texts(ax) -> list[str]:
    legend = ax.get_legend()
    return [] if legend is None else [text.get_text() for text in legend.get_texts()]


def dashed_levels(ax) -> list[float]:
    return sorted(line.get_ydata()[0] for line in ax.lines if line.get_linestyle() == "--")


def test_a_relative_scale_never_reads_as_kpa_and_names_its_reference():
    assert figures.stiffness_label("absolute") == "Young's modulus (kPa)"
    relative = figures.stiffness_label("relative", 50.0)
    assert "Young's modulus" not in relative and "relative" in relative and "50 kPa" in relative
    with pytest.raises(ValueError, match="scale"):
        figures.stiffness_label("kpa")


@pytest.mark.parametrize("scale", ["absolute", "relative"])
def test_overlay_title_names_method_scale_and_scores_and_its_bar_the_scale(tmp_path, case, saved, scale):
    figures.write_overlay(tmp_path / "o.png", case.magnitude, SPACING, case.stiffness_map,
                          infarct_mask=case.infarct_mask, scale=scale, reference_kpa=50.0, method="npfsi",
                          scores=SCORES)
    (fig,) = saved
    assert colour_bar_labels(fig) == [figures.stiffness_label(scale, 50.0)]
    title = image_axes(fig)[0].get_title()
    assert "NPFSI" in title and f"{scale} scale" in title
    assert "AUC 0.987" in title and "Dice 0.812" in title and "ratio 2.73" in title and "true 3.00" in title
    overlay = image_axes(fig)[0].images[-1]
    assert overlay.get_cmap().name == figures.STIFFNESS_CMAP


def test_overlay_says_why_there_are_no_scores(tmp_path, case, saved):
    figures.write_overlay(tmp_path / "o.png", case.magnitude, SPACING, case.stiffness_map,
                          infarct_mask=np.zeros(SHAPE, bool), method="ekf",
                          scores_skipped="infarct mask is empty (a healthy control)")
    title = image_axes(saved[0])[0].get_title()
    assert "no scores: infarct mask is empty (a healthy control)" in title and "AUC" not in title


def test_summary_counts_the_infarct_pixels_the_scores_count_and_carries_the_scores(tmp_path, case, saved):
    in_wall = int(np.sum((case.infarct_mask != 0) & np.isfinite(case.stiffness_map)))
    assert in_wall < int(case.infarct_mask.sum())  # the overhang: the two definitions differ here
    assert infarct_metrics(case.stiffness_map, case.infarct_mask, SPACING)["n_infarct_px"] == in_wall
    summary(tmp_path / "s.png", case, scores=SCORES)
    (fig,) = saved
    panel_e = next(ax for ax in image_axes(fig) if ax.get_title().startswith("(e)"))
    assert any(f"({in_wall} px)" in text for text in legend_texts(panel_e)), legend_texts(panel_e)
    assert "AUC 0.987, Dice 0.812, ratio 2.73" in fig.get_suptitle()


def test_summary_convergence_has_integer_update_ticks(tmp_path, case, saved):
    summary(tmp_path / "s.png", case)
    panel_f = image_axes(saved[0])[-1]
    saved[0].canvas.draw()
    xmin, xmax = panel_f.get_xlim()
    ticks = [t for t in panel_f.get_xticks() if xmin <= t <= xmax]
    assert len(ticks) >= 3 and all(float(t).is_integer() for t in ticks), ticks


@pytest.mark.parametrize("scale, drawn", [("absolute", True), ("relative", False)])
def test_summary_draws_the_true_moduli_dashed_for_an_absolute_map_only(tmp_path, case, saved, scale, drawn):
    summary(tmp_path / "s.png", case, scale=scale, truth_kpa={"infarct": 90.0, "remote": 30.0})
    panel_f = image_axes(saved[0])[-1]
    assert dashed_levels(panel_f) == ([30.0, 90.0] if drawn else [])
    assert panel_f.get_ylabel() == figures.stiffness_label(scale)


ARROW_STEPS = (round(4.0 / SPACING[0]), round(4.0 / SPACING[1]))  # one row / column per 4 mm: 5 rows, 4 columns


def expected_arrows(wall) -> int:
    """Wall pixels on the 4 mm grid, counted here from the spacing."""
    return int(wall[:: ARROW_STEPS[0], :: ARROW_STEPS[1]].sum())


def sequence(case, *, velocity=False) -> ImageSequence:
    T = 3
    magnitude = np.repeat(case.magnitude[None].astype(np.float32), T, axis=0)
    flow = np.ones((T, 2, *SHAPE), np.float32) if velocity else None
    return ImageSequence(magnitude, flow, SPACING, np.arange(T) * 0.04, None, None, None, "case")


def test_summary_and_track_draw_arrows_on_one_grid_with_one_magnification(tmp_path, case, saved):
    summary(tmp_path / "s.png", case)
    moving = np.stack([np.zeros_like(case.displacement), case.displacement])  # (T, 2, H, W), last frame = the one above
    stage_figures.debug_track(tmp_path / "t.png", sequence(case), case.wall[None], moving)
    titles, counts = [], []
    for fig in saved:
        ax = next(ax for ax in image_axes(fig) if any(isinstance(c, Quiver) for c in ax.collections))
        quiver = next(c for c in ax.collections if isinstance(c, Quiver))
        counts.append(quiver.N)
        titles.append(ax.get_title())
    assert counts == [expected_arrows(case.wall)] * 2
    on_grid = case.wall[:: ARROW_STEPS[0], :: ARROW_STEPS[1]]
    lengths = np.hypot(*case.displacement[:, :: ARROW_STEPS[0], :: ARROW_STEPS[1]][:, on_grid])
    gain = figures._arrow_magnification(lengths, 4.0)
    for title in titles:
        assert f"arrows x{gain:g}, one per 4 mm" in title, titles


def test_uncertainty_is_drawn_beside_the_map_in_percent_with_the_infarct(tmp_path, case, saved):
    std_map = 0.08 * case.stiffness_map
    std_map[10:13, :] *= 10.0  # a band of the wall above 50 %
    figures.write_uncertainty(tmp_path / "u.png", case.magnitude, SPACING, case.stiffness_map, std_map,
                              summary={"median_relative_std": 0.08, "poorly_identified_fraction": 0.1},
                              infarct_mask=case.infarct_mask, scale="relative", reference_kpa=50.0)
    (fig,) = saved
    panel_map, panel_std = image_axes(fig)
    assert colour_bar_labels(fig)[0] == figures.stiffness_label("relative", 50.0)
    shown = panel_std.images[-1].get_array()
    expected = 100.0 * std_map / case.stiffness_map
    np.testing.assert_allclose(shown.filled(np.nan), expected, rtol=1e-6)
    fig.canvas.draw()
    bar = next(ax for ax in fig.axes if ax.get_label() == "<colorbar>" and ax.get_ylabel().startswith("relative std"))
    assert all(t.get_text().endswith("%") for t in bar.get_yticklabels() if t.get_text())
    assert "8.0 %" in fig.get_suptitle() and "10 % of the elements" in fig.get_suptitle()
    assert "infarct" in legend_texts(panel_map) and "infarct" in legend_texts(panel_std)
    assert any("std > 50 %" in text for text in legend_texts(panel_std))


FILLING_PHASES = CyclePhases(np.array([100.0, 110.0, 120.0]), 2, None, None, (0, 2), "filling only")


def small_mesh(case) -> Mesh:
    return Mesh(case.nodes, case.triangles, {}, case.labels, ("remote", "infarct"))


def test_stage_pictures_label_their_axes_in_mm_and_use_the_report_colormap(tmp_path, case, saved):
    seq = sequence(case, velocity=True)
    masks = np.repeat(case.wall[None], 3, axis=0)
    contours = SimpleNamespace(endo=case.endo_mm, epi=case.epi_mm)
    stage_figures.debug_load(tmp_path / "load.png", seq)
    stage_figures.debug_segment(tmp_path / "segment.png", seq, masks, contours, FILLING_PHASES)
    stage_figures.debug_track(tmp_path / "track.png", seq, masks, np.stack([case.displacement] * 3))
    stage_figures.debug_mesh(tmp_path / "mesh.png", seq, small_mesh(case))
    stage_figures.debug_sample(tmp_path / "sample.png", seq, case.nodes, case.triangles,
                               np.zeros((3, 2 * len(case.nodes))))
    outcome = SimpleNamespace(E=case.E, history=case.history, scale="relative",
                              result=SimpleNamespace(method="ekf", settings={"theta0": 50.0}))
    stage_figures.debug_identify(tmp_path / "identify.png", small_mesh(case), outcome)
    load, segment, track, mesh, sample, identify = saved
    for fig in (load, segment, track, mesh, sample):
        for ax in image_axes(fig):
            if ax.images:  # the pictures of the image grid (segment's cavity-area curve is over frames)
                assert (ax.get_xlabel(), ax.get_ylabel()) == ("x (mm)", "y (mm)"), ax.get_title()
    curve = image_axes(segment)[-1]
    assert curve.get_xlabel() == "frame" and "cavity area" in curve.get_ylabel()
    modulus = image_axes(identify)[0].collections[0]
    assert modulus.get_cmap().name == figures.STIFFNESS_CMAP
    assert colour_bar_labels(identify) == [figures.stiffness_label("relative", 50.0)]
    assert image_axes(identify)[1].get_ylabel() == figures.stiffness_label("relative", 50.0)


def test_load_picture_shows_velocity_only_when_the_study_has_it(tmp_path, case, saved):
    stage_figures.debug_load(tmp_path / "a.png", sequence(case, velocity=True))
    stage_figures.debug_load(tmp_path / "b.png", sequence(case))
    with_velocity, without = saved
    assert [ax.get_title() for ax in image_axes(with_velocity)][-1].startswith("velocity")
    assert len(image_axes(with_velocity)) == 4 and len(image_axes(without)) == 3
    speed = image_axes(with_velocity)[-1].images[0].get_array()
    np.testing.assert_allclose(speed, np.sqrt(2.0), rtol=1e-6)  # |(1, 1)| mm/s
    assert "speed (mm/s)" in colour_bar_labels(with_velocity)[0]


def test_segment_picture_draws_both_contours_thick_and_bright(tmp_path, case, saved):
    contours = SimpleNamespace(endo=case.endo_mm, epi=case.epi_mm)
    stage_figures.debug_segment(tmp_path / "s.png", sequence(case), np.repeat(case.wall[None], 3, axis=0), contours,
                                FILLING_PHASES)
    ax = image_axes(saved[0])[0]
    lines = {line.get_label(): line for line in ax.lines}
    for name in ("endocardium", "epicardium"):
        line = lines[name]
        assert line.get_linewidth() >= 2.0
        # Bright: the brightest channel near full, so it stands out on the dark background and grey wall.
        assert max(colors.to_rgb(line.get_color())) >= 0.99


def test_phantom_preview_outlines_the_infarct_in_the_colour_its_title_names(tmp_path, case, monkeypatch):
    from matplotlib.figure import Figure

    from elastomap.pipeline.phantom import write_preview

    caught = []
    monkeypatch.setattr(Figure, "savefig", lambda fig, *args, **kwargs: caught.append(fig))
    T = 3
    wall = np.repeat(case.wall[None], T, axis=0)
    study = SimpleNamespace(
        magnitude=np.repeat(case.magnitude[None], T, axis=0), velocity=np.zeros((T, 2, *SHAPE)), venc_mm_s=10.0,
        modulus_map=np.where(case.wall, np.where(case.infarct_mask, 225.0, 75.0), np.nan),
        truth_displacement=np.zeros((T, 2, *SHAPE)), truth_velocity=np.zeros((T, 2, *SHAPE)), myocardium_mask=wall)
    write_preview(tmp_path / "preview.png", study, case.infarct_mask & case.wall, 1.0, (0, 1, 2))
    (fig,) = caught
    panel = next(ax for ax in fig.axes if ax.get_title().startswith("truth modulus"))
    assert panel.images[0].get_cmap().name == figures.STIFFNESS_CMAP
    (outline,) = panel.collections  # the infarct's contour, the only line drawn over the map
    named = next(name for name in ("red", "cyan", "yellow", "white") if f"outlined in {name}" in panel.get_title())
    np.testing.assert_allclose(colors.to_rgb(outline.get_edgecolor()[0]), colors.to_rgb(named))


def test_the_track_picture_carries_the_reference_edges_onto_the_frame_and_shows_no_residual_for_the_true_motion(
        tmp_path, saved):
    """A ring moved by one pixel to the right and two down: the carried reference edges are that frame's own
    edges, and the frame sampled at the carried points is the reference again (zero residual inside)."""
    rows, cols = np.mgrid[:SHAPE[0], :SHAPE[1]]
    radius = np.hypot((rows - 20) * SPACING[0], (cols - 22) * SPACING[1])
    wall = (radius > 6) & (radius < 11)
    texture = np.random.default_rng(0).random(SHAPE)
    reference = np.where(wall, 0.5 + 0.5 * texture, 0.1)
    moved = np.roll(reference, (2, 1), axis=(0, 1))
    magnitude = np.stack([reference, moved]).astype(np.float32)
    seq = ImageSequence(magnitude, None, SPACING, np.array([0.0, 0.04]), None, None, None, "shifted ring")
    displacement = np.zeros((2, 2, *SHAPE), np.float32)
    displacement[1, 0][wall], displacement[1, 1][wall] = 1 * SPACING[1], 2 * SPACING[0]
    stage_figures.debug_track(tmp_path / "track.png", seq, np.stack([wall, np.roll(wall, (2, 1), axis=(0, 1))]),
                              displacement)
    (fig,) = saved
    _, carried_panel, residual_panel = image_axes(fig)
    own = [line.get_xydata() for line in carried_panel.lines if line.get_color() == "c"]
    carried = [line.get_xydata() for line in carried_panel.lines if line.get_color() == "y"]
    assert len(own) == len(carried) == 2  # the endo- and the epicardium
    for line in carried:
        distance = min(np.abs(np.sort(line, axis=0) - np.sort(other, axis=0)).max() for other in own if len(other) == len(line))
        assert distance < 1e-6
    shown = residual_panel.images[-1].get_array()
    assert np.nanmax(np.abs(np.asarray(shown.filled(np.nan)))) < 1e-6


def test_the_per_frame_track_picture_carries_the_edges_onto_every_frame_and_reads_the_residual_in_its_titles(
        tmp_path, saved):
    """Three frames of a ring moved by (0, 0), (1, 2) and (2, 4) px, tracked right in the first two and wrong in the
    last (left at rest): each panel's carried edges are its frame's own edges where the motion is right, and its
    title's residual is 0 % there and not where the motion is wrong."""
    rows, cols = np.mgrid[:SHAPE[0], :SHAPE[1]]
    radius = np.hypot((rows - 18) * SPACING[0], (cols - 22) * SPACING[1])
    wall = (radius > 6) & (radius < 11)
    texture = np.random.default_rng(1).random(SHAPE)
    reference = np.where(wall, 0.5 + 0.5 * texture, 0.1)
    shifts = [(0, 0), (2, 1), (4, 2)]
    magnitude = np.stack([np.roll(reference, s, axis=(0, 1)) for s in shifts]).astype(np.float32)
    masks = np.stack([np.roll(wall, s, axis=(0, 1)) for s in shifts])
    seq = ImageSequence(magnitude, None, SPACING, np.array([0.0, 0.04, 0.08]), None, None, None, "shifted ring")
    displacement = np.zeros((3, 2, *SHAPE), np.float32)
    displacement[1, 0][wall], displacement[1, 1][wall] = 1 * SPACING[1], 2 * SPACING[0]
    stage_figures.debug_track_frames(tmp_path / "frames.png", seq, masks, displacement)
    (fig,) = saved
    panels = [ax for ax in image_axes(fig) if ax.images]
    assert [ax.get_title().split(":")[0] for ax in panels] == ["frame 0", "frame 1", "frame 2"]
    for ax, right in zip(panels, (True, True, False)):
        own = [line.get_xydata() for line in ax.lines if line.get_color() == "c"]
        carried = [line.get_xydata() for line in ax.lines if line.get_color() == "y"]
        assert len(own) == len(carried) == 2
        apart = max(min(np.abs(np.sort(line, axis=0) - np.sort(other, axis=0)).max() for other in own
                        if len(other) == len(line)) for line in carried) if right else None
        residual = float(ax.get_title().split("residual ")[1].split(" %")[0])
        if right:
            assert apart < 1e-6 and residual == 0.0
        else:
            assert residual > 10.0


def test_the_per_frame_picture_shows_every_frame_of_a_beat_and_an_even_choice_with_the_peak_of_a_long_one():
    assert stage_figures.shown_frames(25, 7) == list(range(25))
    for peak in (57, 60):
        chosen = stage_figures.shown_frames(200, peak)
        assert len(chosen) <= stage_figures.MAX_FRAME_PANELS and {0, peak, 199} <= set(chosen)
        assert chosen == sorted(set(chosen))
        # evenly spaced over the sequence: no gap longer than the even spacing rounded up
        assert np.diff(chosen).max() <= np.ceil(199 / (stage_figures.MAX_FRAME_PANELS - 2))
