"""Maps in the scanner's geometry: a report's (H, W) maps as NIfTI files that open over the original DICOM
series in 3D Slicer or ITK-SNAP (SPEC section 12).

A DICOM slice's pixel (row r, column c) lies at P = IPP + c dc F_row + r dr F_col (LPS mm; F_row, F_col the
two triplets of ImageOrientationPatient, dr and dc the row and column spacings). The NIfTI volume holds the
map as data[i, j, 0] = map[j, i] (i the column, j the row), so its affine is that of (i, j, k) to P, turned
from LPS to NIfTI's RAS (x and y negated), with the slice normal F_row x F_col as the third axis. A stack's
volume (after ``run --all-slices``) takes the step between its slices' positions as the third axis.
"""
from __future__ import annotations

import json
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


def stack_affine(orientations: list, positions: list, spacing_mm) -> np.ndarray:
    """The RAS affine of a stack's volume (i column, j row, k slice in the given order) from its slices'
    ImageOrientationPatient and ImagePositionPatient (LPS): the first slice's in-plane axes, and the
    mean step between consecutive slices' positions as the third axis. ValueError where the slices'
    orientations differ (not one stack)."""
    first = np.asarray(orientations[0], dtype=np.float64)
    if any(not np.allclose(o, first, atol=1e-3) for o in orientations):
        raise ValueError("the slices have different orientations: not one stack, no single volume")
    affine = slice_affine(first, positions[0], spacing_mm)
    if len(positions) > 1:
        steps = np.diff(np.asarray(positions, dtype=np.float64), axis=0)
        affine[:3, 2] = np.diag([-1.0, -1.0, 1.0]) @ steps.mean(axis=0)
    return affine


def write_stack_niftis(folder: Path, slice_folders: list, names=("stiffness_map", "contractility_map")) -> list[str]:
    """``folder/NAME.nii.gz``: the volume (W, H, K) of every slice folder's ``report/NAME.npy`` (NaN for a
    slice without one) in the stack's geometry; [] where the slices carry no DICOM geometry."""
    infos = [json.loads((f / "load" / "study.json").read_text()) if (f / "load" / "study.json").exists() else None
             for f in slice_folders]
    if not infos or any(i is None or not (i.get("slice") or {}).get("orientation") or
                        not (i.get("slice") or {}).get("position") for i in infos):
        return []
    import nibabel as nib

    affine = stack_affine([i["slice"]["orientation"] for i in infos], [i["slice"]["position"] for i in infos],
                          infos[0]["spacing_mm"])
    written = []
    for name in names:
        maps = [f / "report" / f"{name}.npy" for f in slice_folders]
        if not any(m.exists() for m in maps):
            continue
        shape = next(np.load(m).shape for m in maps if m.exists())
        volume = np.stack([np.load(m).T if m.exists() else np.full(shape[::-1], np.nan) for m in maps], axis=2)
        image = nib.Nifti1Image(volume.astype(np.float32), affine)
        image.header.set_xyzt_units("mm")
        nib.save(image, str(folder / f"{name}.nii.gz"))
        written.append(f"{name}.nii.gz")
    return written
