"""Maps in the scanner's geometry: a report's (H, W) maps as NIfTI files that open over the original DICOM
series in 3D Slicer or ITK-SNAP (SPEC section 12).

A DICOM slice's pixel (row r, column c) lies at P = IPP + c dc F_row + r dr F_col (LPS mm; F_row, F_col the
two triplets of ImageOrientationPatient, dr and dc the row and column spacings). The NIfTI volume holds the
map as data[i, j, 0] = map[j, i] (i the column, j the row), so its affine is that of (i, j, k) to P, turned
from LPS to NIfTI's RAS (x and y negated), with the slice normal F_row x F_col as the third axis.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np


def slice_affine(orientation, position, spacing_mm, thickness_mm: float = 1.0) -> np.ndarray:
    """The (4, 4) RAS affine of voxel (i = column, j = row, k) of a DICOM slice (``orientation`` (6,),
    ``position`` (3,) LPS mm, ``spacing_mm`` (row, column))."""
    o = np.asarray(orientation, dtype=np.float64)
    row_dir, col_dir = o[:3], o[3:]
    dr, dc = float(spacing_mm[0]), float(spacing_mm[1])
    lps = np.eye(4)
    lps[:3, 0] = row_dir * dc
    lps[:3, 1] = col_dir * dr
    lps[:3, 2] = np.cross(row_dir, col_dir) * thickness_mm
    lps[:3, 3] = np.asarray(position, dtype=np.float64)
    return np.diag([-1.0, -1.0, 1.0, 1.0]) @ lps


def write_map_nifti(path: Path, value_map: np.ndarray, affine: np.ndarray) -> Path:
    """``value_map`` (H, W) (NaN outside the wall) as a float32 NIfTI (W, H, 1) with ``affine``."""
    import nibabel as nib

    data = np.asarray(value_map, dtype=np.float32).T[:, :, None]
    image = nib.Nifti1Image(data, affine)
    image.header.set_xyzt_units("mm")
    nib.save(image, str(path))
    return Path(path)


def write_report_niftis(folder: Path, slice_info: dict | None, spacing_mm, maps: dict) -> list[str]:
    """``NAME.nii.gz`` in ``folder`` for each (H, W) map of ``maps`` where the study is a DICOM slice with its
    geometry; the names written ([] otherwise: a study folder or a NIfTI input has no DICOM geometry here)."""
    if not slice_info or slice_info.get("orientation") is None or slice_info.get("position") is None:
        return []
    affine = slice_affine(slice_info["orientation"], slice_info["position"], spacing_mm)
    written = []
    for name, value_map in maps.items():
        if value_map is not None:
            write_map_nifti(folder / f"{name}.nii.gz", value_map, affine)
            written.append(f"{name}.nii.gz")
    return written
