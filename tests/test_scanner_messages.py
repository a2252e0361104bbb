"""What scanner input tells the user: why files were not read, how slices are named, what --slice-location matched.

Synthetic files come from the writers of tests/test_scanner.py; every expected index, position and reason follows
from how the files were written (and, for pydicom's own reason, from pydicom itself), not from the reader.
"""
import json
import re

import imageio.v3 as iio
import numpy as np
import pydicom
import pytest
from pydicom.uid import generate_uid

from elastomap.pipeline.cli import main
from elastomap.pipeline.load import load_study
from elastomap.pipeline.scanner import NIFTI_BASIS, NORMAL_BASIS, TAG_BASIS, inspect_study
from elastomap.pipeline.sequence import StudyError
from tests.test_scanner import PHASES, nifti_cine, pattern, save_nifti, write_cine, write_dicom

NORMAL_MM = (-10.0, 0.0, 10.0)  # z of ImagePositionPatient, the normal being +z: 10 mm apart
TAG_MM = (57.0, 50.0, 43.0)  # SliceLocation, as a GE scanner writes it: another axis, 7 mm apart, decreasing
CORRUPT_SEQUENCE = b"\x08\x00\x05\x11SQ\x00\x00\xff\xff\xff\xff\xfe\xff\x00\xe0\x00\x00\x00"  # an item cut short


def write_stack(folder, tags=TAG_MM, normal=NORMAL_MM):
    """Three slices x PHASES phases whose SliceLocation tags differ from their positions along the normal."""
    folder.mkdir(parents=True)
    uid = generate_uid()
    for s, (z, tag) in enumerate(zip(normal, tags)):
        for t in range(PHASES):
            write_dicom(folder / f"s{s}t{t}.dcm", pattern(s, t), series_uid=uid, instance=1 + t + PHASES * s,
                        trigger=20.0 + 40.0 * t, z=z, SliceLocation=tag)
    return folder


def pydicom_reason(path):
    """What pydicom itself raises reading ``path`` as DICOM without the marker."""
    try:
        pydicom.dcmread(path, stop_before_pixels=True, force=True)
    except Exception as error:  # whichever pydicom raises is the reason to show
        return f"{type(error).__name__}: {error}"
    pytest.fail(f"pydicom reads {path}: the test needs bytes it refuses")


def error_line(capsys, argv):
    """stderr of a CLI call that must exit 2 with one line."""
    assert main(argv) == 2
    err = capsys.readouterr().err.strip()
    assert "\n" not in err, err
    return err


# --------------------------------------------------------------------------- files that are not read (item 6)


def test_a_folder_of_jpegs_and_unreadable_dicom_counts_each_kind_and_names_an_example_and_its_reason(tmp_path, capsys):
    folder = tmp_path / "photos"
    folder.mkdir()
    rng = np.random.default_rng(0)
    for k in range(10):
        iio.imwrite(folder / f"photo{k:02d}.jpg", rng.integers(0, 255, (16, 16, 3), dtype=np.uint8))
    (folder / "a_cut.dcm").write_bytes(CORRUPT_SEQUENCE)
    (folder / "b_noise.dcm").write_bytes(rng.bytes(300))
    reason = pydicom_reason(folder / "a_cut.dcm")
    for argv in (["run", str(folder), "--out", str(tmp_path / "out"), "-q"], ["inspect-study", str(folder)]):
        err = error_line(capsys, argv)
        assert "found 12 files: 10 .jpg (e.g. photo00.jpg: JPEG is not supported: convert" in err
        assert f"2 unreadable as DICOM (e.g. a_cut.dcm: {reason})" in err
    assert not (tmp_path / "out").exists()


def test_a_dicom_file_without_an_image_and_a_stray_file_are_told_apart(tmp_path):
    folder = tmp_path / "d"
    folder.mkdir()
    ds = pydicom.dcmread(write_dicom(folder / "no_rows.dcm", pattern(0, 0), series_uid=generate_uid()))
    del ds.Rows, ds.Columns
    ds.save_as(folder / "no_rows.dcm")
    (folder / "notes.txt").write_text("scan protocol")
    with pytest.raises(StudyError) as caught:
        load_study(folder)
    message = str(caught.value)
    assert "found 2 files: " in message
    assert "1 DICOM without an image (e.g. no_rows.dcm: MR Image Storage, no Rows / Columns" in message
    assert "1 .txt (e.g. notes.txt: not DICOM: no 'DICM' marker" in message


def test_a_single_jpeg_file_and_an_empty_folder_say_why(tmp_path, capsys):
    photo = tmp_path / "heart.jpeg"
    iio.imwrite(photo, np.zeros((8, 8), dtype=np.uint8))
    err = error_line(capsys, ["run", str(photo), "--out", str(tmp_path / "out"), "-q"])
    assert f"{photo} is not a study folder" in err and "heart.jpeg: JPEG is not supported" in err
    empty = tmp_path / "empty"
    empty.mkdir()
    (empty / ".DS_Store").write_bytes(b"\0")
    assert "found no files (hidden files and folders are skipped)" in error_line(capsys, ["inspect-study", str(empty)])


# --------------------------------------------------------------------------- slices named 0-based (item 13)


def test_inspect_study_names_the_default_slice_as_slice_takes_it_and_labels_both_positions(tmp_path):
    folder = write_stack(tmp_path / "d")
    text = inspect_study(folder)
    assert f"slices 0..2: {NORMAL_BASIS} -10.00 .. 10.00 mm, step 10.00 mm" in text
    assert f"slices 0..2: {TAG_BASIS} 57.00 .. 43.00 mm, step -7.00 mm" in text
    assert (f"default: series 1, slice 1 (0-based, of 0..2), the middle one, {NORMAL_BASIS} 0.00 mm, "
            f"{TAG_BASIS} 50.00 mm") in text
    assert "--slice-location MM takes either" in text
    default, chosen = load_study(folder), load_study(folder, slice=1)
    np.testing.assert_array_equal(default.magnitude, chosen.magnitude)  # the slice named is the one --slice 1 reads


def test_inspect_study_of_a_nifti_names_the_default_slice_0_based(tmp_path):
    path = save_nifti(tmp_path / "c.nii.gz", nifti_cine(Z=3), np.diag([2.0, 3.0, 8.0, 1.0]), step=40.0)
    text = inspect_study(path)
    assert "default: slice 1 (0-based, of 0..2), the middle one" in text
    assert f"slices 0..2: {NIFTI_BASIS} 0.00 .. 16.00 mm, step 8.00 mm" in text


# --------------------------------------------------------------------------- --slice-location (item 19)


@pytest.mark.parametrize("location, index, basis", [
    (43.0, 2, TAG_BASIS),  # a SliceLocation value copied from a header
    (0.0, 1, NORMAL_BASIS),  # a position along the normal, as inspect-study prints it
    (14.9, 2, NORMAL_BASIS),  # 4.9 mm from slice 2, within half the 10 mm spacing
    (53.4, 1, TAG_BASIS),  # 3.4 mm from slice 1's tag, within half the 7 mm step
])
def test_slice_location_matches_the_tag_or_the_normal_position_and_says_which(tmp_path, location, index, basis):
    seq = load_study(write_stack(tmp_path / "d"), slice_location_mm=location)
    assert seq.slice_info["index"] == index and seq.slice_info["matched_basis"] == basis
    assert seq.slice_info["chosen_by"] == "--slice-location"
    assert f"matched slice {index} (0-based, of 0..2) on {basis}: it lies at {NORMAL_BASIS} {NORMAL_MM[index]:.2f} mm, "\
           f"{TAG_BASIS} {TAG_MM[index]:.2f} mm" in seq.warnings[0]


@pytest.mark.parametrize("location", [15.1, 80.0, -15.1, 39.4])
def test_a_slice_location_beyond_half_the_spacing_on_every_basis_exits_2_listing_both(tmp_path, capsys, location):
    folder = write_stack(tmp_path / "d")
    out = tmp_path / "out"
    err = error_line(capsys, ["run", str(folder), "--out", str(out), "--until", "load", "--slice-location", str(location)])
    assert f"--slice-location {location:g} mm is farther than half the slice spacing from every slice" in err
    assert f"slices 0..2 lie at: {NORMAL_BASIS} -10.00, 0.00, 10.00 mm; {TAG_BASIS} 57.00, 50.00, 43.00 mm" in err
    assert not out.exists()


def test_overlapping_bases_take_the_one_matched_exactly_else_refuse_as_ambiguous(tmp_path):
    folder = write_stack(tmp_path / "d", tags=(8.0, 1.0, -6.0))  # tag 7 mm apart, overlapping the normal positions
    exact = load_study(folder, slice_location_mm=-6.0)  # tag of slice 2; also 4 mm from slice 0 along the normal
    assert (exact.slice_info["index"], exact.slice_info["matched_basis"]) == (2, TAG_BASIS)
    both = load_study(folder, slice_location_mm=0.5)  # slice 1 on both
    assert both.slice_info["index"] == 1 and both.slice_info["matched_basis"] == f"{NORMAL_BASIS} and {TAG_BASIS}"
    with pytest.raises(StudyError, match=rf"-7 mm is ambiguous: it is near slice 0 on {NORMAL_BASIS} \(-10.00 mm\) "
                                         rf"but slice 2 on SliceLocation \(0020,1041\) \(-6.00 mm\)"):
        load_study(folder, slice_location_mm=-7.0)


def test_a_slice_location_tag_alike_on_every_slice_is_no_basis(tmp_path):
    # Read as a basis, the tag would match slice 0 exactly, as the normal position matches slice 1.
    seq = load_study(write_stack(tmp_path / "d", tags=(0.0, 0.0, 0.0)), slice_location_mm=0.0)
    assert (seq.slice_info["index"], seq.slice_info["matched_basis"]) == (1, NORMAL_BASIS)


def test_without_image_position_the_tag_is_the_only_basis(tmp_path):
    folder = tmp_path / "d"
    write_cine(folder, slices=(0, 1), ImagePositionPatient=None)  # SliceLocation -10 and 30
    seq = load_study(folder, slice_location_mm=-10.0)
    assert (seq.slice_info["index"], seq.slice_info["matched_basis"]) == (0, TAG_BASIS)
    assert seq.slice_info["position_basis"] == TAG_BASIS


def test_the_matched_basis_reaches_study_json_and_the_log(tmp_path, capsys):
    out = tmp_path / "out"
    assert main(["run", str(write_stack(tmp_path / "d")), "--out", str(out), "--until", "load",
                 "--slice-location", "57"]) == 0
    study = json.loads((out / "load" / "study.json").read_text())
    assert study["slice"]["index"] == 0 and study["slice"]["matched_basis"] == TAG_BASIS
    printed = capsys.readouterr().out
    assert "slice 0 (0-based, of 0..2)" in printed and f"matched slice 0 (0-based, of 0..2) on {TAG_BASIS}" in printed


def test_a_nifti_slice_location_matches_the_affine_position_only_within_half_the_slice_step(tmp_path):
    affine = np.array([[2.0, 0, 0, -10], [0, -3.0, 0, 20], [0, 0, 8.0, 30], [0, 0, 0, 1]])  # slices at 30, 38, 46 mm
    path = save_nifti(tmp_path / "cine.nii.gz", nifti_cine(), affine, step=40.0)
    seq = load_study(path, slice_location_mm=50.0)
    assert (seq.slice_info["index"], seq.slice_info["matched_basis"]) == (2, NIFTI_BASIS)
    with pytest.raises(StudyError, match=rf"50.5 mm is farther .*slices 0..2 lie at: {re.escape(NIFTI_BASIS)} 30.00, "
                                         rf"38.00, 46.00 mm"):
        load_study(path, slice_location_mm=50.5)
