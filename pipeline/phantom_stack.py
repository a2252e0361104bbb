"""``elastomap phantom OUT --stack K``: a short-axis stack of K phantom slices as a 4-D NIfTI cine, with the
infarct's label volume and the AHA segments it lies in (SPEC section 12).

The slices run from the base (slice 0, the patient's head end) to the apex, ``SLICE_GAP_MM`` apart, and the
ring narrows towards the apex as a left ventricle does: the end-diastolic cavity radius falls from the
phantom's 25 mm at the base to 55 % of it at the most apical slice (a normal LV's short-axis cavity is
about 50 mm across at the base and mid-ventricle and about 30 mm near the apex third), and the wall from
10 mm to 8 mm (the apical wall is the thinnest). Every slice has the same surroundings (``--realistic``: the
RV against the septum from 120 to 240 degrees, so the anterior insertion at 240) and the same infarct sector,
so that the infarct's AHA segments are known: ``truth/segments.json`` holds each segment's infarct fraction
(``stages.aha.segment_of`` on the frame-0 wall pixels at the drawn insertion, levels by thirds).

Written: ``dicom/`` (phase-contrast: the magnitude series and one phase series per in-plane velocity
component, ``pipeline.dicom_writer``), ``cine.nii.gz`` (the magnitude alone, X, Y, Z, T; float32), both in
one axial-like geometry (columns to the patient's left, rows to the posterior, the basal slice highest, so
every slice shows as drawn), ``infarct_mask.nii.gz`` (X, Y, Z; 1 = infarct at frame 0, the same geometry),
``truth/segments.json``, ``truth/slices.json`` (each slice's radii and ``truth/params.json`` fields) and
``preview.png``. Run it with
``elastomap run OUT/dicom --all-slices --infarct-mask OUT/infarct_mask.nii.gz --out RESULT``
(velocity tracking), or ``OUT/cine.nii.gz`` for magnitude-only tracking.
"""
from __future__ import annotations

import json
import shutil
import tempfile
from pathlib import Path

import numpy as np

from elastomap.pipeline.artifacts import make_folder
from elastomap.stages.aha import LEVELS, SEGMENT_NAMES, segment_of
from elastomap.stages.phantom.physics import ENDO_RADIUS_MM

SLICE_GAP_MM = 10.0  # a clinical short-axis stack: 8 mm slices with 2 mm gaps
SLICE_THICKNESS_MM = 8.0
APICAL_CAVITY_FRACTION = 0.55
BASAL_WALL_MM, APICAL_WALL_MM = 10.0, 8.0
DRAWN_ANTERIOR_INSERTION_DEG = 240.0  # render.surroundings: the RV over 180 +- 60 degrees
STACK_DESCRIPTION = "elastomap synthetic short-axis stack"
# What a stack consists of: the only entries an existing folder has replaced (with --force, or when it is a stack).
STACK_ENTRIES = ("dicom", "cine.nii.gz", "infarct_mask.nii.gz", "truth", "preview.png")


def stack_radii(slices: int) -> list[tuple[float, float]]:
    """(endocardial, epicardial) reference radii in mm of each slice, base (0) to apex."""
    fractions = np.linspace(0.0, 1.0, slices) if slices > 1 else np.zeros(1)
    endo = ENDO_RADIUS_MM * (1.0 - (1.0 - APICAL_CAVITY_FRACTION) * fractions)
    wall = BASAL_WALL_MM + (APICAL_WALL_MM - BASAL_WALL_MM) * fractions
    return [(float(r), float(r + w)) for r, w in zip(endo, wall)]


def stack_levels(slices: int) -> list[str]:
    """The AHA level of each slice, base to apex: thirds of the stack, as ``stages.aha.levels_of`` finds them."""
    return [LEVELS[min(2, int(3 * k / slices))] for k in range(slices)]


def stack_affine(spacing_mm: float, slices: int) -> np.ndarray:
    """RAS affine of voxel (i column, j row, k slice): i to the patient's left, j posterior, k to the feet."""
    affine = np.diag([-spacing_mm, -spacing_mm, -SLICE_GAP_MM, 1.0])
    affine[2, 3] = SLICE_GAP_MM * (slices - 1)  # the basal slice highest
    return affine


def infarct_segments(wall_masks: list[np.ndarray], infarct_masks: list[np.ndarray], levels: list[str],
                     center_px) -> dict[int, float]:
    """Each AHA segment's infarct fraction (0-1) of the frame-0 wall pixels (H, W) of the slices of its
    level, at the drawn RV insertion; ``center_px`` the ring centre (x, y) in pixels."""
    counts = {number: [0, 0] for number in SEGMENT_NAMES}
    for wall, infarct, level in zip(wall_masks, infarct_masks, levels):
        rows, cols = np.nonzero(wall)
        angles = np.degrees(np.arctan2(rows - center_px[1], cols - center_px[0])) % 360.0
        numbers = segment_of(angles, level, DRAWN_ANTERIOR_INSERTION_DEG)
        for number, scar in zip(numbers, infarct[rows, cols]):
            counts[int(number)][0] += int(scar)
            counts[int(number)][1] += 1
    return {number: scar / total for number, (scar, total) in counts.items() if total}


def make_phantom_stack(out: str | Path, *, slices: int = 6, seed: int = 0, force: bool = False, progress=None,
                       **parameters) -> dict:
    """Render ``slices`` phantom slices (``pipeline.phantom.render_phantom``'s ``parameters``, the radii
    from ``stack_radii``, seeds ``seed + k``) and write the stack (module docstring); returns the truth."""
    import nibabel as nib

    from elastomap.pipeline.phantom import install, render_phantom

    if slices < 1:
        raise ValueError(f"--stack needs at least one slice, got {slices}")
    if "endo_radius_mm" in parameters or "epi_radius_mm" in parameters:
        raise ValueError("--stack sets each slice's radii (base to apex); leave out --endo-radius and --epi-radius")
    out = Path(out)
    if out.exists() and (not out.is_dir() or any(out.iterdir())) and not force and not _is_stack(out):
        raise ValueError(f"{out} exists and is not a phantom stack written by elastomap: choose a new folder, or add "
                         f"--force to write the stack's files into it ({', '.join(STACK_ENTRIES)} are replaced, nothing "
                         "else there is touched)")
    levels = stack_levels(slices)
    renders = []
    for k, (endo, epi) in enumerate(stack_radii(slices)):
        renders.append(render_phantom(endo_radius_mm=endo, epi_radius_mm=epi, seed=seed + k, **parameters))
        if progress is not None:
            progress(k + 1, slices)
    first = renders[0].params
    spacing, interval = first["spacing_mm"], first["frame_interval_s"]
    cine = np.stack([r.study.magnitude for r in renders], axis=0)  # (Z, T, H, W)
    truth = {"description": STACK_DESCRIPTION, "slice_gap_mm": SLICE_GAP_MM, "levels": levels,
             "anterior_insertion_deg": DRAWN_ANTERIOR_INSERTION_DEG,
             "infarct_fraction": {str(n): f for n, f in infarct_segments(
                 [r.study.myocardium_mask[0] for r in renders], [r.infarct for r in renders], levels,
                 np.array(first["center_mm"]) / spacing).items()}}
    make_folder(out.parent, "folder")
    tmp = Path(tempfile.mkdtemp(prefix=f".{out.name}.", suffix=".partial", dir=out.parent))
    try:
        affine = stack_affine(spacing, slices)
        image = nib.Nifti1Image(np.transpose(cine, (3, 2, 0, 1)).astype(np.float32), affine)  # (X=W, Y=H, Z, T)
        image.header.set_xyzt_units("mm", "sec")
        image.header["pixdim"][4] = interval
        nib.save(image, str(tmp / "cine.nii.gz"))
        from elastomap.pipeline.dicom_writer import write_cine_stack

        corners = nib.affines.apply_affine(affine, [[0, 0, k] for k in range(slices)])  # RAS of each first pixel
        write_cine_stack(tmp / "dicom", cine, spacing_mm=spacing, frame_interval_s=interval,
                         positions_lps=corners * np.array([-1.0, -1.0, 1.0]), thickness_mm=SLICE_THICKNESS_MM,
                         velocity=np.stack([r.study.velocity for r in renders], axis=0),
                         venc_mm_s=max(r.study.venc_mm_s for r in renders))
        scar = np.stack([r.infarct for r in renders], axis=0).astype(np.uint8)  # (Z, H, W)
        nib.save(nib.Nifti1Image(np.transpose(scar, (2, 1, 0)), affine), str(tmp / "infarct_mask.nii.gz"))
        (tmp / "truth").mkdir()
        (tmp / "truth" / "segments.json").write_text(json.dumps(truth, indent=2))
        (tmp / "truth" / "slices.json").write_text(json.dumps(
            [{"slice": k, "level": level, **r.params} for k, (level, r) in enumerate(zip(levels, renders))], indent=2))
        write_stack_preview(tmp / "preview.png", renders, levels, spacing)
        install(tmp, out, STACK_ENTRIES)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return truth


def _is_stack(folder: Path) -> bool:
    try:
        return json.loads((folder / "truth" / "segments.json").read_text()).get("description") == STACK_DESCRIPTION
    except (OSError, ValueError):
        return False


def write_stack_preview(path: Path, renders: list, levels: list[str], spacing: float) -> None:
    """Frame 0 of every slice with its infarct outlined, base to apex."""
    from matplotlib.figure import Figure

    from elastomap.pipeline.figures import INFARCT_COLOR

    fig = Figure(figsize=(2.6 * len(renders), 2.9), layout="constrained")
    axes = np.atleast_1d(fig.subplots(1, len(renders)))
    for k, (ax, rendered, level) in enumerate(zip(axes, renders, levels)):
        ax.imshow(rendered.study.magnitude[0], cmap="gray")
        if rendered.infarct.any():
            ax.contour(rendered.infarct, [0.5], colors=INFARCT_COLOR, linewidths=1.0)
        ax.set_title(f"slice {k}: {level}, r {rendered.params['endo_radius_mm']:.0f} mm", fontsize="small")
        ax.axis("off")
    fig.suptitle(f"phantom stack, {SLICE_GAP_MM:g} mm apart (infarct outlined); spacing {spacing:g} mm",
                 fontsize="small")
    fig.savefig(path, dpi=100)
