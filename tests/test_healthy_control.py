"""A healthy control (``elastomap phantom --infarct-ratio 1``: an empty infarct mask) runs to the report:
no scores, the reason in report.json, the pictures written, and ``batch`` counts it as done."""
import json

import imageio.v3 as iio
import numpy as np
import pytest

from elastomap.pipeline.batch import Task, report_row, run_task
from elastomap.pipeline.cli import main
from elastomap.pipeline.config import RUN_DEFAULTS

REASON = "infarct mask is empty (a healthy control)"


@pytest.fixture(scope="module")
def healthy(tmp_path_factory):
    base = tmp_path_factory.mktemp("healthy")
    study, out = base / "study", base / "out"
    assert main(["phantom", str(study), "--infarct-ratio", "1", "--size", "72", "--spacing", "1.4",
                 "--frames", "10", "--seed", "3"]) == 0
    return study, out, main(["run", str(study), "--out", str(out), "-q"])


def test_the_phantom_writes_an_empty_infarct_mask(healthy):
    study, _, _ = healthy
    assert not iio.imread(study / "infarct_mask.png").any()


def test_a_healthy_control_runs_to_the_report_without_scores_and_says_why(healthy):
    _, out, code = healthy
    assert code == 0
    report = json.loads((out / "report" / "report.json").read_text())
    assert report.get("infarct") is None and report["scores_skipped"] == REASON
    assert report["E_kpa"]["median"] > 0 and 0 < report["uncertainty"]["median_relative_std"] < 1
    for picture in ("overlay.png", "summary.png", "uncertainty.png"):
        assert iio.imread(out / "report" / picture).shape[0] > 400
    assert np.isfinite(np.load(out / "report" / "stiffness_map.npy")).sum() > 500


def test_batch_counts_a_healthy_control_as_done_with_empty_scores(healthy):
    study, out, _ = healthy
    settings = {**RUN_DEFAULTS}
    row = run_task(Task(str(study), "study", None, str(out)), settings)
    assert row["status"] == "ok" and row["error"] == "", row
    assert row["ran"] == ""  # everything reused from the run above
    assert [row[key] for key in ("auc", "dice", "ratio", "ratio_true")] == [None] * 4
    assert row["median_kpa"] > 0


@pytest.mark.parametrize("infarct", ["absent", None])
def test_report_row_reads_a_report_without_scores(infarct):
    report = {"method": "ekf", "scale": "absolute", "E_kpa": {"median": 80.0}, "scores_skipped": REASON}
    if infarct is None:
        report["infarct"] = None
    row = report_row(report)
    assert row["median_kpa"] == 80.0 and row["auc"] is None and row["ratio"] is None
