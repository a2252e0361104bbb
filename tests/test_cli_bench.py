"""``elastomap bench rect`` writes the SPEC section 6 record and prints the table."""
import json
import subprocess
import sys

import numpy as np
import pytest

from elastomap.pipeline.cli import main


def test_bench_rect_json_has_the_spec_fields_and_recovers_noise_free(tmp_path, capsys):
    out = tmp_path / "ls.json"
    assert main(["bench", "rect", "--method", "ls", "--noise", "none", "--h", "4", "--json", str(out), "-q"]) == 0
    printed = capsys.readouterr().out
    assert "normal" in printed and "hard" in printed and "soft" in printed
    record = json.loads(out.read_text())
    for key in ("method", "noise", "snr_db", "seed", "h", "failed", "regions", "seconds", "history_path"):
        assert key in record
    assert record["failed"] is False
    for name, true in (("normal", 75.0), ("hard", 105.0), ("soft", 45.0)):
        region = record["regions"][name]
        assert set(region) >= {"mean", "std", "rmse", "true"}
        assert region["true"] == true
        assert abs(region["mean"] - true) < 1e-4 * true
    history = np.load(record["history_path"])
    assert history.shape[1] == 56


def test_bench_rect_flags_failed_exactly_when_a_region_mean_leaves_half_to_twice_its_truth(tmp_path):
    out = tmp_path / "ls20.json"
    main(["bench", "rect", "--method", "ls", "--noise", "gaussian", "--snr", "20", "--h", "4", "--json", str(out), "-q"])
    record = json.loads(out.read_text())
    outside = any(not 0.5 * r["true"] <= r["mean"] <= 2.0 * r["true"] for r in record["regions"].values())
    assert record["failed"] is (outside or not all(np.isfinite(r["mean"]) for r in record["regions"].values()))


@pytest.mark.xfail(strict=True, reason="LS on the paper's equation error collapses under noise (errors in variables: "
                   "the noisy displacement sits inside the regressor); the paper reports FAILED too. "
                   "`--ls-residual output` is the remedy")
def test_bench_rect_ls_on_the_equation_error_survives_20_db_noise(tmp_path):
    out = tmp_path / "ls20.json"
    main(["bench", "rect", "--method", "ls", "--noise", "gaussian", "--snr", "20", "--h", "4", "--json", str(out), "-q"])
    assert json.loads(out.read_text())["failed"] is False


def test_bench_rejects_noise_without_a_finite_snr(capsys):
    assert main(["bench", "rect", "--method", "ls", "--noise", "gaussian", "--h", "4", "-q"]) == 2
    assert "--snr" in capsys.readouterr().err


def test_python_dash_m_pipeline_runs_the_same_cli():
    done = subprocess.run([sys.executable, "-m", "elastomap.pipeline", "bench", "rect", "--help"], capture_output=True, text=True)
    assert done.returncode == 0
    assert "--method" in done.stdout and "--crb" in done.stdout


def test_bench_rect_npfsi_with_the_measured_regressor_takes_the_sparse_path(tmp_path):
    out = tmp_path / "npfsi.json"
    assert main(["bench", "rect", "--method", "npfsi", "--npfsi-regressor", "measured", "--h", "4", "--json", str(out), "-q"]) == 0
    record = json.loads(out.read_text())
    assert record["diagnostics"]["path"] == "sparse" and record["npfsi_regressor"] == "measured"
    # Noise-free, the regressor on the measured trajectory is exact up to the Hermite quadrature.
    assert record["failed"] is False and record["median_relative_error"] < 1e-3
