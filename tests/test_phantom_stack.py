"""The phantom stack (``elastomap phantom --stack``): slices narrowing to the apex, written as phase-contrast
DICOM and NIfTI in one geometry with the infarct's label volume, read back exactly; and end to end, the
infarct's AHA segments are the stiffest and the least contractile."""
import json

import numpy as np
import pytest

from elastomap.pipeline.load import load_study
from elastomap.pipeline.phantom_stack import make_phantom_stack, stack_radii


@pytest.fixture(scope="module")
def small_stack(tmp_path_factory):
    out = tmp_path_factory.mktemp("stack") / "phantom"
    truth = make_phantom_stack(out, slices=3, size=72, spacing=1.4, frames=8, seed=4, cycle=True, realistic=True)
    return out, truth


def test_the_rings_narrow_and_thin_from_base_to_apex():
    radii = stack_radii(4)
    assert radii[0] == (25.0, 35.0) and radii[-1] == pytest.approx((13.75, 21.75))
    assert all(a[0] > b[0] and a[1] - a[0] >= b[1] - b[0] for a, b in zip(radii, radii[1:]))


def test_the_dicom_stack_reads_back_the_rendered_frames_and_velocities(small_stack):
    out, truth = small_stack
    slices = json.loads((out / "truth" / "slices.json").read_text())
    # DICOM sorts by position along the normal (the apex first here); the basal slice is the highest.
    apex = load_study(out / "dicom", slice=0)
    base = load_study(out / "dicom", slice=2)
    assert apex.velocity is not None and apex.velocity.shape == (8, 2, 72, 72)
    assert base.slice_info["location_mm"] - apex.slice_info["location_mm"] == pytest.approx(20.0)
    nifti = load_study(out / "cine.nii.gz", slice=0)  # NIfTI keeps k: slice 0 the base
    assert nifti.slice_info["position"] == pytest.approx(base.slice_info["position"], abs=1e-6)
    np.testing.assert_allclose(nifti.magnitude, base.magnitude, atol=2e-4)  # 16-bit DICOM against float32
    # The phase images hold velocity to a 12-bit step of 2 VENC / 4095 (VENC from the fastest slice).
    venc = max(s["venc_mm_s"] for s in slices)
    step = 2 * venc / 4095
    assert np.abs(base.velocity).max() > 10 * step
    assert np.all(np.isfinite(base.velocity)) and truth["levels"] == ["basal", "mid", "apical"]


def test_the_infarct_label_volume_lands_on_each_slices_infarct(small_stack):
    out, truth = small_stack
    for k in range(3):
        sequence = load_study(out / "dicom", slice=k, infarct_mask=str(out / "infarct_mask.nii.gz"))
        nifti = load_study(out / "cine.nii.gz", slice=2 - k, infarct_mask=str(out / "infarct_mask.nii.gz"))
        assert sequence.infarct_mask.sum() > 50
        np.testing.assert_array_equal(sequence.infarct_mask, nifti.infarct_mask)
    # Segments 5 and 11 (inferolateral, basal and mid) hold the 45 +- 40 degree infarct for the most part.
    fractions = {int(k): v for k, v in truth["infarct_fraction"].items()}
    assert {n for n, f in fractions.items() if f >= 0.5} == {5, 11}
    assert all(fractions[n] == 0 for n in (1, 2, 3, 7, 8, 9, 13, 14))


def test_a_stack_refuses_radii_and_a_foreign_folder(tmp_path):
    with pytest.raises(ValueError, match="leave out --endo-radius"):
        make_phantom_stack(tmp_path / "s", slices=2, endo_radius_mm=20.0)
    (tmp_path / "mine").mkdir()
    (tmp_path / "mine" / "notes.txt").write_text("keep")
    with pytest.raises(ValueError, match="not a phantom stack"):
        make_phantom_stack(tmp_path / "mine", slices=2)
    # With --force only the stack's own entries are written there: the user's file stays.
    make_phantom_stack(tmp_path / "mine", slices=1, size=72, spacing=1.4, frames=4, force=True)
    assert (tmp_path / "mine" / "notes.txt").read_text() == "keep"
    assert (tmp_path / "mine" / "cine.nii.gz").exists() and (tmp_path / "mine" / "dicom").is_dir()
    make_phantom_stack(tmp_path / "mine", slices=1, size=72, spacing=1.4, frames=4)  # now ours: rewritten freely
    assert (tmp_path / "mine" / "notes.txt").exists()


@pytest.mark.slow
def test_the_stack_run_finds_the_infarcts_segments_through_the_scanner_geometry(tmp_path):
    """End to end on three phase-contrast slices (one per level): the infarct mask read through the DICOM and
    NIfTI geometry, the RV orientation and the levels put each segment's infarct fraction where the phantom
    drew it, and the infarct's segments are the least contractile and stiffer than the remote wall's median.
    (That they are the stiffest of all, which one slice per level does not always give with tracked motion,
    is measured on six-slice stacks by ``scripts/eval_aha.py``.)"""
    import csv

    import nibabel as nib

    from elastomap.pipeline.cli import main

    study = tmp_path / "phantom"
    assert main(["phantom", str(study), "--stack", "3", "--seed", "30"]) == 0
    out = tmp_path / "out"
    assert main(["run", str(study / "dicom"), "--all-slices", "--infarct-mask", str(study / "infarct_mask.nii.gz"),
                 "--out", str(out), "--workers", "2", "-q"]) == 0
    truth = {int(k): v for k, v in json.loads((study / "truth" / "segments.json").read_text())["infarct_fraction"].items()}
    record = json.loads((out / "aha" / "aha.json").read_text())
    assert [s["level"] for s in record["slices"]] == ["apical", "mid", "basal"]  # DICOM order: the apex lowest
    rows = {row["segment"]: row for row in record["segments"]}
    for number, fraction in truth.items():  # within the pixel/element rasterisation and the insertion's error
        assert rows[number]["infarct_fraction"] == pytest.approx(fraction, abs=0.15), number
    scar = [n for n, f in truth.items() if f >= 0.5]
    remote = [n for n, f in truth.items() if f == 0]
    assert max(rows[n]["contractility_median"] for n in scar) < min(rows[n]["contractility_median"] for n in remote)
    assert min(rows[n]["stiffness_median"] for n in scar) > np.median([rows[n]["stiffness_median"] for n in remote])
    assert (out / "aha" / "bullseye.png").stat().st_size > 10_000
    with open(out / "aha" / "segments.csv", newline="") as handle:
        table = list(csv.DictReader(handle))
    assert [int(row["segment"]) for row in table] == list(range(1, 17))
    assert {"level", "stiffness_median", "stiffness_iqr", "contractility_median", "n_elements", "n_slices",
            "poorly_identified", "infarct_fraction"} <= set(table[0])
    # The stack's maps as one volume in the DICOM geometry: slice k is slice-k's map, 10 mm apart.
    volume = nib.load(out / "aha" / "stiffness_map.nii.gz")
    assert volume.shape == (112, 112, 3)
    np.testing.assert_allclose(np.abs(volume.affine[:3, 2]), [0.0, 0.0, 10.0], atol=1e-6)
    for k in range(3):
        own = np.load(out / f"slice-{k:02d}" / "report" / "stiffness_map.npy")
        np.testing.assert_array_equal(np.nan_to_num(np.asarray(volume.dataobj)[:, :, k].T, nan=-1),
                                      np.nan_to_num(own, nan=-1))
