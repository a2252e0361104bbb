"""``--infarct-mask MASK.nii.gz``: an infarct (scar) label volume in the scanner's coordinates, e.g. drawn on a
late-gadolinium series in 3D Slicer or ITK-SNAP, read onto a cine slice's pixels.

Each pixel's centre (``slice_info`` orientation and position: LPS mm, DICOM's convention, which the loader
also gives NIfTI input) is carried into the mask's voxel indices by the inverse of its affine and takes the
nearest voxel's label (nonzero = infarct). A pixel farther than half a voxel from the mask's grid along any
axis is outside it; a slice none of whose pixels lies in the mask's volume gets no mask (its scores are
skipped, with a note), so that one mask of the scar's slices serves a whole cine stack.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np

from elastomap.pipeline.nifti_maps import slice_affine
from elastomap.pipeline.scanner import SPACE_UNITS_MM
from elastomap.pipeline.sequence import StudyError


def pixel_positions_ras(slice_info: dict, shape, spacing_mm) -> np.ndarray:
    """The RAS positions (H, W, 3) in mm of a slice's pixel centres: the DICOM slice affine of
    ``nifti_maps.slice_affine`` (IPP + c dc F_row + r dr F_col, LPS) at every (column, row)."""
    affine = slice_affine(slice_info["orientation"], slice_info["position"], spacing_mm)
    rows, cols = np.meshgrid(np.arange(shape[0]), np.arange(shape[1]), indexing="ij")
    return cols[..., None] * affine[:3, 0] + rows[..., None] * affine[:3, 1] + affine[:3, 3]


def read_mask_volume(path: Path):
    """The mask's labels (X, Y, Z) and its affine in mm (nibabel); StudyError naming what to fix."""
    import nibabel as nib

    try:
        image = nib.load(str(path))
    except Exception as error:  # nibabel raises several kinds for a corrupt or foreign file
        raise StudyError(f"--infarct-mask {path} cannot be read as NIfTI ({type(error).__name__}: {error})") from error
    data = np.asarray(image.dataobj)
    while data.ndim > 3 and data.shape[-1] == 1:
        data = data[..., 0]
    if data.ndim == 2:
        data = data[:, :, None]
    if data.ndim != 3:
        raise StudyError(f"--infarct-mask {path} has shape {image.shape}; give one label volume (X, Y, Z), not a series")
    unit = SPACE_UNITS_MM.get(image.header.get_xyzt_units()[0], 1.0)
    return data, np.diag([unit, unit, unit, 1.0]) @ np.asarray(image.affine, dtype=np.float64)


def sample_infarct_mask(path: Path, slice_info: dict | None, shape, spacing_mm) -> tuple[np.ndarray | None, str]:
    """The infarct mask (H, W) bool of a slice from the label volume at ``path``, or None, and a note saying
    how much of the slice it covered."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"--infarct-mask {path} does not exist")
    if not slice_info or slice_info.get("orientation") is None or slice_info.get("position") is None:
        raise StudyError("--infarct-mask needs the slice's position in the scanner, which this input lacks "
                         "(a study folder takes infarct_mask.png on its own grid instead)")
    labels, affine = read_mask_volume(path)
    ras = pixel_positions_ras(slice_info, shape, spacing_mm)
    voxel = np.linalg.solve(affine, np.concatenate([ras, np.ones(ras.shape[:2] + (1,))], axis=-1)
                            .reshape(-1, 4).T)[:3].T.reshape(ras.shape)
    nearest = np.rint(voxel).astype(int)
    inside = np.all((nearest >= 0) & (nearest < np.array(labels.shape)), axis=-1)
    if not inside.any():
        return None, f"--infarct-mask {path.name} does not cover this slice: its infarct scores are skipped"
    mask = np.zeros(shape, dtype=bool)
    hit = nearest[inside]
    mask[inside] = labels[hit[:, 0], hit[:, 1], hit[:, 2]] != 0
    return mask, (f"--infarct-mask {path.name}: {100 * inside.mean():.0f} % of the slice inside the mask's volume, "
                  f"{int(mask.sum())} infarct pixels")
