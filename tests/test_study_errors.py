"""``load_study`` rejects every malformed study folder (SPEC section 4) with a message naming the file."""
import json
import math
import shutil

import imageio.v3 as iio
import numpy as np
import pytest

from elastomap.pipeline.cli import main
from elastomap.pipeline.load import load_study
from elastomap.pipeline.phantom import make_phantom
from elastomap.pipeline.sequence import WRAP_FRACTION_LIMIT, StudyError, check_velocity_not_wrapped, wrap_fraction
from elastomap.stages.phantom.render import wrap_phase
from elastomap.stages.velocity_encoding import encode_velocity_png

T, N = 4, 16
VENC = 10.0


def write_study(root, *, kind="npy", velocity=None, meta=None, rng=0):
    """A tiny valid study: T frames of N x N, magnitude and optionally velocity as .npy or 16-bit PNG."""
    rng = np.random.default_rng(rng)
    root.mkdir(parents=True, exist_ok=True)
    base = {"pixel_spacing_mm": [1.0, 1.0], "frame_interval_s": 0.04, "venc_mm_s": VENC,
            "pressure_kpa": [0.0, 0.5, 1.0, 1.5]}
    (root / "meta.json").write_text(json.dumps({**base, **(meta or {})}))
    magnitude = 0.2 + rng.random((T, N, N))
    write_frames(root / "magnitude", magnitude, kind, scale=65535 / 1.5)
    if velocity is not None:
        v = 0.3 * VENC * np.sin(np.linspace(0, np.pi, N))[None, None, :] * np.ones((T, 2, N, N))
        for c, axis in enumerate("xy"):
            if velocity == "png":
                write_frames(root / f"velocity_{axis}", encode_velocity_png(v[:, c], VENC), "raw-png")
            else:
                write_frames(root / f"velocity_{axis}", v[:, c], "npy")
    return root


def write_frames(folder, frames, kind, scale=1.0):
    folder.mkdir(parents=True, exist_ok=True)
    for t, frame in enumerate(frames):
        if kind == "npy":
            np.save(folder / f"frame_{t:03d}.npy", frame)
        elif kind == "png":
            iio.imwrite(folder / f"frame_{t:03d}.png", np.clip(np.rint(frame * scale), 0, 65535).astype(np.uint16))
        else:
            iio.imwrite(folder / f"frame_{t:03d}.png", frame)


def edit_meta(study, **changes):
    meta = json.loads((study / "meta.json").read_text())
    meta.update(changes)
    for key, value in changes.items():
        if value is None:
            del meta[key]
    (study / "meta.json").write_text(json.dumps(meta))


def rejects(study, *words, error=StudyError):
    with pytest.raises(error) as caught:
        load_study(study)
    message = str(caught.value)
    for word in words:
        assert str(word) in message, (word, message)
    return message


# --------------------------------------------------------------------------- the valid baseline


@pytest.mark.parametrize("kind, velocity", [("npy", "npy"), ("png", "png"), ("png", None)])
def test_a_valid_tiny_study_loads_with_normalised_magnitude_and_decoded_velocity(tmp_path, kind, velocity):
    seq = load_study(write_study(tmp_path / "s", kind=kind, velocity=velocity))
    assert seq.magnitude.shape == (T, N, N) and seq.magnitude.dtype == np.float32
    assert abs(np.percentile(seq.magnitude, 99.5) - 1.0) < 1e-6
    np.testing.assert_allclose(seq.times, 0.04 * np.arange(T))
    if velocity is None:
        assert seq.velocity is None and seq.venc_mm_s is None
    else:
        expected = 0.3 * VENC * np.sin(np.linspace(0, np.pi, N))
        # 16-bit encoding: one step is 2 VENC / 65535 = 3e-4 mm/s
        np.testing.assert_allclose(seq.velocity[2, 0, 5], expected, atol=1e-3)
        assert seq.venc_mm_s == (VENC if velocity == "png" else None)


def test_load_study_writes_nothing_on_success_or_failure(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    good = write_study(tmp_path / "good", velocity="png")
    bad = write_study(tmp_path / "bad", velocity="png", meta={"pressure_kpa": [0.0]})
    before = sorted((p, p.stat().st_mtime_ns) for p in tmp_path.rglob("*"))
    load_study(good)
    rejects(bad, "pressure_kpa")
    assert sorted((p, p.stat().st_mtime_ns) for p in tmp_path.rglob("*")) == before


def _nan_frame(study):
    frame = np.load(study / "magnitude" / "frame_002.npy")
    frame[3, 4] = np.nan
    np.save(study / "magnitude" / "frame_002.npy", frame)
    return study / "magnitude" / "frame_002.npy", "NaN"


def _odd_shape(study):
    np.save(study / "magnitude" / "frame_001.npy", np.ones((N + 2, N)))
    return "frame_001.npy", "shape"


def _short_pressure(study):
    edit_meta(study, pressure_kpa=[0.0, 1.0])
    return study / "meta.json", "pressure_kpa"


def _missing_key(study):
    edit_meta(study, pixel_spacing_mm=None)
    return study / "meta.json", "pixel_spacing_mm"


def _bad_interval(study):
    edit_meta(study, frame_interval_s=-1)
    return study / "meta.json", "frame_interval_s"


@pytest.mark.parametrize("breakage", [_nan_frame, _odd_shape, _short_pressure, _missing_key, _bad_interval])
def test_the_cli_reports_a_bad_study_on_one_line_with_exit_code_2_and_writes_nothing(tmp_path, capsys, breakage):
    study = write_study(tmp_path / "s", velocity="npy")
    culprit, words = breakage(study)
    out = tmp_path / "out"
    assert main(["run", str(study), "--out", str(out), "-q"]) == 2
    err = capsys.readouterr().err.strip()
    assert "\n" not in err and str(culprit) in err and words in err, err
    assert not out.exists()


# --------------------------------------------------------------------------- folder and meta.json


def test_a_missing_study_folder_is_file_not_found_naming_it(tmp_path):
    rejects(tmp_path / "nowhere", tmp_path / "nowhere", error=FileNotFoundError)


def test_a_file_given_as_the_study_is_rejected(tmp_path):
    path = tmp_path / "study.zip"
    path.write_bytes(b"PK")
    rejects(path, path, "not a study folder")


def test_a_missing_meta_json_is_file_not_found_naming_it(tmp_path):
    study = write_study(tmp_path / "s")
    (study / "meta.json").unlink()
    rejects(study, study / "meta.json", "pixel_spacing_mm", error=FileNotFoundError)


def test_invalid_json_reports_line_and_column(tmp_path):
    study = write_study(tmp_path / "s")
    (study / "meta.json").write_text('{\n  "pixel_spacing_mm": [1, 1],\n  "frame_interval_s": 0.04,,\n}')
    rejects(study, study / "meta.json", "not valid JSON", "line 3, column 28")


def test_meta_json_that_is_not_utf8_is_rejected(tmp_path):
    study = write_study(tmp_path / "s")
    (study / "meta.json").write_bytes(b'{"description": "\xff\xfe"}')
    rejects(study, study / "meta.json", "UTF-8")


def test_meta_json_that_is_not_an_object_is_rejected(tmp_path):
    study = write_study(tmp_path / "s")
    (study / "meta.json").write_text("[1.0, 1.0]")
    rejects(study, study / "meta.json", "not an object")


@pytest.mark.parametrize("key", ["pixel_spacing_mm", "frame_interval_s"])
def test_a_missing_required_key_is_named(tmp_path, key):
    study = write_study(tmp_path / "s")
    edit_meta(study, **{key: None})
    rejects(study, study / "meta.json", key)


def test_image_encoded_velocity_without_venc_is_rejected(tmp_path):
    study = write_study(tmp_path / "s", velocity="png")
    edit_meta(study, venc_mm_s=None)
    rejects(study, study / "meta.json", "venc_mm_s")


def test_npy_velocity_needs_no_venc(tmp_path):
    study = write_study(tmp_path / "s", velocity="npy")
    edit_meta(study, venc_mm_s=None)
    assert load_study(study).velocity.shape == (T, 2, N, N)


@pytest.mark.parametrize("key, value", [
    ("pixel_spacing_mm", [1.0]), ("pixel_spacing_mm", [1.0, -1.0]), ("pixel_spacing_mm", [1.0, 0]),
    ("pixel_spacing_mm", "1x1"), ("pixel_spacing_mm", [1.0, "1"]), ("pixel_spacing_mm", [1.0, True]),
    ("pixel_spacing_mm", [1.0, math.inf]),
    ("frame_interval_s", 0), ("frame_interval_s", -0.04), ("frame_interval_s", "0.04"),
    ("frame_interval_s", math.nan), ("frame_interval_s", math.inf), ("frame_interval_s", [0.04]),
    ("venc_mm_s", 0), ("venc_mm_s", -10), ("venc_mm_s", "10"), ("venc_mm_s", math.nan),
    ("reference_frame", "0"), ("reference_frame", 0.5), ("reference_frame", -1),
])
def test_a_wrong_type_or_value_is_named(tmp_path, key, value):
    study = write_study(tmp_path / "s", velocity="png")
    edit_meta(study, **{key: value})  # json writes NaN and Infinity, which Python's reader accepts
    rejects(study, study / "meta.json", key)


def test_a_single_number_spacing_suggests_the_pair(tmp_path):
    study = write_study(tmp_path / "s")
    edit_meta(study, pixel_spacing_mm=1.5)
    rejects(study, "[1.5, 1.5]")


def test_a_reference_frame_other_than_0_keeps_its_unsupported_message(tmp_path):
    study = write_study(tmp_path / "s")
    edit_meta(study, reference_frame=2)
    rejects(study, "reference_frame other than 0 is not supported", "reorder")


# --------------------------------------------------------------------------- frames


def test_a_missing_magnitude_folder_is_file_not_found(tmp_path):
    study = write_study(tmp_path / "s")
    for f in (study / "magnitude").iterdir():
        f.unlink()
    (study / "magnitude").rmdir()
    rejects(study, "magnitude/", error=FileNotFoundError)


def test_a_magnitude_folder_without_frames_is_rejected_naming_what_it_holds(tmp_path):
    study = write_study(tmp_path / "s")
    for f in (study / "magnitude").iterdir():
        f.rename(f.with_suffix(".jpg"))
    rejects(study, study / "magnitude", "no frames", "frame_000.jpg")


@pytest.mark.parametrize("kind", ["png", "npy"])
def test_a_corrupt_frame_file_is_named(tmp_path, kind):
    study = write_study(tmp_path / "s", kind=kind)
    bad = study / "magnitude" / f"frame_002.{kind}"
    if kind == "png":
        bad.write_bytes(b"this is not a PNG at all" * 10)
    else:
        bad.write_bytes(bad.read_bytes()[:-100])  # truncated
    rejects(study, bad, "cannot be read", "replace")


def test_an_npz_archive_named_npy_is_named(tmp_path):
    study = write_study(tmp_path / "s")
    bad = study / "magnitude" / "frame_001.npy"
    with open(bad, "wb") as handle:
        np.savez(handle, a=np.ones((N, N)))
    rejects(study, bad, "cannot be read")


def test_frames_of_mixed_shapes_name_the_first_odd_file_and_both_shapes(tmp_path):
    study = write_study(tmp_path / "s", kind="png")
    iio.imwrite(study / "magnitude" / "frame_002.png", np.full((N, N + 4), 500, np.uint16))
    iio.imwrite(study / "magnitude" / "frame_003.png", np.full((N + 1, N), 500, np.uint16))
    message = rejects(study, "different shapes", "frame_002.png", f"({N}, {N + 4})", f"({N}, {N})")
    assert "frame_003.png" not in message


def test_an_npy_frame_that_is_not_2d_is_named(tmp_path):
    study = write_study(tmp_path / "s")
    np.save(study / "magnitude" / "frame_001.npy", np.ones((N, N, 2)))
    rejects(study, study / "magnitude" / "frame_001.npy", f"({N}, {N}, 2)", "2-D")


def test_a_colour_frame_is_named(tmp_path):
    study = write_study(tmp_path / "s", kind="png")
    iio.imwrite(study / "magnitude" / "frame_001.png", np.zeros((N, N, 3), np.uint8) + 40)
    rejects(study, study / "magnitude" / "frame_001.png", "colour", "grey")


def test_mixed_npy_and_image_frames_are_rejected(tmp_path):
    study = write_study(tmp_path / "s", kind="png")
    (study / "magnitude" / "frame_003.png").unlink()
    np.save(study / "magnitude" / "frame_003.npy", np.ones((N, N)))
    rejects(study, "mixes .npy and image frames", "frame_003.npy")


def test_mixed_bit_depths_are_rejected(tmp_path):
    study = write_study(tmp_path / "s", kind="png")
    iio.imwrite(study / "magnitude" / "frame_002.png", (np.arange(N * N).reshape(N, N) % 200).astype(np.uint8))
    rejects(study, study / "magnitude" / "frame_002.png", "uint8", "uint16")


def test_a_constant_magnitude_frame_is_named(tmp_path):
    study = write_study(tmp_path / "s")
    np.save(study / "magnitude" / "frame_003.npy", np.zeros((N, N)))
    rejects(study, "frame 3", "frame_003.npy", "constant")


@pytest.mark.parametrize("folder", ["magnitude", "velocity_x", "velocity_y"])
def test_nan_or_inf_in_an_npy_frame_names_the_file_and_the_count(tmp_path, folder):
    study = write_study(tmp_path / "s", velocity="npy")
    path = study / folder / "frame_001.npy"
    frame = np.load(path)
    frame[0, :2], frame[5, 5] = np.nan, -np.inf
    np.save(path, frame)
    rejects(study, path, "3 NaN or infinite values")


# --------------------------------------------------------------------------- velocity folders


@pytest.mark.parametrize("present, absent", [("velocity_x", "velocity_y"), ("velocity_y", "velocity_x")])
def test_one_velocity_folder_without_the_other_is_rejected(tmp_path, present, absent):
    study = write_study(tmp_path / "s", velocity="png")
    for f in (study / absent).iterdir():
        f.unlink()
    (study / absent).rmdir()
    rejects(study, study / present, study / absent)


def test_velocity_with_another_frame_count_than_magnitude_is_rejected(tmp_path):
    study = write_study(tmp_path / "s", velocity="png")
    (study / "velocity_y" / "frame_003.png").unlink()
    rejects(study, study / "velocity_y", "3 frames", "holds 4")


def test_velocity_on_another_grid_is_rejected(tmp_path):
    study = write_study(tmp_path / "s", velocity="npy")
    for t in range(T):
        np.save(study / "velocity_x" / f"frame_{t:03d}.npy", np.zeros((N, N + 2)))
    rejects(study, study / "velocity_x", "image grid")


def test_velocity_x_and_y_of_different_kinds_are_rejected(tmp_path):
    study = write_study(tmp_path / "s", velocity="png")
    for t in range(T):
        (study / "velocity_y" / f"frame_{t:03d}.png").unlink()
        np.save(study / "velocity_y" / f"frame_{t:03d}.npy", np.zeros((N, N)))
    rejects(study, "different kinds", "frame_000.npy")


def test_float_velocity_images_are_rejected_as_having_no_full_scale(tmp_path):
    study = write_study(tmp_path / "s", velocity="png")
    for t in range(T):
        (study / "velocity_x" / f"frame_{t:03d}.png").unlink()
        iio.imwrite(study / "velocity_x" / f"frame_{t:03d}.tif", np.zeros((N, N), np.float32))
    rejects(study, study / "velocity_x" / "frame_000.tif", "float32", "8- or 16-bit")


# --------------------------------------------------------------------------- pressure and masks


@pytest.mark.parametrize("pressure, words", [
    ([0.0, 1.0], ["2 values for 4 frames"]),
    ([0.0, 1.0, "2", 3.0], ["pressure_kpa[2]"]),
    ([0.0, None, 2.0, 3.0], ["pressure_kpa[1]"]),
    ([0.0, True, 2.0, 3.0], ["pressure_kpa[1]"]),
    ([0.0, 1.0, math.nan, 3.0], ["pressure_kpa[2]", "finite"]),
    ([0.0, 1.0, 2.0, math.inf], ["pressure_kpa[3]", "finite"]),
    (2.0, ["list of numbers"]),
])
def test_a_bad_pressure_list_is_rejected(tmp_path, pressure, words):
    study = write_study(tmp_path / "s")
    edit_meta(study, pressure_kpa=pressure)
    rejects(study, study / "meta.json", *words)


@pytest.mark.parametrize("name", ["infarct_mask.png", "myocardium_mask.png"])
def test_a_mask_of_the_wrong_shape_is_named(tmp_path, name):
    study = write_study(tmp_path / "s")
    iio.imwrite(study / name, np.full((N + 1, N), 255, np.uint8))
    rejects(study, study / name, f"({N + 1}, {N})", "image grid")


def test_an_empty_myocardium_mask_is_rejected_but_an_empty_infarct_mask_is_fine(tmp_path):
    study = write_study(tmp_path / "s")
    iio.imwrite(study / "infarct_mask.png", np.zeros((N, N), np.uint8))
    assert not load_study(study).infarct_mask.any()
    iio.imwrite(study / "myocardium_mask.png", np.zeros((N, N), np.uint8))
    rejects(study, study / "myocardium_mask.png", "empty")


def test_a_corrupt_mask_is_named(tmp_path):
    study = write_study(tmp_path / "s")
    (study / "myocardium_mask.png").write_bytes(b"\x89PNG broken")
    rejects(study, study / "myocardium_mask.png", "cannot be read")


# --------------------------------------------------------------------------- wrapping


def ring_motion(size=64, peak=8.0, frames=4):
    """Magnitude (T, H, W) of a bright disc in a dim background and a smooth radial velocity (T, 2, H, W)."""
    y, x = np.mgrid[:size, :size] - (size - 1) / 2
    r, radius = np.hypot(x, y), 0.4 * size
    magnitude = np.where(r < radius, 1.0, 0.1) * np.ones((frames, 1, 1))
    speed = peak * np.sin(np.pi * r / radius) * (r < radius)  # zero at the centre and the rim
    ramp = np.sin(np.linspace(0, np.pi, frames))[:, None, None, None]  # (T, 1, 1, 1)
    return magnitude, ramp * np.stack([speed * x, speed * y]) / np.maximum(r, 1)


def phase_encoded(velocity, venc):
    return wrap_phase(np.pi * velocity / venc).astype(np.float64) * venc / np.pi


def test_wrap_fraction_is_zero_for_smooth_motion_below_venc_and_large_for_a_tiny_venc():
    magnitude, velocity = ring_motion()
    peak = np.abs(velocity).max()
    assert wrap_fraction(phase_encoded(velocity, 1.25 * peak), magnitude, 1.25 * peak) == 0.0
    tiny = peak / 100
    fraction = wrap_fraction(phase_encoded(velocity, tiny), magnitude, tiny)
    assert fraction > 1.5 * WRAP_FRACTION_LIMIT  # measured 0.11
    with pytest.raises(StudyError, match=r"velocity wraps almost everywhere.*VENC = .* mm/s"):
        check_velocity_not_wrapped(phase_encoded(velocity, tiny), magnitude, tiny)


def test_wrap_fraction_of_random_phase_is_about_a_quarter():
    # Two independent uniform values on [-V, V] differ by more than V with probability 1/4.
    rng = np.random.default_rng(1)
    velocity = rng.uniform(-1.0, 1.0, (3, 2, 32, 32))
    assert abs(wrap_fraction(velocity, np.ones((3, 32, 32)) + rng.random((3, 32, 32)), 1.0) - 0.25) < 0.03


def test_wrap_fraction_ignores_the_dim_background():
    # Random phase in the background (air) and zero velocity in the bright disc: no wraps counted.
    magnitude, _ = ring_motion()
    rng = np.random.default_rng(2)
    velocity = np.where(magnitude[:, None] > 0.5, 0.0, rng.uniform(-1, 1, (4, 2, 64, 64)))
    assert wrap_fraction(velocity, magnitude, 1.0) == 0.0


@pytest.fixture(scope="module")
def small_phantoms(tmp_path_factory):
    # 64 px at 1.5 mm (the smallest field of view the phantom allows), 4 frames: about 1 s each.
    root = tmp_path_factory.mktemp("phantoms")
    studies = {}
    for name, venc in (("default", None), ("hopeless", 0.1)):
        studies[name] = root / name
        make_phantom(studies[name], size=64, spacing=1.5, frames=4, venc_mm_s=venc)
    return studies


def test_a_rendered_phantom_with_its_default_venc_passes_the_wrap_check(small_phantoms):
    seq = load_study(small_phantoms["default"])
    assert wrap_fraction(seq.velocity, seq.magnitude, seq.venc_mm_s) < 0.1 * WRAP_FRACTION_LIMIT  # measured 0


def test_a_rendered_phantom_with_a_hopeless_venc_is_rejected(small_phantoms):
    study = small_phantoms["hopeless"]
    rejects(study, "velocity wraps almost everywhere", "VENC = 0.1 mm/s", study / "velocity_x",
            "unwrapped .npy velocity")


def test_the_same_phantom_as_npy_velocity_in_mm_s_passes(small_phantoms, tmp_path):
    # The fix the message suggests: unwrapped velocity as .npy (here the truth) needs no wrap check.
    study = tmp_path / "npy"
    shutil.copytree(small_phantoms["hopeless"], study, ignore=shutil.ignore_patterns("velocity_*"))
    truth = np.load(study / "truth" / "velocity.npy").astype(np.float64)
    for c, axis in enumerate("xy"):
        write_frames(study / f"velocity_{axis}", truth[:, c], "npy")
    seq = load_study(study)
    assert seq.venc_mm_s is None and np.allclose(seq.velocity, truth, atol=1e-6)
