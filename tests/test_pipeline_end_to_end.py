"""``elastomap run`` from a rendered phantom to the report; caching, --from, stage, inspect,
settings files, interrupted runs and bad input."""
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import imageio.v3 as iio
import meshio
import numpy as np
import pytest

from elastomap.pipeline.cli import main
from elastomap.pipeline.phantom import make_phantom
from elastomap.pipeline.run import run_pipeline

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def study(tmp_path_factory):
    path = tmp_path_factory.mktemp("phantom") / "study"
    make_phantom(path, size=72, spacing=1.4, frames=10, infarct_center_deg=200.0, infarct_width_deg=90.0, seed=3)
    return path


@pytest.fixture(scope="module")
def finished(study, tmp_path_factory):
    out = tmp_path_factory.mktemp("run") / "out"
    assert main(["run", str(study), "--out", str(out), "-q"]) == 0
    return out


def test_a_run_writes_the_report_files_of_the_spec_and_finds_the_infarct(finished, study):
    report = json.loads((finished / "report" / "report.json").read_text())
    assert report["method"] == "npfsi" and report["scale"] == "absolute"
    assert {"median", "p05", "p95"} <= set(report["E_kpa"])
    assert set(report["stages"]) == {"load", "segment", "track", "mesh", "sample", "identify"}
    infarct = report["infarct"]
    assert infarct["ratio_true"] == pytest.approx(3.0)
    # Seeds 3-8 of this study: auc 0.993-0.997, dice 0.959-0.969, ratio 2.82-3.03 (true 3).
    assert infarct["auc"] >= 0.98 and infarct["dice"] >= 0.93
    assert abs(infarct["ratio"] / infarct["ratio_true"] - 1) <= 0.10
    stiffness = np.load(finished / "report" / "stiffness_map.npy")
    assert stiffness.shape == iio.imread(study / "infarct_mask.png").shape and stiffness.dtype == np.float32
    assert np.isnan(stiffness[0, 0]) and np.isfinite(stiffness).sum() > 500
    E = np.load(finished / "identify" / "youngs_modulus.npy")
    assert np.load(finished / "identify" / "history.npy").shape[1] == len(E)
    record = json.loads((finished / "identify" / "identify.json").read_text())
    assert record["scale"] == "absolute"
    # The default prior, its weight from the evidence inside the path it walked, on frames whitened in time.
    diagnostics = record["diagnostics"]
    assert diagnostics["prior"] == "tv" and diagnostics["temporal_error"] == "white + random walk"
    tried = [w for w, *_ in diagnostics["prior_weights_tried"]]
    assert min(tried) < diagnostics["prior_weight"] < max(tried)
    assert diagnostics["explained_motion"] > 0.99 and "fit_warning" not in diagnostics
    cells = meshio.read(finished / "mesh" / "mesh.vtu").cell_data["youngs_modulus_kpa"][0]
    assert np.allclose(cells, E)
    std_map = np.load(finished / "report" / "std_map.npy")
    assert np.isfinite(std_map).sum() == np.isfinite(stiffness).sum() and np.nanmin(std_map) > 0
    assert 0 < report["uncertainty"]["median_relative_std"] < 1
    for picture in ("overlay.png", "summary.png", "uncertainty.png"):
        assert iio.imread(finished / "report" / picture).shape[0] > 400
    assert (finished / "run.toml").exists()


def test_a_second_identical_run_reuses_everything_and_from_recomputes_from_that_stage(finished, study):
    start = time.perf_counter()
    status = run_pipeline(study, finished, log=None)
    assert set(status.values()) == {"reused"} and time.perf_counter() - start < 5.0
    status = run_pipeline(study, finished, log=None, from_stage="identify")
    assert [status[s] for s in ("sample", "identify", "report")] == ["reused", "ran", "ran"]
    status = run_pipeline(study, finished, log=None, method="ekf", until="identify")
    assert status["identify"] == "ran" and "report" not in status


def test_settings_come_from_a_toml_file_and_the_command_line_wins(study, tmp_path, finished):
    config = tmp_path / "settings.toml"
    config.write_text('[run]\nmethod = "ekf"\nuntil = "identify"\nprior-length-mm = 4.0\n')
    out = tmp_path / "out"
    assert main(["stage", "identify", "--in", str(finished), "--out", str(out), "--config", str(config),
                 "--method", "ls", "-q"]) == 0
    record = json.loads((out / "identify" / "identify.json").read_text())
    assert record["method"] == "ls" and record["settings"]["prior_length"] == 4.0
    assert not (out / "report").exists()
    assert 'method = "ls"' in (out / "run.toml").read_text()
    config.write_text("[run]\nmethd = \"ekf\"\n")
    assert main(["run", str(study), "--out", str(tmp_path / "x"), "--config", str(config), "-q"]) == 2


def test_inspect_lists_every_stage_with_its_figures(finished, capsys):
    assert main(["inspect", str(finished)]) == 0
    table = capsys.readouterr().out
    for stage in ("load", "segment", "track", "mesh", "sample", "identify", "report"):
        assert stage in table
    assert "auc=" in table and "7 of 7 stages ok" in table


def test_an_interrupted_identification_leaves_earlier_stages_valid_and_the_next_run_resumes(study, tmp_path):
    out = tmp_path / "out"
    # Many passes keep the identification busy long enough to be killed in the middle of it.
    command = [sys.executable, "-m", "elastomap.pipeline", "run", str(study), "--out", str(out), "--passes", "40", "-q"]
    process = subprocess.Popen(command, cwd=ROOT, env={**os.environ, "PYTHONPATH": str(ROOT)})
    deadline = time.time() + 120
    while not (out / ".identify.partial").exists() and time.time() < deadline and process.poll() is None:
        time.sleep(0.01)
    assert (out / ".identify.partial").exists(), "the run never reached the identification"
    process.send_signal(signal.SIGKILL)
    process.wait()
    assert not (out / "identify").exists()
    status = run_pipeline(study, out, log=None, until="identify")
    assert [status[s] for s in ("load", "segment", "track", "mesh", "sample")] == ["reused"] * 5
    assert status["identify"] == "ran" and (out / "identify" / "youngs_modulus.npy").exists()
    assert not (out / ".identify.partial").exists()


def test_without_a_pressure_curve_the_map_is_relative_and_says_so(study, tmp_path, capsys):
    copy = tmp_path / "study"
    subprocess.run(["cp", "-r", str(study), str(copy)], check=True)
    meta = json.loads((copy / "meta.json").read_text())
    del meta["pressure_kpa"]
    (copy / "meta.json").write_text(json.dumps(meta))
    out = tmp_path / "out"
    assert main(["run", str(copy), "--out", str(out), "--method", "ekf"]) == 0
    assert "only relative stiffness" in capsys.readouterr().out
    report = json.loads((out / "report" / "report.json").read_text())
    assert report["scale"] == "relative" and report["E_kpa"]["median"] == pytest.approx(75.0)


@pytest.mark.parametrize("breakage, words", [
    ("missing", "does not exist"),
    ("pressure", "pressure_kpa"),
])
def test_bad_input_exits_2_with_the_file_named_and_writes_nothing(study, tmp_path, capsys, breakage, words):
    copy = tmp_path / "study"
    if breakage != "missing":
        subprocess.run(["cp", "-r", str(study), str(copy)], check=True)
        meta = json.loads((copy / "meta.json").read_text())
        meta["pressure_kpa"] = meta["pressure_kpa"][:-2]
        (copy / "meta.json").write_text(json.dumps(meta))
    out = tmp_path / "out"
    assert main(["run", str(copy), "--out", str(out)]) == 2
    message = capsys.readouterr().err
    assert words in message and "error" in message
    assert not out.exists()


def test_a_frame_without_a_ring_takes_its_neighbours_contours_and_the_run_says_so(study, tmp_path):
    import shutil

    damaged = tmp_path / "damaged"
    shutil.copytree(study, damaged)
    frame = sorted((damaged / "magnitude").glob("*.png"))[4]
    image = iio.imread(frame)
    # The wall of frame 4 as bright as its pool: no ring to find there.
    yy, xx = np.mgrid[: image.shape[0], : image.shape[1]]
    around = np.hypot(yy - image.shape[0] / 2, xx - image.shape[1] / 2) < 0.35 * image.shape[0]
    image[around] = np.percentile(image[around], 95)
    iio.imwrite(frame, image)
    lines = []
    run_pipeline(damaged, tmp_path / "out", log=lines.append, until="segment")
    assert any("frame(s) 4" in line and "interpolated" in line for line in lines), lines
    summary = json.loads((tmp_path / "out" / "segment" / "stage.json").read_text())["summary"]
    assert summary["interpolated_frames"] == [4]
    # Its confidence says so too: no epicardial edge of its own, while the other frames have one all round.
    assert summary["confidence"][4] == 0 and min(np.delete(summary["confidence"], 4)) > 0.5, summary["confidence"]
    assert summary["thick_wall_reading"] is False and not any("thick" in line for line in lines)


@pytest.mark.slow
def test_a_thick_walled_phantom_runs_end_to_end_and_the_run_says_how_it_read_the_wall(tmp_path):
    from elastomap.pipeline.phantom import make_phantom

    make_phantom(tmp_path / "thick", frames=10, seed=4, endo_radius_mm=15.0, epi_radius_mm=33.0)
    lines = []
    run_pipeline(tmp_path / "thick", tmp_path / "out", log=lines.append)
    assert any("thick (hypertrophic) wall" in line for line in lines), lines
    segment = json.loads((tmp_path / "out" / "segment" / "stage.json").read_text())["summary"]
    assert segment["thick_wall_reading"] is True
    report = json.loads((tmp_path / "out" / "report" / "stage.json").read_text())["summary"]
    assert report["auc"] >= 0.97 and abs(report["ratio"] / 3.0 - 1) <= 0.15, report  # measured 0.995, ratio 3.03
