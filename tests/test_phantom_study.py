"""``elastomap phantom`` writes a study folder whose truth is self-consistent and physical."""
import json
from pathlib import Path

import imageio.v3 as iio
import numpy as np
import pytest
from scipy.ndimage import map_coordinates

from elastomap.pipeline.cli import main
from elastomap.pipeline.phantom import make_phantom
from elastomap.stages.phantom.physics import ENDO_RADIUS_MM, EPI_RADIUS_MM, NORMAL_KPA, POISSON
from elastomap.stages.velocity_encoding import decode_velocity_png

SAMPLE = Path(__file__).resolve().parents[1] / "sample_data" / "phantom_default"


@pytest.fixture(scope="module")
def study(tmp_path_factory):
    out = tmp_path_factory.mktemp("phantom") / "study"
    make_phantom(out, size=100, frames=8, snr_db=30.0, seed=3)
    return out


def load_truth(path):
    return {name: np.load(path / "truth" / f"{name}.npy").astype(np.float64) if name != "myocardium_mask"
            else np.load(path / "truth" / f"{name}.npy") for name in ("displacement", "velocity", "myocardium_mask", "youngs_modulus")}


def test_study_folder_has_the_spec_layout(study):
    meta = json.loads((study / "meta.json").read_text())
    assert meta["pixel_spacing_mm"] == [1.0, 1.0] and meta["frame_interval_s"] > 0 and meta["venc_mm_s"] > 0
    assert len(meta["pressure_kpa"]) == 8 and meta["pressure_kpa"][0] == 0
    for sub in ("magnitude", "velocity_x", "velocity_y"):
        files = sorted((study / sub).glob("*.png"))
        assert len(files) == 8
        assert iio.imread(files[0]).shape == (100, 100)
    assert (study / "infarct_mask.png").exists() and (study / "myocardium_mask.png").exists()
    truth = load_truth(study)
    assert truth["displacement"].shape == (8, 2, 100, 100) and truth["velocity"].shape == (8, 2, 100, 100)
    assert truth["myocardium_mask"].shape == (8, 100, 100)
    params = json.loads((study / "truth" / "params.json").read_text())
    assert "Lagrangian" in params["truth_displacement"]


def test_truth_velocity_is_the_time_derivative_of_the_lagrangian_displacement(study):
    truth = load_truth(study)
    dt = json.loads((study / "meta.json").read_text())["frame_interval_s"]
    u, v = truth["displacement"], truth["velocity"]
    wall0 = truth["myocardium_mask"][0]
    rows, cols = np.nonzero(wall0)
    errors, scale = [], []
    for t in range(1, 7):
        lagrangian = (u[t + 1, :, rows, cols] - u[t - 1, :, rows, cols]) / (2 * dt)  # (n, 2)
        # Eulerian velocity at the material point's current position (x = col + u_x, y = row + u_y).
        pos = [rows + u[t, 1, rows, cols], cols + u[t, 0, rows, cols]]
        eulerian = np.stack([map_coordinates(v[t, c], pos, order=1) for c in (0, 1)], axis=1)
        interior = map_coordinates(truth["myocardium_mask"][t].astype(float), pos, order=1) > 0.999
        errors.append(np.abs(lagrangian - eulerian)[interior])
        scale.append(np.abs(eulerian[interior]).max())
    errors = np.concatenate(errors)
    # central differences of a smooth filling and bilinear sampling: measured median 1.5 %, 95th pct 5 % of peak
    assert np.median(errors) < 0.05 * max(scale)
    assert np.percentile(errors, 95) < 0.15 * max(scale)


def test_truth_displacement_matches_lame_for_a_homogeneous_circular_ring(tmp_path):
    out = tmp_path / "lame"
    make_phantom(out, size=100, frames=6, infarct_ratio=1.0, snr_db=30.0)
    truth = load_truth(out)
    params = json.loads((out / "truth" / "params.json").read_text())
    p, a, b, E, nu = params["peak_pressure_kpa"], ENDO_RADIUS_MM, EPI_RADIUS_MM, NORMAL_KPA, POISSON
    A = p * a * a * (1 + nu) * (1 - 2 * nu) / (E * (b * b - a * a))
    B = p * a * a * b * b * (1 + nu) / (E * (b * b - a * a))
    cx, cy = params["center_mm"]
    wall = truth["myocardium_mask"][0]
    rows, cols = np.nonzero(wall)
    X, Y = cols - cx, rows - cy
    r = np.hypot(X, Y)
    ur = (truth["displacement"][-1, 0, rows, cols] * X + truth["displacement"][-1, 1, rows, cols] * Y) / r
    exact = A * r + B / r
    assert np.abs(ur - exact).max() < 0.02 * exact.max()


def test_modulus_map_and_infarct_mask_follow_the_sector(study):
    truth = load_truth(study)
    params = json.loads((study / "truth" / "params.json").read_text())
    E = truth["youngs_modulus"]
    wall = truth["myocardium_mask"][0]
    assert np.all(np.isnan(E[~wall])) and np.all(np.isfinite(E[wall]))
    rows, cols = np.nonzero(wall)
    cx, cy = params["center_mm"]
    angle = np.degrees(np.arctan2(rows - cy, cols - cx))
    delta = np.abs((angle - params["infarct_center_deg"] + 180) % 360 - 180)
    half = params["infarct_width_deg"] / 2
    inside, outside = delta < half - 4, delta > half + 4
    assert np.allclose(E[rows[inside], cols[inside]], NORMAL_KPA * params["infarct_ratio"])
    assert np.allclose(E[rows[outside], cols[outside]], NORMAL_KPA)
    infarct = iio.imread(study / "infarct_mask.png") > 0
    assert np.all(infarct[rows[inside], cols[inside]]) and not np.any(infarct[rows[outside], cols[outside]])


def test_decoded_velocity_pngs_match_the_truth_inside_the_wall(study):
    meta = json.loads((study / "meta.json").read_text())
    truth = load_truth(study)
    t = 5
    vx = decode_velocity_png(iio.imread(study / "velocity_x" / f"frame_{t:03d}.png"), meta["venc_mm_s"])
    wall = truth["myocardium_mask"][t]
    err = np.abs(vx - truth["velocity"][t, 0])[wall]
    # 30 dB: phase noise of a mid-grey wall; measured median error well under 10 % of the peak
    assert np.median(err) < 0.1 * np.abs(truth["velocity"][t, 0][wall]).max()


def test_same_seed_gives_the_same_study_and_another_seed_other_noise(tmp_path):
    a, b, c = tmp_path / "a", tmp_path / "b", tmp_path / "c"
    make_phantom(a, size=96, frames=3, seed=1)
    make_phantom(b, size=96, frames=3, seed=1)
    make_phantom(c, size=96, frames=3, seed=2)
    ma, mb, mc = (iio.imread(p / "magnitude" / "frame_002.png") for p in (a, b, c))
    assert np.array_equal(ma, mb) and not np.array_equal(ma, mc)


def test_phantom_cli_rejects_bad_options(tmp_path, capsys):
    for args, word in ((["--infarct-ratio", "0"], "ratio"), (["--infarct-width-deg", "400"], "width"),
                       (["--frames", "1"], "frames"), (["--size", "40"], "size")):
        assert main(["phantom", str(tmp_path / "x"), *args]) == 2
        assert word in capsys.readouterr().err


@pytest.mark.skipif(not SAMPLE.exists(), reason="sample_data/phantom_default is not in this checkout")
def test_committed_sample_study_equals_a_fresh_render(tmp_path):
    fresh = tmp_path / "fresh"
    make_phantom(fresh)  # the defaults, as the README's regeneration command
    for sub in ("magnitude", "velocity_x", "velocity_y"):
        for a in sorted((SAMPLE / sub).glob("*.png")):
            # PNG is lossless; the pixel values may differ by the last bit where floating-point
            # rounding differs across platforms (BLAS, libm), never more than 2 of 65535.
            diff = np.abs(iio.imread(a).astype(np.int64) - iio.imread(fresh / sub / a.name).astype(np.int64))
            assert diff.max() <= 2, a
    for name in ("displacement", "velocity", "myocardium_mask", "youngs_modulus"):
        np.testing.assert_allclose(np.load(SAMPLE / "truth" / f"{name}.npy"), np.load(fresh / "truth" / f"{name}.npy"),
                                   rtol=1e-5, atol=1e-6, equal_nan=True)


def test_realistic_surroundings_change_the_images_but_not_the_truth(tmp_path):
    plain, real = tmp_path / "plain", tmp_path / "real"
    make_phantom(plain, size=96, frames=3, seed=4)
    make_phantom(real, size=96, frames=3, seed=4, realistic=True)
    for name in ("myocardium_mask", "displacement"):
        np.testing.assert_array_equal(np.load(plain / "truth" / f"{name}.npy"), np.load(real / "truth" / f"{name}.npy"))
    params = json.loads((real / "truth" / "params.json").read_text())
    assert params["realistic"] is True
    frame = lambda study: iio.imread(sorted((study / "magnitude").glob("*.png"))[0]).astype(float)  # noqa: E731
    cx, cy = params["center_mm"]
    # The right ventricle's blood: bright just left of the epicardium (x < cx - 35 mm), on the centre row.
    row, cols = int(round(cy)), slice(int(cx - 35 - 8), int(cx - 35 - 2))
    assert frame(real)[row, cols].mean() > 2.5 * frame(plain)[row, cols].mean()
