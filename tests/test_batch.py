"""``elastomap batch``: a cohort on a 2-worker LocalCluster, a broken study failing alone, the table and
figure, re-runs from the stage cache through an existing scheduler, bounded worker thread pools."""
import csv
import json
import os
from pathlib import Path

import imageio.v3 as iio
import pytest
from distributed import Client

from elastomap.pipeline.batch import Task, count_slices, local_cluster, run_batch, run_task, worker_thread_environment
from elastomap.pipeline.cli import main
from elastomap.pipeline.config import STAGE_NAMES
from elastomap.pipeline.phantom import make_phantom

SEEDS = (1, 2, 3)
BROKEN = "study-2"


@pytest.fixture(scope="module")
def studies(tmp_path_factory):
    base = tmp_path_factory.mktemp("studies")
    paths = []
    for seed in SEEDS:
        path = base / f"study-{seed}"
        make_phantom(path, size=72, spacing=1.4, frames=10, seed=seed)
        paths.append(path)
    meta_path = base / BROKEN / "meta.json"
    meta = json.loads(meta_path.read_text())
    del meta["frame_interval_s"]
    meta_path.write_text(json.dumps(meta))
    return paths


@pytest.fixture(scope="module")
def first_batch(studies, tmp_path_factory):
    root = tmp_path_factory.mktemp("cohort") / "root"
    lines = []
    rows = run_batch(studies, root, workers=2, log=lines.append)
    return root, rows, lines


@pytest.fixture(scope="module")
def cluster():
    """Two workers with two BLAS threads each: not Dask's default of one, nor the 7 of this process's
    environment (which a nanny would otherwise pass on), so the bound is ours."""
    with pytest.MonkeyPatch.context() as patch:
        patch.setenv("OMP_NUM_THREADS", "7")
        cluster = local_cluster(2, threads_per_worker=2)
        assert os.environ["OMP_NUM_THREADS"] == "7"
    with cluster:
        yield cluster


def stage_mtimes(run: Path) -> dict:
    return {stage: (run / stage / "stage.json").stat().st_mtime_ns for stage in STAGE_NAMES}


@pytest.mark.slow
def test_a_broken_study_fails_alone_naming_the_missing_key_and_the_others_report_scores(first_batch):
    root, rows, lines = first_batch
    assert [(row["study"], row["status"]) for row in rows] == [("study-1", "ok"), (BROKEN, "failed"), ("study-3", "ok")]
    broken = rows[1]
    assert "frame_interval_s" in broken["error"] and "meta.json" in broken["error"]
    for row in (rows[0], rows[2]):
        assert row["error"] == "" and row["method"] == "npfsi" and row["scale"] == "absolute"
        assert 0.5 < row["auc"] <= 1.0 and 0.0 <= row["dice"] <= 1.0
        assert row["ratio_true"] == pytest.approx(3.0) and row["ratio"] > 1.0 and row["median_kpa"] > 0
        assert row["seconds"] > 0 and row["ran"].split() == list(STAGE_NAMES)
        # Each study's run folder is what `elastomap run` writes.
        assert Path(row["out"]) == root / row["study"]
        assert (root / row["study"] / "report" / "report.json").exists() and (root / row["study"] / "run.toml").exists()
    assert lines[0].startswith("3 tasks on 2 worker(s) of a local cluster")
    finished = [line for line in lines if line.startswith("[")]
    assert len(finished) == 3 and sum("failed" in line for line in finished) == 1


@pytest.mark.slow
def test_the_table_is_written_as_csv_and_json_with_a_row_per_study_and_the_figure_is_legible(first_batch):
    root, rows, _ = first_batch
    with open(root / "cohort.csv", newline="") as handle:
        table = list(csv.DictReader(handle))
    assert [row["status"] for row in table] == ["ok", "failed", "ok"]
    assert {"study", "slice", "status", "error", "method", "auc", "dice", "ratio", "ratio_true", "median_kpa",
            "scale", "contractility_auc", "contractility_ratio", "seconds"} <= set(table[0])
    assert float(table[0]["auc"]) == pytest.approx(rows[0]["auc"]) and table[1]["auc"] == ""
    assert json.loads((root / "cohort.json").read_text()) == rows
    picture = iio.imread(root / "cohort.png")
    assert picture.shape[0] >= 450 and picture.shape[1] >= 1500


@pytest.mark.slow
def test_workers_start_with_blas_openmp_and_opencv_threads_bounded(cluster):
    with Client(cluster) as client:
        environments = client.run(worker_thread_environment)
        assert len(environments) == 2
        assert all(set(env.values()) == {"2"} for env in environments.values())
        import cv2  # noqa: F401 - the workers import it below; here only to fail early without it

        assert set(client.run(lambda: __import__("cv2").getNumThreads()).values()) == {2}
        try:
            import threadpoolctl  # noqa: F401
        except ImportError:
            return
        # The BLAS pools as numpy loaded them in the workers (OpenBLAS caps at the core count).
        pools = client.run(lambda: [pool["num_threads"] for pool in __import__("threadpoolctl").threadpool_info()
                                    if pool["user_api"] == "blas"])
        assert all(counts and set(counts) == {min(2, os.cpu_count())} for counts in pools.values())


@pytest.mark.slow
def test_a_rerun_on_an_existing_scheduler_recomputes_nothing_for_the_good_studies_and_exits_1(
        studies, first_batch, cluster, capsys):
    root = first_batch[0]
    before = {name: stage_mtimes(root / name) for name in ("study-1", "study-3")}
    assert main(["batch", *map(str, studies), "--out", str(root), "--scheduler", cluster.scheduler_address]) == 1
    assert {name: stage_mtimes(root / name) for name in before} == before
    rows = json.loads((root / "cohort.json").read_text())
    assert [row["status"] for row in rows] == ["ok", "failed", "ok"] and rows[0]["ran"] == rows[2]["ran"] == ""
    assert capsys.readouterr().out.count("all stages reused") == 2


def test_an_unexpected_error_fails_its_task_with_the_error_type(studies, tmp_path, monkeypatch):
    def broken_pipeline(*args, **kwargs):
        raise ZeroDivisionError("division by zero in a stage")

    monkeypatch.setattr("elastomap.pipeline.run.run_pipeline", broken_pipeline)
    row = run_task(Task(str(studies[0]), "study-1", None, str(tmp_path / "out")), {"method": "ekf", "until": "report"})
    assert row["status"] == "failed" and row["error"] == "ZeroDivisionError: division by zero in a stage"
    assert row["method"] == "ekf" and row["auc"] is None and row["seconds"] >= 0


@pytest.mark.parametrize("arguments", [
    ["--workers", "0"],
    ["--method", "nope"],
    ["--workers", "2", "--scheduler", "tcp://127.0.0.1:1"],
])
def test_bad_options_exit_2_before_any_work(studies, tmp_path, arguments):
    out = tmp_path / "root"
    try:
        code = main(["batch", str(studies[0]), "--out", str(out), *arguments])
    except SystemExit as exit:
        code = exit.code
    assert code == 2 and not out.exists()


@pytest.mark.slow
def test_no_study_exits_2_and_a_study_that_does_not_exist_is_a_failed_row(tmp_path, cluster):
    with pytest.raises(SystemExit) as exit:
        main(["batch", "--out", str(tmp_path / "root")])
    assert exit.value.code == 2
    rows = run_batch([tmp_path / "nowhere"], tmp_path / "root", scheduler=cluster.scheduler_address, log=None)
    assert rows[0]["status"] == "failed" and "does not exist" in rows[0]["error"]


def test_two_studies_with_one_folder_name_exit_2(studies, tmp_path):
    other = tmp_path / "elsewhere" / studies[0].name
    other.mkdir(parents=True)
    assert main(["batch", str(studies[0]), str(other), "--out", str(tmp_path / "root"), "-q"]) == 2
    assert not (tmp_path / "root").exists()


@pytest.mark.slow
def test_all_slices_runs_a_study_folder_once_as_slice_0_into_its_slice_folder(studies, tmp_path, cluster):
    assert count_slices(studies[0]) == 1
    rows = run_batch([studies[0]], tmp_path / "root", scheduler=cluster.scheduler_address, all_slices=True,
                     settings={"until": "load"}, log=None)
    assert [(row["study"], row["slice"], row["status"]) for row in rows] == [("study-1", 0, "ok")]
    assert (tmp_path / "root" / "study-1" / "slice-0" / "load" / "stage.json").exists()
    assert rows[0]["auc"] is None and rows[0]["ran"] == "load"


@pytest.mark.slow
def test_all_slices_of_a_nifti_cine_run_one_task_per_slice_each_reading_its_own(studies, tmp_path, cluster):
    import nibabel as nib
    import numpy as np

    frames = np.stack([iio.imread(f) for f in sorted((studies[0] / "magnitude").glob("*.png"))], axis=-1)
    volume = np.stack([frames] * 3, axis=2).transpose(1, 0, 2, 3).astype(np.float32)  # (x, y, z, t)
    image = nib.Nifti1Image(volume, np.diag([1.4, 1.4, 8.0, 1.0]))
    image.header.set_xyzt_units("mm", "sec")
    image.header["pixdim"][4] = 0.04
    nib.save(image, tmp_path / "cine.nii.gz")
    assert count_slices(tmp_path / "cine.nii.gz") == 3
    rows = run_batch([tmp_path / "cine.nii.gz"], tmp_path / "root", scheduler=cluster.scheduler_address,
                     all_slices=True, settings={"until": "load", "tracker": "flow"}, log=None)
    assert [(row["study"], row["slice"], row["status"]) for row in rows] == [("cine", k, "ok") for k in range(3)]
    for k in range(3):
        info = json.loads((tmp_path / "root" / "cine" / f"slice-{k}" / "load" / "study.json").read_text())
        assert info["slice"]["index"] == k and info["slice"]["count"] == 3


@pytest.mark.slow
def test_run_all_slices_maps_a_stack_into_two_digit_slice_folders_with_a_table(studies, tmp_path, cluster):
    import nibabel as nib
    import numpy as np

    from elastomap.pipeline.batch import run_stack

    frames = np.stack([iio.imread(f) for f in sorted((studies[0] / "magnitude").glob("*.png"))], axis=-1).astype(float)
    volume = np.stack([frames, frames], axis=2).transpose(1, 0, 2, 3).astype(np.float32)  # (x, y, z, t)
    image = nib.Nifti1Image(volume, np.diag([1.4, 1.4, 8.0, 1.0]))
    image.header.set_xyzt_units("mm", "sec")
    image.header["pixdim"][4] = 0.04
    nib.save(image, tmp_path / "stack.nii.gz")
    out = tmp_path / "out"
    lines = []
    rows = run_stack(tmp_path / "stack.nii.gz", out, scheduler=cluster.scheduler_address,
                     settings={"until": "segment", "tracker": "flow"}, log=lines.append)
    assert [(row["study"], row["slice"], row["status"]) for row in rows] == [("stack", 0, "ok"), ("stack", 1, "ok")]
    assert (out / "slice-01" / "segment" / "phases.json").exists()
    with open(out / "slices.csv", newline="") as handle:
        assert [row["status"] for row in csv.DictReader(handle)] == ["ok", "ok"]
    assert lines[-1].startswith("2 ok, 0 failed") and (out / "slices.png").exists()
    with pytest.raises(ValueError, match="leave out --slice"):
        run_stack(tmp_path / "stack.nii.gz", out, settings={"slice": 1}, log=None)
    assert main(["run", str(studies[0]), "--out", str(tmp_path / "x"), "--workers", "2"]) == 2


def test_a_slice_whose_wall_is_not_found_is_skipped_and_any_other_failure_is_a_failure(tmp_path):
    from elastomap.pipeline.batch import failed_status

    for stage in ("load",):
        (tmp_path / "run" / stage).mkdir(parents=True)
        (tmp_path / "run" / stage / "stage.json").write_text("{}")
    stack_slice = Task("stack.nii.gz", "slice-03", 3, str(tmp_path / "run"))
    assert failed_status(stack_slice) == "skipped"  # read, but no wall to segment: beyond the apex or the base
    assert failed_status(Task("study", "study", None, str(tmp_path / "run"))) == "failed"  # a study on its own
    assert failed_status(Task("stack.nii.gz", "slice-04", 4, str(tmp_path / "unread"))) == "failed"  # not even read


@pytest.mark.slow
def test_workers_start_with_the_allocator_settings_that_keep_numpy_temporaries_on_the_heap(cluster):
    from elastomap.pipeline.batch import WORKER_MALLOC

    with Client(cluster) as client:
        environments = client.run(lambda: {name: os.environ.get(name) for name in WORKER_MALLOC})
        # Dask's own MALLOC_TRIM_THRESHOLD_=65536 would freeze glibc's mmap threshold at 128 KiB.
        assert all(env == WORKER_MALLOC for env in environments.values()), environments


@pytest.mark.slow
def test_a_stacks_slices_take_ed_and_es_from_the_summed_cavity_area_and_a_rerun_reuses_them(tmp_path, cluster):
    """Three slices of one beat, in the last one frames 3-5 showing the end-systolic image (its own area curve
    puts ES there): every slice's phases are the stack's, and a second run reuses every slice's segmentation."""
    import nibabel as nib
    import numpy as np

    from elastomap.pipeline.batch import run_stack
    from elastomap.stages.phases import detect_phases

    make_phantom(tmp_path / "beat", size=72, spacing=1.4, cycle=True, seed=4)
    frames = np.stack([iio.imread(f) for f in sorted((tmp_path / "beat" / "magnitude").glob("*.png"))], axis=-1)
    truth = json.loads((tmp_path / "beat" / "truth" / "phases.json").read_text())
    slipped = frames.copy()
    slipped[..., 3:6] = frames[..., truth["es"], None]
    volume = np.stack([frames, frames, slipped], axis=2).transpose(1, 0, 2, 3).astype(np.float32)
    image = nib.Nifti1Image(volume, np.diag([1.4, 1.4, 8.0, 1.0]))
    image.header.set_xyzt_units("mm", "sec")
    image.header["pixdim"][4] = 0.034
    nib.save(image, tmp_path / "stack.nii.gz")
    out, lines = tmp_path / "out", []
    rows = run_stack(tmp_path / "stack.nii.gz", out, scheduler=cluster.scheduler_address, settings={"until": "segment"},
                     log=lines.append)
    assert [row["status"] for row in rows] == ["ok"] * 3
    found = [json.loads((out / f"slice-{k:02d}" / "segment" / "phases.json").read_text()) for k in range(3)]
    times = 0.034 * np.arange(25)
    clean = detect_phases(np.array(found[0]["cavity_area_mm2"]), times)  # what a slice of its own finds
    assert abs(clean.es - truth["es"]) <= 1 and clean.ed == truth["ed"]
    assert [(p["ed"], p["es"]) for p in found] == [(clean.ed, clean.es)] * 3
    assert all(p["source"] == "the run's settings" for p in found)
    assert any(f"ED {clean.ed}, ES {clean.es} from the summed cavity area of 3 slices" in line for line in lines)
    assert sum(line.startswith("  segmented [") for line in lines) == 3  # the first pass's progress, a line a slice
    assert detect_phases(np.array(found[2]["cavity_area_mm2"]), times).es == 4  # the slipped slice alone
    again = run_stack(tmp_path / "stack.nii.gz", out, scheduler=cluster.scheduler_address, settings={"until": "segment"},
                      log=None)
    assert [row["ran"] for row in again] == [""] * 3
