"""Maps in the scanner's geometry: a report's (H, W) maps as NIfTI files that open over the original DICOM
series in 3D Slicer or ITK-SNAP (SPEC section 12).

A DICOM slice's pixel (row r, column c) lies at P = IPP + c dc F_row + r dr F_col (LPS mm; F_row, F_col the
two triplets of ImageOrientationPatient, dr and dc the row and column spacings). The NIfTI volume holds the
map as data[i, j, 0] = map[j, i] (i the column, j the row), so its affine is that of (i, j, k) to P, turned
from LPS to NIfTI's RAS (x and y negated), with the slice normal F_row x F_col as the third axis. A stack's
volume (after ``run --all-slices``) takes the step between its slices' positions as the third axis.

A NIfTI input's maps go back onto its own voxel grid and affine (the loader's display flips undone, the
slice at its own k), so that they also compare voxel by voxel with the input.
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


def _save(path: Path, data: np.ndarray, affine: np.ndarray, space_unit: str) -> Path:
    import nibabel as nib

    image = nib.Nifti1Image(np.asarray(data, dtype=np.float32), affine)
    image.header.set_xyzt_units(space_unit if space_unit != "unknown" else "mm")
    nib.save(image, str(path))
    return Path(path)


def nifti_voxels(value_map: np.ndarray, slice_info: dict) -> np.ndarray:
    """A displayed (H, W) map as the NIfTI input's voxel slice (X, Y): the loader's flips undone
    (``scanner.NiftiLayout.frame``)."""
    shown = np.asarray(value_map)[::-1 if slice_info["flip_rows"] else 1, ::-1 if slice_info["flip_cols"] else 1]
    return shown.T


def _nifti_input(slice_info: dict | None) -> bool:
    return bool(slice_info) and slice_info.get("nifti_affine") is not None


def _has_dicom_geometry(slice_info: dict | None) -> bool:
    return bool(slice_info) and slice_info.get("orientation") is not None and slice_info.get("position") is not None


def write_report_niftis(folder: Path, slice_info: dict | None, spacing_mm, maps: dict) -> list[str]:
    """``NAME.nii.gz`` in ``folder`` for each (H, W) map of ``maps`` where the study is a DICOM or NIfTI slice
    with its geometry; the names written ([] for a study folder, which has none)."""
    if _nifti_input(slice_info):
        affine = np.asarray(slice_info["nifti_affine"], dtype=np.float64) @ _translation_k(slice_info["index"])
        unit, voxels = slice_info["nifti_space_unit"], lambda value_map: nifti_voxels(value_map, slice_info)
    elif _has_dicom_geometry(slice_info):
        affine = slice_affine(slice_info["orientation"], slice_info["position"], spacing_mm)
        unit, voxels = "mm", lambda value_map: np.asarray(value_map).T
    else:
        return []
    written = []
    for name, value_map in maps.items():
        if value_map is not None:
            _save(folder / f"{name}.nii.gz", voxels(value_map)[:, :, None], affine, unit)
            written.append(f"{name}.nii.gz")
    return written


def _translation_k(k: int) -> np.ndarray:
    shift = np.eye(4)
    shift[2, 3] = float(k)
    return shift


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
    """``folder/NAME.nii.gz``: the volume of every slice folder's ``report/NAME.npy`` (NaN for a slice
    without one) in the stack's geometry: a NIfTI input's own grid and affine (each slice at its k), or for
    DICOM (W, H, K) in slice order (``stack_affine``); [] where the slices carry no geometry."""
    studies = [json.loads((f / "load" / "study.json").read_text()) if (f / "load" / "study.json").exists() else {}
               for f in slice_folders]
    infos = [study.get("slice") for study in studies]
    if not infos or not all(_nifti_input(i) for i in infos) and not all(_has_dicom_geometry(i) for i in infos):
        return []
    nifti = _nifti_input(infos[0])
    affine = (np.asarray(infos[0]["nifti_affine"]) if nifti else
              stack_affine([i["orientation"] for i in infos], [i["position"] for i in infos], studies[0]["spacing_mm"]))
    written = []
    for name in names:
        found = [np.load(m) if m.exists() else None for m in (f / "report" / f"{name}.npy" for f in slice_folders)]
        if all(m is None for m in found):
            continue
        shape = next(m.shape for m in found if m is not None)
        slices = [np.full(shape, np.nan) if m is None else m for m in found]
        if nifti:
            volume = np.full(tuple(infos[0]["nifti_shape"]) + (infos[0]["count"],), np.nan, dtype=np.float32)
            for info, value_map in zip(infos, slices):
                volume[:, :, info["index"]] = nifti_voxels(value_map, info)
            _save(folder / f"{name}.nii.gz", volume, affine, infos[0]["nifti_space_unit"])
        else:
            _save(folder / f"{name}.nii.gz", np.stack([m.T for m in slices], axis=2), affine, "mm")
        written.append(f"{name}.nii.gz")
    return written
