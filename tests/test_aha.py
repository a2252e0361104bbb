"""The AHA segments (``stages.aha``): numbering from the RV insertion, levels along the long axis, the RV
found beside the septum on a realistic phantom, and the stack's ``OUT/aha/`` files."""
import numpy as np
import pytest

from elastomap.stages.aha import SEGMENT_NAMES, anterior_direction_deg, levels_of, rv_insertions, segment_of
from elastomap.stages.phantom.anatomy import wall_region

DIRECTIONS = np.array([270.0, 210.0, 150.0, 90.0, 30.0, 330.0])  # the six mid-ventricular segments' centres


def test_segments_follow_the_aha_order_from_the_anterior_insertion_in_the_radiological_display():
    mid = segment_of(DIRECTIONS, "mid", 240.0)
    assert list(mid) == [7, 8, 9, 10, 11, 12]
    assert [SEGMENT_NAMES[n].split()[1] for n in mid] == [wall_region(a) for a in DIRECTIONS]  # the phantom's names
    assert list(segment_of(DIRECTIONS, "basal", 240.0)) == [1, 2, 3, 4, 5, 6]
    # Apex: four 90-degree segments, the septal one centred on the septum (180 here).
    assert list(segment_of(np.array([270.0, 180.0, 90.0, 0.0]), "apical", 240.0)) == [13, 14, 15, 16]
    # A mirrored image runs the other way round: the same anatomy, the same numbers.
    assert list(segment_of(np.mod(-DIRECTIONS, 360), "mid", np.mod(-240.0, 360), septum_sense=+1)) == [7, 8, 9, 10, 11, 12]
    with pytest.raises(ValueError, match="level must be one of"):
        segment_of(DIRECTIONS, "septal", 240.0)


def test_levels_are_thirds_of_the_stack_with_the_base_at_the_larger_cavity():
    positions = np.arange(9) * 10.0
    areas = np.linspace(2500, 500, 9)  # the cavity narrows towards the apex
    assert levels_of(positions, areas) == ["basal"] * 3 + ["mid"] * 3 + ["apical"] * 3
    assert levels_of(positions, areas[::-1]) == ["apical"] * 3 + ["mid"] * 3 + ["basal"] * 3
    assert levels_of([5.0], [900.0]) == ["mid"]


def test_the_anterior_direction_comes_from_the_dicom_orientation():
    assert anterior_direction_deg([1, 0, 0, 0, 1, 0]) == pytest.approx(270.0)  # rows along x, columns along y: up
    assert anterior_direction_deg([1, 0, 0, 0, -1, 0]) == pytest.approx(90.0)  # flipped vertically
    assert anterior_direction_deg(None) == 270.0


@pytest.fixture(scope="module")
def realistic(tmp_path_factory):
    import imageio.v3 as iio

    from elastomap.pipeline.phantom import make_phantom

    path = tmp_path_factory.mktemp("rv") / "study"
    make_phantom(path, frames=3, realistic=True, seed=8)
    magnitude = iio.imread(sorted((path / "magnitude").glob("*.png"))[0]).astype(float)
    return magnitude, iio.imread(path / "myocardium_mask.png") > 0


def test_the_rv_is_found_beside_the_septum_and_its_anterior_insertion_numbers_the_segments(realistic):
    magnitude, wall = realistic
    found = rv_insertions(magnitude, wall, (1.0, 1.0))
    # The phantom's RV lies against the septal side (180 degrees), the anterior insertion above it.
    assert found is not None and found.source == "image" and found.septum_sense == -1
    assert 200 <= found.anterior_deg <= 260 and 100 <= found.inferior_deg <= 160, found
    assert list(segment_of(DIRECTIONS, "mid", found.anterior_deg, found.septum_sense)) == [7, 8, 9, 10, 11, 12]


def ring_image(rv_from_deg=None, rv_to_deg=None):
    """A synthetic slice (1 mm pixels): bright LV pool r < 20 mm, grey wall to 30 mm, dark around; with
    angles, a bright RV crescent 30-45 mm out between them."""
    yy, xx = np.mgrid[:128, :128] - 64.0
    r, angle = np.hypot(xx, yy), np.mod(np.degrees(np.arctan2(yy, xx)), 360)
    image = np.where(r < 20, 1.0, np.where(r < 30, 0.4, 0.1))
    wall = (r >= 20) & (r < 30)
    if rv_from_deg is not None:
        image[(r >= 30.5) & (r < 45) & (angle >= rv_from_deg) & (angle <= rv_to_deg)] = 0.95
    return image, wall


def test_a_bright_crescent_against_the_wall_is_the_rv_and_a_thin_bright_band_is_not():
    image, wall = ring_image(120, 240)
    found = rv_insertions(image, wall, (1.0, 1.0))
    assert found.anterior_deg == pytest.approx(240, abs=3) and found.inferior_deg == pytest.approx(120, abs=3)
    assert found.anterior_end_deg == pytest.approx(240, abs=3)
    plain, wall = ring_image()
    assert rv_insertions(plain, wall, (1.0, 1.0)) is None
    fat = plain.copy()
    yy, xx = np.mgrid[:128, :128] - 64.0
    fat[(np.hypot(xx, yy) >= 30) & (np.hypot(xx, yy) < 32)] = 0.9  # epicardial fat: bright, 2 mm
    assert rv_insertions(fat, wall, (1.0, 1.0)) is None


@pytest.mark.slow
def test_batch_over_stacks_writes_every_studys_segment_table(tmp_path):
    """``batch --all-slices`` gains each study's AHA table (``cohort_segments.csv``); the stack run itself, its
    files and volumes are checked end to end in tests/test_phantom_stack.py."""
    import csv

    import imageio.v3 as iio
    import pydicom

    from elastomap.pipeline.cli import main
    from elastomap.pipeline.phantom import make_phantom
    from tests.test_scanner import write_dicom

    study = tmp_path / "study"
    make_phantom(study, size=72, spacing=1.4, frames=10, realistic=True, seed=9)
    dicom = tmp_path / "dicom"
    dicom.mkdir()
    uid = pydicom.uid.generate_uid()
    for k in range(2):  # two slices 8 mm apart, the phantom's frames in each
        for t, file in enumerate(sorted((study / "magnitude").glob("*.png"))):
            write_dicom(dicom / f"s{k}t{t}.dcm", iio.imread(file).astype(np.uint16), series_uid=uid,
                        instance=1 + t + 10 * k, trigger=20.0 + 40.0 * t, z=8.0 * k, spacing=(1.4, 1.4))
    assert main(["batch", str(dicom), "--all-slices", "--out", str(tmp_path / "cohort"), "--workers", "2", "-q"]) == 0
    with open(tmp_path / "cohort" / "cohort_segments.csv", newline="") as handle:
        table = list(csv.DictReader(handle))
    assert [(row["study"], int(row["segment"])) for row in table] == [("dicom", n) for n in range(1, 17)]
    assert {"level", "stiffness_median", "n_elements", "n_slices", "poorly_identified"} <= set(table[0])

def test_levels_can_be_given_per_slice_index_and_bad_forms_say_the_expected_one():
    from elastomap.pipeline.aha import parse_levels

    assert parse_levels("basal=0-1,mid=2-3,apical=4") == {0: "basal", 1: "basal", 2: "mid", 3: "mid", 4: "apical"}
    for bad, message in (("base=0-3", "basal=0-3,mid=4-7"), ("mid=5-2", "runs backwards"),
                         ("mid=1-3,apical=3", "two levels"), ("", "no level given")):
        with pytest.raises(ValueError, match=message):
            parse_levels(bad)


def test_segment_one_starts_a_septum_from_the_sharp_inferior_junction_not_at_the_tapering_anterior_horn():
    # The RV deep (15 mm) from 120 to 190 degrees, then a horn thinning to 2 mm at 240: the arc's own
    # anterior end stops where the horn gets thinner than RV_MIN_DEPTH_MM, segment 1 still starts at 240.
    image, wall = ring_image(120, 240)
    yy, xx = np.mgrid[:128, :128] - 64.0
    r, angle = np.hypot(xx, yy), np.mod(np.degrees(np.arctan2(yy, xx)), 360)
    depth = np.where(angle <= 190, 15.0, 15.0 - 13.0 * (angle - 190) / 50)
    image[(r >= 30.5) & (r < 45) & (angle >= 120) & (angle <= 240) & (r >= 30.5 + depth)] = 0.1
    found = rv_insertions(image, wall, (1.0, 1.0))
    assert found.inferior_deg == pytest.approx(120, abs=3)
    assert found.anterior_end_deg < 225  # the horn's thin tip is not seen as RV
    assert found.anterior_deg == pytest.approx(240, abs=3)
