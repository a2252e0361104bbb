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
