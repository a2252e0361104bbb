"""``elastomap run --until``: the SPEC section 5 arrays per stage, caching, clear errors."""
import json
import shutil
from pathlib import Path

import imageio.v3 as iio
import meshio
import numpy as np
import pytest

from elastomap.pipeline.cli import main
from elastomap.pipeline.run import run_pipeline

SAMPLE = Path(__file__).resolve().parents[1] / "sample_data" / "phantom_default"
pytestmark = pytest.mark.skipif(not SAMPLE.exists(), reason="sample_data/phantom_default is not in this checkout")


def test_run_until_mesh_writes_every_stage_with_the_spec_arrays(tmp_path):
    out = tmp_path / "out"
    assert main(["run", str(SAMPLE), "--out", str(out), "--until", "mesh", "-q"]) == 0
    magnitude = np.load(out / "load" / "magnitude.npy")
    assert magnitude.dtype == np.float32 and magnitude.shape == (20, 112, 112)
    assert np.load(out / "load" / "velocity.npy").shape == (20, 2, 112, 112)
    assert json.loads((out / "load" / "study.json").read_text())["spacing_mm"] == [1.0, 1.0]
    wall = np.load(out / "segment" / "myocardium.npy")
    assert wall.dtype == np.uint8 and wall.shape == (20, 112, 112)
    contours = json.loads((out / "segment" / "contours.json").read_text())
    assert set(contours) == {"endo_mm", "epi_mm", "endo_px", "epi_px"}
    assert np.load(out / "track" / "displacement.npy").shape == (20, 2, 112, 112)
    mesh = np.load(out / "mesh" / "mesh.npz")
    assert set(mesh.files) >= {"nodes", "triangles", "endo", "epi"}
    assert meshio.read(out / "mesh" / "mesh.vtu").cells[0].data.shape == mesh["triangles"].shape
    assert main(["run", str(SAMPLE), "--out", str(out), "--until", "sample", "-q"]) == 0
    kin = np.load(out / "sample" / "kinematics.npz")
    assert kin["U"].shape == kin["Udot"].shape == (20, 2 * len(mesh["nodes"]))
    for stage in ("load", "segment", "track", "mesh", "sample"):
        assert (out / stage / "stage.json").exists()
        assert list((out / stage).glob("*.png")), stage


def test_a_second_run_reuses_unchanged_stages_and_force_recomputes(tmp_path):
    out = tmp_path / "out"
    assert run_pipeline(SAMPLE, out, until="track", log=None) == {"load": "ran", "segment": "ran", "track": "ran"}
    assert set(run_pipeline(SAMPLE, out, until="mesh", log=None).values()) == {"reused", "ran"}
    assert run_pipeline(SAMPLE, out, until="mesh", log=None) == dict.fromkeys(("load", "segment", "track", "mesh"), "reused")
    assert set(run_pipeline(SAMPLE, out, until="mesh", force=True, log=None).values()) == {"ran"}
    # A changed setting recomputes what depends on it only.
    status = run_pipeline(SAMPLE, out, until="mesh", element_size_mm=2.5, log=None)
    assert status == {"load": "reused", "segment": "reused", "track": "reused", "mesh": "ran"}


def test_the_tracked_displacement_matches_the_phantom_truth(tmp_path):
    out = tmp_path / "out"
    run_pipeline(SAMPLE, out, until="track", log=None)
    truth = np.load(SAMPLE / "truth" / "displacement.npy").astype(float)
    wall = np.load(SAMPLE / "truth" / "myocardium_mask.npy")[0] & np.load(out / "segment" / "myocardium.npy")[0].astype(bool)
    d = np.load(out / "track" / "displacement.npy") - truth
    epe = np.hypot(d[:, 0], d[:, 1])[:, wall]
    assert epe.mean() <= 0.25 and np.percentile(epe, 95) <= 0.6


def copy_study(tmp_path):
    study = tmp_path / "study"
    shutil.copytree(SAMPLE, study, ignore=shutil.ignore_patterns("truth", "preview.png"))
    return study


def test_missing_meta_is_a_clear_error_and_leaves_no_output(tmp_path, capsys):
    study = copy_study(tmp_path)
    (study / "meta.json").unlink()
    out = tmp_path / "out"
    assert main(["run", str(study), "--out", str(out), "-q"]) == 2
    assert "meta.json" in capsys.readouterr().err
    assert not any(out.glob("*/stage.json")) if out.exists() else True


def test_frames_of_different_shapes_are_rejected(tmp_path, capsys):
    study = copy_study(tmp_path)
    iio.imwrite(study / "magnitude" / "frame_005.png", np.zeros((100, 100), np.uint16) + 7)
    assert main(["run", str(study), "--out", str(tmp_path / "out"), "-q"]) == 2
    assert "different shapes" in capsys.readouterr().err


def test_a_constant_frame_is_rejected_naming_it(tmp_path, capsys):
    study = copy_study(tmp_path)
    iio.imwrite(study / "magnitude" / "frame_003.png", np.full((112, 112), 1000, np.uint16))
    assert main(["run", str(study), "--out", str(tmp_path / "out"), "-q"]) == 2
    assert "frame 3" in capsys.readouterr().err


def test_use_mask_takes_the_study_mask_as_the_reference_wall(tmp_path):
    out = tmp_path / "out"
    run_pipeline(SAMPLE, out, until="segment", use_mask=True, log=None)
    mask = iio.imread(SAMPLE / "myocardium_mask.png") > 0
    assert np.array_equal(np.load(out / "segment" / "myocardium.npy")[0].astype(bool), mask)


def test_wrapped_velocity_is_unwrapped_before_tracking(tmp_path):
    from elastomap.pipeline.phantom import make_phantom

    study = tmp_path / "wrapped"
    make_phantom(study, frames=10, venc_mm_s=4.0, seed=2)  # peak tissue speed about 8 mm/s
    truth_v = np.load(study / "truth" / "velocity.npy").astype(float)
    assert np.abs(truth_v).max() > 1.5 * 4.0  # the encoding really wraps
    run_pipeline(study, tmp_path / "out", until="track", log=None)
    truth = np.load(study / "truth" / "displacement.npy").astype(float)
    wall = np.load(study / "truth" / "myocardium_mask.npy")[0] & np.load(tmp_path / "out" / "segment" / "myocardium.npy")[0].astype(bool)
    d = np.load(tmp_path / "out" / "track" / "displacement.npy") - truth
    epe = np.hypot(d[:, 0], d[:, 1])[:, wall]
    assert epe.mean() <= 0.25 and np.percentile(epe, 95) <= 0.6
