"""Maps in the scanner's geometry: the report's NIfTI maps land on the DICOM slice's own pixel positions."""
import json
from pathlib import Path

import numpy as np
import pytest

from elastomap.pipeline.cli import main
from elastomap.pipeline.nifti_maps import slice_affine

SAMPLE = Path(__file__).resolve().parents[1] / "sample_data" / "phantom_default"


def oblique_orientation(a_deg=25.0, b_deg=40.0):
    a, b = np.radians(a_deg), np.radians(b_deg)
    row = np.array([np.cos(a), np.sin(a), 0.0])
    col = np.array([-np.sin(a) * np.cos(b), np.cos(a) * np.cos(b), np.sin(b)])
    return np.concatenate([row, col])


def dicom_position(orientation, position, spacing, rows, cols):
    """The DICOM standard's pixel positions (LPS mm): IPP + c dc F_row + r dr F_col."""
    o = np.asarray(orientation)
    return (np.asarray(position)[None] + cols[:, None] * spacing[1] * o[None, :3]
            + rows[:, None] * spacing[0] * o[None, 3:])


def test_the_affine_maps_each_pixel_to_its_dicom_position_in_ras():
    orientation, position, spacing = oblique_orientation(), np.array([-31.0, 12.5, 80.0]), (1.3, 0.9)
    affine = slice_affine(orientation, position, spacing)
    rows, cols = np.array([0, 5, 17, 100]), np.array([0, 9, 3, 60])
    ras = (affine @ np.stack([cols, rows, np.zeros(4), np.ones(4)]))[:3].T
    lps = dicom_position(orientation, position, spacing, rows, cols)
    np.testing.assert_allclose(ras, lps * np.array([-1, -1, 1]), atol=1e-9)


@pytest.mark.skipif(not SAMPLE.exists(), reason="sample_data/phantom_default is not in this checkout")
def test_the_report_maps_reload_onto_the_dicom_wall_within_half_a_pixel(tmp_path):
    import imageio.v3 as iio
    import nibabel as nib
    import pydicom

    from tests.test_scanner import write_dicom

    orientation, spacing = oblique_orientation(), (1.0, 1.0)
    dicom = tmp_path / "dicom"
    dicom.mkdir()
    uid = pydicom.uid.generate_uid()
    for t, file in enumerate(sorted((SAMPLE / "magnitude").iterdir())[:8]):
        write_dicom(dicom / f"t{t}.dcm", iio.imread(file).astype(np.uint16), series_uid=uid, instance=1 + t,
                    trigger=20.0 + 40.0 * t, z=42.0, orientation=tuple(orientation), spacing=spacing)
    out = tmp_path / "out"
    assert main(["run", str(dicom), "--out", str(out), "-q"]) == 0
    report = json.loads((out / "report" / "report.json").read_text())
    assert "stiffness_map.nii.gz" in report["nifti"]
    image = nib.load(out / "report" / "stiffness_map.nii.gz")
    data = np.asarray(image.dataobj)[:, :, 0]  # (columns, rows)
    stiffness_map = np.load(out / "report" / "stiffness_map.npy")
    np.testing.assert_array_equal(np.nan_to_num(data.T, nan=-1), np.nan_to_num(stiffness_map, nan=-1))
    cols, rows = np.nonzero(np.isfinite(data))
    ras = nib.affines.apply_affine(image.affine, np.column_stack([cols, rows, np.zeros_like(cols)]))
    header = pydicom.dcmread(dicom / "t0.dcm")
    lps = dicom_position(header.ImageOrientationPatient, header.ImagePositionPatient, header.PixelSpacing, rows, cols)
    error = np.linalg.norm(ras * np.array([-1, -1, 1]) - lps, axis=1)
    assert error.max() < 0.5 * min(spacing), error.max()  # exact in fact: the same geometry


def oblique_nifti_affine():
    """An oblique RAS affine whose i axis runs towards the patient's right (so the loader reverses columns)."""
    a = np.radians(20.0)
    affine = np.eye(4)
    affine[:3, 0] = 1.3 * np.array([np.cos(a), np.sin(a), 0.0])     # i: right-ish
    affine[:3, 1] = 1.1 * np.array([np.sin(a), -np.cos(a), 0.2])    # j: posterior-ish
    affine[:3, 2] = 6.0 * np.cross(affine[:3, 0] / 1.3, affine[:3, 1] / np.linalg.norm(affine[:3, 1]))
    affine[:3, 3] = [-40.0, 25.0, 12.0]
    return affine


def test_a_nifti_slice_gets_the_dicom_geometry_of_its_displayed_pixels(tmp_path):
    import nibabel as nib

    from elastomap.pipeline.infarct_masks import pixel_positions_ras
    from elastomap.pipeline.load import load_study
    from tests.test_scanner import nifti_cine, save_nifti

    affine = oblique_nifti_affine()
    data = nifti_cine(X=7, Y=5, Z=3, T=4)
    path = save_nifti(tmp_path / "cine.nii.gz", data, affine, step=40.0)
    sequence = load_study(path, slice=1)
    assert sequence.slice_info["flip_cols"] and not sequence.slice_info["flip_rows"]
    # Each displayed pixel's position from the slice's orientation and position is that of the voxel it shows.
    ras = pixel_positions_ras(sequence.slice_info, sequence.magnitude.shape[1:], sequence.spacing_mm)
    i, j = np.meshgrid(np.arange(7), np.arange(5), indexing="xy")  # (rows = j, cols = i) before the loader's flip
    shown_i = i[:, ::-1]
    voxels = nib.affines.apply_affine(affine, np.stack([shown_i, j, np.ones_like(j)], axis=-1))
    np.testing.assert_allclose(ras, voxels, atol=1e-6)


def test_the_maps_of_a_nifti_input_go_back_onto_its_own_voxel_grid(tmp_path):
    import nibabel as nib

    from elastomap.pipeline.load import load_study
    from elastomap.pipeline.nifti_maps import write_report_niftis
    from tests.test_scanner import nifti_cine, save_nifti

    affine = oblique_nifti_affine()
    data = nifti_cine(X=7, Y=5, Z=3, T=4)
    sequence = load_study(save_nifti(tmp_path / "cine.nii.gz", data, affine, step=40.0), slice=2)
    shown = sequence.magnitude[0]  # a "map" that is the displayed frame itself
    written = write_report_niftis(tmp_path, sequence.slice_info, sequence.spacing_mm, {"stiffness_map": shown})
    assert written == ["stiffness_map.nii.gz"]
    image = nib.load(tmp_path / "stiffness_map.nii.gz")
    # Voxel (i, j, 0) of the map sits where the input's voxel (i, j, 2) is, and holds that voxel's frame-0 value.
    np.testing.assert_allclose(image.affine[:3, :3], affine[:3, :3], atol=1e-6)
    np.testing.assert_allclose(image.affine[:3, 3], nib.affines.apply_affine(affine, [0, 0, 2]), atol=1e-6)
    values = np.asarray(image.dataobj)[:, :, 0]
    np.testing.assert_allclose(values / values.max(), data[:, :, 2, 0] / data[:, :, 2, 0].max(), rtol=1e-5)


def test_an_infarct_mask_on_another_grid_is_read_at_the_slices_pixel_positions(tmp_path):
    import nibabel as nib

    from elastomap.pipeline.infarct_masks import pixel_positions_ras, sample_infarct_mask

    orientation, position, spacing = oblique_orientation(), np.array([-31.0, 12.5, 80.0]), (1.0, 1.0)
    info = {"orientation": list(orientation), "position": list(position)}
    shape = (40, 50)
    ras = pixel_positions_ras(info, shape, spacing)
    # The scar: a disc of 8 mm radius around one pixel's position, drawn on an axial 0.5 mm grid.
    centre = ras[20, 30]
    mask_affine = np.diag([0.5, 0.5, 0.5, 1.0])
    mask_affine[:3, 3] = centre - 25.0
    grid = np.stack(np.meshgrid(*(np.arange(100),) * 3, indexing="ij"), axis=-1)
    world = nib.affines.apply_affine(mask_affine, grid)
    labels = (np.linalg.norm(world - centre, axis=-1) <= 8.0).astype(np.uint8)
    nib.save(nib.Nifti1Image(labels, mask_affine), tmp_path / "scar.nii.gz")
    mask, note = sample_infarct_mask(tmp_path / "scar.nii.gz", info, shape, spacing)
    expected = np.linalg.norm(ras - centre, axis=-1) <= 8.0
    # Nearest voxels: only pixels within half a mask voxel of the disc's edge can differ.
    edge = np.abs(np.linalg.norm(ras - centre, axis=-1) - 8.0) < 0.5 * np.sqrt(3) * 0.5
    assert mask.sum() > 150 and np.all(mask[~edge] == expected[~edge]), note
    # A mask volume that misses the slice gives no mask, and says so.
    far = mask_affine.copy()
    far[:3, 3] += 500.0
    nib.save(nib.Nifti1Image(labels, far), tmp_path / "far.nii.gz")
    mask, note = sample_infarct_mask(tmp_path / "far.nii.gz", info, shape, spacing)
    assert mask is None and "does not cover" in note
