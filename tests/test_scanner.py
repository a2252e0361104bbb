"""Scanner input (pipeline/scanner.py): DICOM cine folders and NIfTI cine files read into an ImageSequence.

The synthetic files are written here with pydicom and nibabel, so every expected number (order, spacing,
times, velocity in mm/s, rows / columns of a NIfTI) follows from how they were written, not from the reader.
"""
import json
from pathlib import Path

import imageio.v3 as iio
import nibabel as nib
import numpy as np
import pytest
from pydicom.dataset import Dataset, FileDataset, FileMetaDataset
from pydicom.sequence import Sequence
from pydicom.uid import ExplicitVRLittleEndian, JPEGLSLossless, MRImageStorage, generate_uid

from elastomap.pipeline.cli import main
from elastomap.pipeline.load import load_study
from elastomap.pipeline.scanner import count_slices, inspect_study
from elastomap.pipeline.sequence import StudyError

N = 32
PHASES = 6
STEP_MS = 40.0
FIRST_MS = 15.0
SPACING = (1.5, 1.25)  # (row, col) mm
POSITIONS = {0: -10.0, 1: 30.0}  # slice -> z of ImagePositionPatient (the normal is +z)
SAMPLE = Path(__file__).resolve().parents[1] / "sample_data" / "phantom_default"
SUNNYBROOK = Path(__file__).resolve().parents[2] / "shared" / "data" / "sunnybrook_SC-HF-I-1" / "dicom"
ENHANCED_MR = "1.2.840.10008.5.1.4.1.1.4.1"


def level(slice_, phase):
    """The mean grey value written for a slice and phase: phase order and slice are readable back from it."""
    return 1000.0 + 500.0 * slice_ + 50.0 * phase


def pattern(slice_, phase):
    ramp = np.add.outer(np.arange(N), np.arange(N)).astype(float)  # mean N - 1
    return ramp - ramp.mean() + level(slice_, phase)


def write_dicom(path, pixels, *, series_uid, series_number=1, description="sax cine", instance=1, trigger=None,
                z=0.0, orientation=(1, 0, 0, 0, 1, 0), spacing=SPACING, image_type=("ORIGINAL", "PRIMARY", "M", "ND"),
                bits_stored=16, slope=None, intercept=None, syntax=ExplicitVRLittleEndian, manufacturer="TEST", **tags):
    meta = FileMetaDataset()
    meta.MediaStorageSOPClassUID = MRImageStorage
    meta.MediaStorageSOPInstanceUID = generate_uid()
    meta.TransferSyntaxUID = syntax
    ds = FileDataset(str(path), {}, file_meta=meta, preamble=b"\0" * 128)
    ds.SOPClassUID, ds.SOPInstanceUID = MRImageStorage, meta.MediaStorageSOPInstanceUID
    ds.Modality, ds.Manufacturer = "MR", manufacturer
    ds.SeriesInstanceUID, ds.SeriesNumber, ds.SeriesDescription = series_uid, series_number, description
    ds.InstanceNumber = instance
    ds.ImageType = list(image_type)
    if trigger is not None:
        ds.TriggerTime = trigger
    ds.ImageOrientationPatient = list(orientation)
    ds.ImagePositionPatient = [0.0, 0.0, z]
    ds.SliceLocation = z
    ds.SliceThickness = 8.0
    if spacing is not None:
        ds.PixelSpacing = list(spacing)
    ds.Rows, ds.Columns = pixels.shape
    ds.SamplesPerPixel, ds.PhotometricInterpretation = 1, "MONOCHROME2"
    ds.BitsAllocated, ds.BitsStored, ds.HighBit, ds.PixelRepresentation = 16, bits_stored, bits_stored - 1, 0
    if slope is not None:
        ds.RescaleSlope, ds.RescaleIntercept = slope, intercept
    for keyword, value in tags.items():
        setattr(ds, keyword, value)
    ds.PixelData = np.ascontiguousarray(pixels, dtype="<u2").tobytes()
    if syntax != ExplicitVRLittleEndian:  # an encapsulated (compressed) frame that no decoder here can read
        from pydicom.encaps import encapsulate

        ds.PixelData = encapsulate([b"\xff\x4f" + bytes(64)])
        ds["PixelData"].VR = "OB"
    ds.save_as(path, enforce_file_format=True)
    return path


def write_cine(folder, *, slices=(0, 1), phases=PHASES, series_uid=None, series_number=1, description="sax cine",
               rng=0, drop=(), **options):
    """A cine series: every slice x phase as one file, named at random (some with .dcm, some without)."""
    rng = np.random.default_rng(rng)
    folder.mkdir(parents=True, exist_ok=True)
    series_uid = series_uid or generate_uid()
    cases = [(s, t) for s in slices for t in range(phases)]
    for number, (s, t) in enumerate(cases):
        name = f"IM{rng.integers(1_000_000):06d}{'.dcm' if number % 2 else ''}"
        settings = {"trigger": FIRST_MS + STEP_MS * t, "spacing": SPACING, **options}
        for key in drop:
            settings[key] = None
        write_dicom(folder / name, pattern(s, t), series_uid=series_uid, series_number=series_number,
                    description=description, instance=1 + t + phases * s, z=POSITIONS[s], **settings)
    return folder


@pytest.fixture()
def cine(tmp_path):
    folder = write_cine(tmp_path / "dicom")
    (folder / "notes.txt").write_text("not an image")
    (folder / "DUMMY").write_bytes(b"this is not DICOM at all")
    return folder


def frame_levels(sequence):
    return sequence.magnitude.mean(axis=(1, 2)) / sequence.magnitude.mean(axis=(1, 2))[0]


# --------------------------------------------------------------------------- classic DICOM


def test_a_shuffled_cine_loads_the_middle_slice_in_trigger_time_order(cine):
    seq = load_study(cine)
    assert seq.magnitude.shape == (PHASES, N, N) and seq.magnitude.dtype == np.float32
    assert np.percentile(seq.magnitude, 99.5) == pytest.approx(1.0, abs=1e-6)
    expected = np.array([level(1, t) for t in range(PHASES)]) / level(1, 0)  # slice 1 (z = 30): the middle of 2
    np.testing.assert_allclose(frame_levels(seq), expected, rtol=1e-5)
    assert seq.spacing_mm == SPACING
    np.testing.assert_allclose(seq.times, STEP_MS / 1000 * np.arange(PHASES), atol=1e-12)
    assert seq.velocity is None and seq.pressure_kpa is None and seq.warnings == ()
    info = seq.slice_info
    assert (info["index"], info["count"], info["location_mm"]) == (1, 2, 30.0)
    assert info["series_description"] == "sax cine" and info["trigger_times_ms"][0] == FIRST_MS


@pytest.mark.parametrize("options, index", [({"slice": 0}, 0), ({"slice_location_mm": -3.0}, 0),
                                            ({"slice_location_mm": 49.0}, 1)])
def test_slice_and_slice_location_choose_from_the_stack_sorted_along_the_normal(cine, options, index):
    seq = load_study(cine, **options)
    assert seq.slice_info["index"] == index
    assert frame_levels(seq)[1] == pytest.approx(level(index, 1) / level(index, 0), rel=1e-5)


def test_a_slice_out_of_range_or_both_choices_are_errors(cine):
    with pytest.raises(StudyError, match=r"--slice 2 is out of range.*2 slices \(0 \.\. 1\)"):
        load_study(cine, slice=2)
    with pytest.raises(ValueError, match="not both"):
        load_study(cine, slice=0, slice_location_mm=1.0)


def test_a_second_series_must_be_chosen_and_the_error_lists_both(cine):
    other = generate_uid()
    write_cine(cine, slices=(0,), series_uid=other, series_number=7, description="long axis", rng=1)
    with pytest.raises(StudyError) as caught:
        load_study(cine)
    message = str(caught.value)
    assert "2 magnitude series" in message and "--series" in message
    assert "'sax cine'" in message and "'long axis'" in message and "series 7" in message
    assert load_study(cine, series="7").slice_info["count"] == 1
    assert load_study(cine, series=other).slice_info["series_number"] == 7
    with pytest.raises(StudyError, match="--series '99' names no series"):
        load_study(cine, series="99")


def test_missing_pixel_spacing_names_the_file_and_the_tag(tmp_path):
    folder = write_cine(tmp_path / "d", drop=("spacing",))
    with pytest.raises(StudyError, match=r"IM\d+.* lacks PixelSpacing \(0028,0030\)"):
        load_study(folder)


def test_a_single_phase_is_refused(tmp_path):
    with pytest.raises(StudyError, match="single phase"):
        load_study(write_cine(tmp_path / "d", phases=1))


def test_without_trigger_times_the_order_is_instance_number_and_the_interval_must_be_given(tmp_path):
    folder = write_cine(tmp_path / "d", drop=("trigger",))
    with pytest.raises(StudyError, match=r"IM\d+.* has no TriggerTime \(0018,1060\).*--frame-interval"):
        load_study(folder)
    seq = load_study(folder, frame_interval_s=0.05)
    np.testing.assert_allclose(seq.times, 0.05 * np.arange(PHASES))
    assert np.all(np.diff(frame_levels(seq)) > 0)


def test_a_compressed_file_that_cannot_be_decoded_names_the_file_and_the_transfer_syntax(tmp_path):
    folder = tmp_path / "jpegls"
    folder.mkdir()
    for t in range(2):
        write_dicom(folder / f"f{t}", pattern(0, t), series_uid="1.2.3.5", syntax=JPEGLSLossless, trigger=FIRST_MS + 40 * t,
                    instance=t + 1)
    with pytest.raises(StudyError) as caught:
        load_study(folder)
    message = str(caught.value)
    assert str(folder / "f0") in message and "cannot be decoded" in message
    assert "JPEG-LS Lossless" in message and "1.2.840.10008.1.2.4.80" in message


def test_an_enhanced_multiframe_file_reads_like_the_classic_files(tmp_path):
    rng = np.random.default_rng(3)
    cases = [(s, t) for s in (0, 1) for t in range(PHASES)]
    order = rng.permutation(len(cases))  # frames stored out of order
    meta = FileMetaDataset()
    meta.MediaStorageSOPClassUID, meta.MediaStorageSOPInstanceUID = ENHANCED_MR, generate_uid()
    meta.TransferSyntaxUID = ExplicitVRLittleEndian
    path = tmp_path / "enhanced" / "cine"
    path.parent.mkdir()
    ds = FileDataset(str(path), {}, file_meta=meta, preamble=b"\0" * 128)
    ds.SOPClassUID, ds.SOPInstanceUID = ENHANCED_MR, meta.MediaStorageSOPInstanceUID
    ds.Modality, ds.SeriesInstanceUID, ds.SeriesNumber, ds.SeriesDescription = "MR", generate_uid(), 4, "enhanced cine"
    ds.ImageType = ["ORIGINAL", "PRIMARY", "M", "NONE"]
    ds.Rows, ds.Columns, ds.NumberOfFrames = N, N, len(cases)
    ds.SamplesPerPixel, ds.PhotometricInterpretation = 1, "MONOCHROME2"
    ds.BitsAllocated, ds.BitsStored, ds.HighBit, ds.PixelRepresentation = 16, 16, 15, 0
    measures, plane = Dataset(), Dataset()
    measures.PixelSpacing, measures.SliceThickness = list(SPACING), 8.0
    plane.ImageOrientationPatient = [1, 0, 0, 0, 1, 0]
    shared = Dataset()
    shared.PixelMeasuresSequence, shared.PlaneOrientationSequence = Sequence([measures]), Sequence([plane])
    ds.SharedFunctionalGroupsSequence = Sequence([shared])
    frames = []
    for i in order:
        s, t = cases[i]
        item, position, cardiac, content = Dataset(), Dataset(), Dataset(), Dataset()
        position.ImagePositionPatient = [0.0, 0.0, POSITIONS[s]]
        cardiac.NominalCardiacTriggerDelayTime = FIRST_MS + STEP_MS * t
        content.TemporalPositionIndex = t + 1
        item.PlanePositionSequence = Sequence([position])
        item.CardiacSynchronizationSequence = Sequence([cardiac])
        item.FrameContentSequence = Sequence([content])
        frames.append(item)
    ds.PerFrameFunctionalGroupsSequence = Sequence(frames)
    ds.PixelData = np.stack([pattern(*cases[i]) for i in order]).astype("<u2").tobytes()
    ds.save_as(path, enforce_file_format=True)
    for given in (path.parent, path):  # the folder, or the file itself
        seq = load_study(given, slice=0)
        np.testing.assert_allclose(frame_levels(seq), [level(0, t) / level(0, 0) for t in range(PHASES)], rtol=1e-5)
        assert seq.spacing_mm == SPACING and seq.slice_info["count"] == 2
        np.testing.assert_allclose(seq.times, STEP_MS / 1000 * np.arange(PHASES), atol=1e-12)


# --------------------------------------------------------------------------- phase contrast

VENC_CM_S = 20.0  # = 200 mm/s
STORED_PLUS_HALF, STORED_MINUS_HALF = 3072, 1024  # 12-bit, slope 2, intercept -4096: +-2048 = +-VENC / 2


def write_pc(folder, *, orientation=(1, 0, 0, 0, 1, 0), names=("rl", "ap"), standard=False, venc_in_headers=True):
    """A magnitude series and one phase series per encoding, one slice, Siemens-style values."""
    folder.mkdir(parents=True, exist_ok=True)
    z = 5.0
    series = {"magnitude": generate_uid()}
    for t in range(PHASES):
        write_dicom(folder / f"mag{t}", pattern(0, t), series_uid=series["magnitude"], series_number=10, instance=t + 1,
                    trigger=FIRST_MS + STEP_MS * t, z=z, orientation=orientation, description="pc magnitude")
    stored = {"rl": STORED_PLUS_HALF, "ap": STORED_MINUS_HALF, "in": STORED_PLUS_HALF}
    vectors = {"rl": [1.0, 0.0, 0.0], "ap": [0.0, 1.0, 0.0], "in": [0.0, 0.0, 1.0]}
    for number, name in enumerate(names, start=11):
        uid = generate_uid()
        tags = {}
        if standard:
            encoding = Dataset()
            encoding.VelocityEncodingDirection = vectors[name]
            if venc_in_headers:
                encoding.VelocityEncodingMinimumValue, encoding.VelocityEncodingMaximumValue = -VENC_CM_S, VENC_CM_S
            tags["MRVelocityEncodingSequence"] = Sequence([encoding])
        else:
            tags["SequenceName"] = f"*fl2d1_v{VENC_CM_S:g}{name}"
        for t in range(PHASES):
            pixels = np.full((N, N), stored[name], dtype=np.uint16)
            write_dicom(folder / f"phase_{name}_{t}", pixels, series_uid=uid, series_number=number, instance=t + 1,
                        trigger=FIRST_MS + STEP_MS * t, z=z, orientation=orientation, bits_stored=12, slope=2.0,
                        intercept=-4096.0, image_type=("ORIGINAL", "PRIMARY", "P", "ND"), description=f"pc {name}", **tags)
    return folder


@pytest.mark.parametrize("orientation, expected", [
    ((1, 0, 0, 0, 1, 0), (100.0, -100.0)),   # columns towards +x (left), rows towards +y (posterior)
    ((-1, 0, 0, 0, 1, 0), (-100.0, -100.0)),  # columns towards the patient's right: the rl encoding counts negative
])
def test_a_siemens_phase_pair_gives_known_velocity_in_mm_s_with_the_sign_of_the_image_axes(tmp_path, orientation, expected):
    seq = load_study(write_pc(tmp_path / "pc", orientation=orientation))
    assert seq.velocity.shape == (PHASES, 2, N, N) and seq.velocity.dtype == np.float32
    np.testing.assert_allclose(seq.velocity[:, 0], expected[0], rtol=1e-6)
    np.testing.assert_allclose(seq.velocity[:, 1], expected[1], rtol=1e-6)
    assert seq.venc_mm_s == pytest.approx(10 * VENC_CM_S) and seq.warnings == ()
    assert seq.slice_info["series_number"] == 10 and len(seq.slice_info["velocity_series"]) == 2


def test_standard_velocity_encoding_tags_give_direction_and_venc_else_venc_comes_from_the_setting(tmp_path):
    seq = load_study(write_pc(tmp_path / "std", standard=True))
    np.testing.assert_allclose(seq.velocity[:, 0], 100.0, rtol=1e-6)
    np.testing.assert_allclose(seq.velocity[:, 1], -100.0, rtol=1e-6)
    bare = write_pc(tmp_path / "bare", standard=True, venc_in_headers=False)
    with pytest.raises(StudyError, match=r"phase_.* without a VENC.*\(0018,9217\).*--venc MM_S"):
        load_study(bare)
    seq = load_study(bare, venc=400.0)
    np.testing.assert_allclose(seq.velocity[:, 0], 200.0, rtol=1e-6)  # half of the VENC given
    assert seq.venc_mm_s == 400.0


def test_through_plane_velocity_alone_loads_the_magnitude_with_a_warning(tmp_path):
    seq = load_study(write_pc(tmp_path / "tp", names=("in",)))
    assert seq.velocity is None and seq.venc_mm_s is None
    assert any("through-plane" in w for w in seq.warnings)
    assert any("two phase series" in w for w in seq.warnings)
    half = load_study(write_pc(tmp_path / "one", names=("rl",)))
    assert half.velocity is None and any("only series 11" in w for w in half.warnings)


# --------------------------------------------------------------------------- NIfTI


def nifti_cine(X=6, Y=5, Z=3, T=4):
    """Voxel values that name their (i, j, k, t): 1000 i + 100 j + 10 k + t + 1."""
    i, j, k, t = np.meshgrid(np.arange(X), np.arange(Y), np.arange(Z), np.arange(T), indexing="ij")
    return (1000 * i + 100 * j + 10 * k + t + 1).astype(np.float32)


def save_nifti(path, data, affine, *, time_unit="msec", step=None):
    image = nib.Nifti1Image(data, affine)
    if time_unit is not None:
        image.header.set_xyzt_units("mm", time_unit)
        zooms = list(image.header.get_zooms())
        zooms[-1] = step
        image.header.set_zooms(zooms)
    nib.save(image, path)
    return path


def test_a_4d_nifti_maps_j_to_rows_and_i_to_columns_reversed_towards_left_posterior(tmp_path):
    # i runs towards the patient's right (RAS +x): columns reversed; j towards posterior (RAS -y): rows kept.
    affine = np.array([[2.0, 0, 0, -10], [0, -3.0, 0, 20], [0, 0, 8.0, 30], [0, 0, 0, 1]])
    data = nifti_cine()
    path = save_nifti(tmp_path / "cine.nii.gz", data, affine, step=40.0)
    seq = load_study(path)
    X, Y, Z, T = data.shape
    k = Z // 2
    assert seq.magnitude.shape == (T, Y, X) and seq.spacing_mm == (3.0, 2.0)
    np.testing.assert_allclose(seq.times, 0.04 * np.arange(T), rtol=1e-6)
    expected = data[::-1, :, k, :].transpose(2, 1, 0)  # [t, row = j, col = X - 1 - i]
    np.testing.assert_allclose(seq.magnitude, expected / np.percentile(expected, 99.5), rtol=1e-5)
    assert seq.slice_info["index"] == k and seq.slice_info["count"] == Z
    assert seq.slice_info["location_mm"] == pytest.approx(30.0 + 8.0 * k)
    assert load_study(path, slice_location_mm=31.0).slice_info["index"] == 0
    assert load_study(tmp_path).slice_info["file"] == str(path)  # a folder holding one NIfTI file


def test_an_oblique_3d_nifti_keeps_its_spacing_and_the_identity_affine_is_shown_radiologically(tmp_path):
    angle = np.deg2rad(30)
    rotation = np.array([[np.cos(angle), -np.sin(angle), 0], [np.sin(angle), np.cos(angle), 0], [0, 0, 1]])
    affine = np.eye(4)
    affine[:3, :3] = rotation @ np.diag([1.2, 0.8, 6.0])
    data = nifti_cine(Z=1)[:, :, 0, :]
    seq = load_study(save_nifti(tmp_path / "oblique.nii", data, affine, time_unit=None), frame_interval_s=0.03)
    assert seq.spacing_mm == pytest.approx((0.8, 1.2)) and seq.slice_info["count"] == 1
    np.testing.assert_allclose(seq.times, 0.03 * np.arange(data.shape[-1]))
    # i (30 deg from RAS +x = right) and j (mostly RAS +y = anterior) are both reversed.
    expected = data[::-1, ::-1, :].transpose(2, 1, 0)
    np.testing.assert_allclose(seq.magnitude, expected / np.percentile(expected, 99.5), rtol=1e-5)


def test_a_nifti_without_a_time_axis_is_refused(tmp_path):
    volume = save_nifti(tmp_path / "volume.nii", nifti_cine()[..., 0], np.eye(4), time_unit=None)
    with pytest.raises(StudyError, match=r"volume.nii: no time axis in the header.*--frame-interval"):
        load_study(volume)
    flat = save_nifti(tmp_path / "flat.nii", nifti_cine()[:, :, 0, 0], np.eye(4), time_unit=None)
    with pytest.raises(StudyError, match=r"flat.nii: .*shape \(6, 5\) has no time axis"):
        load_study(flat)
    single = save_nifti(tmp_path / "single.nii", nifti_cine(T=1), np.eye(4), step=40.0)
    with pytest.raises(StudyError, match="holds 1 frame"):
        load_study(single)


# --------------------------------------------------------------------------- inspect-study and the CLI


def test_inspect_study_lists_series_slices_phases_and_the_default_slice(cine, capsys):
    write_pc(cine.parent / "pc")
    text = inspect_study(cine)
    assert "12 images in 12 files (2 other files skipped), 1 series" in text
    assert f"magnitude, {N} x {N} px, spacing 1.500 x 1.250 mm, 2 slices x 6 phases, trigger 15.0-215.0 ms" in text
    assert "default: series 1, slice 1 (0-based, of 0..1), the middle one" in text
    pc = inspect_study(cine.parent / "pc")
    assert "phase contrast: direction [1.0, 0.0, 0.0] (LPS), venc 200 mm/s from SequenceName" in pc
    assert "velocity yes" in pc
    assert main(["inspect-study", str(cine)]) == 0 and "default: series 1" in capsys.readouterr().out


def test_inspect_study_describes_a_nifti_and_a_study_folder(tmp_path):
    path = save_nifti(tmp_path / "c.nii.gz", nifti_cine(), np.diag([2.0, 3.0, 8.0, 1.0]), step=40.0)
    text = inspect_study(path)
    assert "rows = voxel axis j reversed, columns = voxel axis i reversed" in text
    assert "spacing (row, col) 3.000 x 2.000 mm, 3 slices x 4 frames" in text and "0.04 s (pixdim[4] = 40 msec)" in text
    if SAMPLE.exists():
        folder = inspect_study(SAMPLE)
        assert "20 frames of 112 x 112 px" in folder and "velocity: yes" in folder and "pressure: yes" in folder


def test_bad_scanner_input_exits_2_with_one_line(tmp_path, capsys):
    folder = write_cine(tmp_path / "d", drop=("spacing",))
    assert main(["inspect-study", str(tmp_path / "nowhere")]) == 2
    assert main(["run", str(folder), "--out", str(tmp_path / "out"), "-q"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert "does not exist" in err[0] and "PixelSpacing (0028,0030)" in err[1] and len(err) == 2
    assert not (tmp_path / "out").exists()


def test_load_options_are_ignored_with_a_warning_for_a_study_folder(tmp_path):
    if not SAMPLE.exists():
        pytest.skip("sample_data/phantom_default is not in this checkout")
    seq = load_study(SAMPLE, slice=2)
    assert seq.slice_info is None and "slice is ignored for a study folder" in seq.warnings[0]
    assert count_slices(SAMPLE) == 1


# --------------------------------------------------------------------------- the pipeline on DICOM


def phantom_as_dicom(folder):
    """The committed phantom's magnitude frames as a two-slice DICOM cine (slice 1 = the phantom, slice 0 dimmer)."""
    frames = sorted((SAMPLE / "magnitude").iterdir())
    uid = generate_uid()
    folder.mkdir()
    for s, gain in ((0, 0.5), (1, 1.0)):
        for t, file in enumerate(frames):
            image = np.rint(iio.imread(file).astype(float) * gain).astype(np.uint16)
            write_dicom(folder / f"s{s}t{t}.dcm", image, series_uid=uid, instance=1 + t + len(frames) * s,
                        trigger=20.0 + 40.0 * t, z=POSITIONS[s], spacing=(1.0, 1.0))
    return folder


@pytest.mark.skipif(not SAMPLE.exists(), reason="sample_data/phantom_default is not in this checkout")
def test_run_on_magnitude_only_dicom_picks_the_flow_tracker_records_the_slice_and_gives_a_relative_map(tmp_path, capsys):
    dicom = phantom_as_dicom(tmp_path / "dicom")
    out = tmp_path / "out"
    assert main(["run", str(dicom), "--out", str(out)]) == 0
    printed = capsys.readouterr().out
    assert "tracking with --tracker flow" in printed and "slice 1 (0-based, of 0..1)" in printed
    study = json.loads((out / "load" / "study.json").read_text())
    assert study["slice"]["index"] == 1 and study["slice"]["count"] == 2 and study["velocity"] is False
    assert json.loads((out / "track" / "stage.json").read_text())["settings"]["tracker"] == "flow"
    report = json.loads((out / "report" / "report.json").read_text())
    assert report["scale"] == "relative" and report["E_kpa"]["median"] == pytest.approx(75.0)
    assert main(["run", str(dicom), "--out", str(out), "--until", "load", "--slice", "0", "-q"]) == 0
    assert json.loads((out / "load" / "study.json").read_text())["slice"]["index"] == 0  # the load was redone


# --------------------------------------------------------------------------- the real Sunnybrook study


@pytest.mark.skipif(not SUNNYBROOK.exists(), reason=f"the Sunnybrook study is not at {SUNNYBROOK} (../shared/data)")
def test_the_sunnybrook_cine_loads_12_slices_of_20_phases_and_its_middle_slice():
    assert count_slices(SUNNYBROOK) == 12
    seq = load_study(SUNNYBROOK)
    info = seq.slice_info
    assert seq.magnitude.shape == (20, 256, 256) and seq.velocity is None and seq.pressure_kpa is None
    assert seq.spacing_mm == pytest.approx((1.367188, 1.367188))
    assert (info["index"], info["count"]) == (6, 12)
    triggers = np.asarray(info["trigger_times_ms"])
    assert np.all(np.diff(triggers) > 0) and 18 < triggers[0] < 20 and 700 < triggers[-1] < 781
    assert seq.times[0] == 0 and seq.times[1] == pytest.approx(np.median(np.diff(triggers)) / 1000)
    assert info["slice_location_tag"] == pytest.approx(-50.23)  # images 101-120 of the original series
    assert info["files"][0].endswith("101.dcm")


@pytest.mark.skipif(not SUNNYBROOK.exists(), reason=f"the Sunnybrook study is not at {SUNNYBROOK} (../shared/data)")
def test_sunnybrook_slice_location_takes_the_header_tag_or_the_normal_position_and_refuses_neither():
    # Image 101's header: SliceLocation -50.23; its position along the normal is -88.90 (GE's tag steps 6.72 mm).
    by_tag = load_study(SUNNYBROOK, slice_location_mm=-50.23).slice_info
    by_normal = load_study(SUNNYBROOK, slice_location_mm=-88.90).slice_info
    assert (by_tag["index"], by_tag["matched_basis"]) == (6, "SliceLocation (0020,1041)")
    assert (by_normal["index"], by_normal["matched_basis"]) == (6, "position along the slice normal")
    with pytest.raises(StudyError, match=r"64.99 mm is farther than half the slice spacing.*-148.90, .*-90.55, "):
        load_study(SUNNYBROOK, slice_location_mm=64.99)
