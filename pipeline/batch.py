"""``elastomap batch``: a cohort of studies in one command, one Dask task per study (or per slice).

Each task is ``run_pipeline`` on one study into ``ROOT/<study folder name>/`` (with ``all_slices``,
``ROOT/<study>/slice-K/``), exactly as ``elastomap run`` writes it, so the stage cache makes a re-run
cheap: finished studies are reused stage by stage and failed ones are simply tried again. A task
never raises: a study that fails becomes a row with status ``"failed"`` and the message, and the
others complete. The rows go to ``ROOT/cohort.csv``, ``ROOT/cohort.json`` and ``ROOT/cohort.png``.

The tasks run on a ``distributed.LocalCluster`` of worker processes (one task at a time each) or on
the workers of an existing scheduler (``scheduler="tcp://host:8786"``: dask-jobqueue, dask-kubernetes,
``dask scheduler`` / ``dask worker``). Each local worker's BLAS, OpenMP and OpenCV thread pools are
bounded to ``threads_per_worker`` threads through ``distributed.nanny.pre-spawn-environ``: the
variables are in the worker's environment when its process starts, before numpy is imported there.
Workers of an existing scheduler keep the environment they were started with.
"""
from __future__ import annotations

import csv
import json
import logging
import math
import os
import time
from collections import Counter
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from elastomap.pipeline.artifacts import make_folder
from elastomap.pipeline.config import RUN_DEFAULTS, merge_settings

# Read once, when a thread pool starts: they must be set before numpy (OpenBLAS, MKL) or cv2 is imported.
THREAD_VARIABLES = ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS", "OPENCV_FOR_THREADS_NUM")
COLUMNS = ("study", "slice", "status", "error", "method", "auc", "dice", "ratio", "ratio_true", "median_kpa", "scale",
           "contractility_auc", "contractility_ratio", "seconds", "ran", "out")
# The pipeline's own errors carry a message written for the user; anything else also names its type.
PIPELINE_ERRORS = (ValueError, FileNotFoundError, RuntimeError)


@dataclass(frozen=True)
class Task:
    """One run of the pipeline: ``study`` into ``out``; ``slice`` is None unless ``all_slices``."""

    study: str
    name: str
    slice: int | None
    out: str

    @property
    def label(self) -> str:
        return self.name if self.slice is None else f"{self.name}/slice-{self.slice}"


def count_slices(study, *, series: str | None = None) -> int:
    """How many slices ``study`` holds: the tasks of ``all_slices``, each run with ``slice=K``.

    A study folder (SPEC section 4) is one slice; a DICOM folder or NIfTI file has as many as its
    sorted stack (``pipeline.scanner.count_slices``, of the magnitude ``series``). A study that cannot
    be read counts as one slice, so that its task fails with the loader's message and the rest run.
    """
    from elastomap.pipeline.scanner import count_slices as stack_slices

    try:
        return stack_slices(study, series=series)
    except PIPELINE_ERRORS:
        return 1


def study_name(study) -> str:
    """The output folder name of a study: its folder's (or file's) name without ``.nii``/``.nii.gz``."""
    path = Path(study)
    name = path.name or path.resolve().name
    if not path.is_dir():
        name = name.removesuffix(".gz").removesuffix(".nii")
    return name


def plan_tasks(studies, root, *, all_slices: bool = False, series: str | None = None) -> list[Task]:
    """The tasks of a batch, in the order of ``studies``.

    With ``all_slices``, one task per slice (``count_slices``, counted here). Paths are made absolute
    here, where they were given: a worker may run elsewhere, on a shared file system. Raises
    ``ValueError`` when no study is given or two share a name.
    """
    studies = [str(Path(study).absolute()) for study in studies]
    root = Path(root).absolute()
    if not studies:
        raise ValueError("no studies given: name at least one study folder")
    names = [study_name(study) for study in studies]
    for k, name in enumerate(names):
        if name in names[:k]:
            raise ValueError(f"studies {studies[names.index(name)]} and {studies[k]} would both write to "
                             f"{root / name}: their folder names must differ")
    tasks = []
    for study, name in zip(studies, names):
        if not all_slices:
            tasks.append(Task(study, name, None, str(root / name)))
            continue
        tasks += [Task(study, name, k, str(root / name / f"slice-{k}")) for k in range(count_slices(study, series=series))]
    return tasks


def run_task(task: Task, settings: dict) -> dict:
    """Run the pipeline for one task (on a worker) and return its cohort row; never raises."""
    from elastomap.pipeline.run import run_pipeline

    if task.slice is not None:
        settings = {**settings, "slice": task.slice}
    start = time.perf_counter()
    row = {"study": task.name, "slice": settings.get("slice"), "status": "ok", "error": "",
           "method": settings["method"], "out": task.out}
    try:
        status = run_pipeline(task.study, task.out, log=None, show_progress=False, **settings)
        row["ran"] = " ".join(stage for stage, state in status.items() if state == "ran")
        if settings["until"] == "report":
            row.update(report_row(json.loads((Path(task.out) / "report" / "report.json").read_text())))
    except PIPELINE_ERRORS as error:
        row.update(status=failed_status(task), error=str(error))
    except Exception as error:  # isolation: one study's bug must not stop the cohort
        row.update(status="failed", error=f"{type(error).__name__}: {error}")
    row["seconds"] = time.perf_counter() - start
    return {column: row.get(column) for column in COLUMNS}


def failed_status(task: Task) -> str:
    """"skipped" for a slice of a stack whose wall the segment stage could not find (the LV not on this
    slice, or its wall too thin to mesh: beyond the apex or the base), "failed" otherwise."""
    out = Path(task.out)
    loaded = (out / "load" / "stage.json").exists()
    if task.slice is not None and loaded and not (out / "segment" / "stage.json").exists():
        return "skipped"
    return "failed"


def report_row(report: dict) -> dict:
    """The cohort columns of a run's ``report/report.json``; the scores are None where it has none
    (no infarct mask, or an empty one: ``scores_skipped`` says which, ``infarct`` is absent or null;
    no systole: no contractility)."""
    infarct = report.get("infarct") or {}
    active = report.get("infarct_contractility") or {}  # a sequence with a systole and a mask (SPEC section 11)
    return {"method": report["method"], "scale": report["scale"], "median_kpa": report["E_kpa"]["median"],
            **{key: infarct.get(key) for key in ("auc", "dice", "ratio", "ratio_true")},
            "contractility_auc": active.get("auc"), "contractility_ratio": active.get("ratio")}


# Dask starts workers with MALLOC_TRIM_THRESHOLD_=65536 so that long-lived workers holding data give memory
# back; setting it also freezes glibc's mmap threshold at 128 KiB, so every temporary array of a stage (a
# 20-frame 256 x 256 field is 21 MB) is mmapped and zero-filled anew: the sample stage ran 2.9x slower in
# a worker than alone (3.8 s against 1.3 s). Our tasks are compute-bound and short, so temporaries up to
# glibc's largest mmap threshold (32 MiB on 64-bit) come from the heap, and up to 64 MiB stays for reuse.
WORKER_MALLOC = {"MALLOC_MMAP_THRESHOLD_": str(32 * 2**20), "MALLOC_TRIM_THRESHOLD_": str(64 * 2**20)}


def thread_environment(threads_per_worker: int) -> dict[str, str]:
    """The environment variables that bound a worker's BLAS/OpenMP/OpenCV pools to ``threads_per_worker``."""
    return {name: str(threads_per_worker) for name in THREAD_VARIABLES}


def worker_thread_environment() -> dict[str, str | None]:
    """The thread variables as the calling process sees them (run on each worker by ``Client.run``)."""
    return {name: os.environ.get(name) for name in THREAD_VARIABLES}


def describe_thread_limits(environments: dict) -> str:
    """``{worker: worker_thread_environment()}`` as text: each distinct setting and how many workers have it."""
    settings = [", ".join(f"{name}={value or 'unset'}" for name, value in env.items()) for env in environments.values()]
    return "; ".join(f"{setting} ({settings.count(setting)} worker(s))" for setting in dict.fromkeys(settings)) or "no workers yet"


def local_cluster(workers: int | None = None, *, threads_per_worker: int = 1):
    """A ``LocalCluster`` of ``workers`` processes (default: one per core), one task at a time each.

    Each worker may use ``memory_limit="auto"`` (the machine's memory over the workers) before its
    nanny restarts it, glibc's allocator as ``WORKER_MALLOC`` sets it, and ``threads_per_worker``
    BLAS/OpenMP/OpenCV threads: the variables are in
    ``distributed.nanny.pre-spawn-environ``, the environment a worker process starts with, so they are
    in place before numpy is imported there (``Nanny(env=...)`` is applied later, after the worker
    has imported its modules). This process's environment is as it was once the cluster is up; a
    nanny that restarts a worker sets the variables here again (as Dask does with its default of 1).
    """
    import dask
    from distributed import LocalCluster

    limits = thread_environment(threads_per_worker)
    environ = {**dask.config.get("distributed.nanny.pre-spawn-environ", {}), **WORKER_MALLOC, **limits}
    # A nanny takes each pre-spawn variable from this process's environment where it is set (a
    # shell's OMP_NUM_THREADS, or a value left by an earlier cluster) and from the setting only
    # otherwise, so the limits go in both, while the nannies are created: inside the constructor.
    saved = {name: os.environ.get(name) for name in limits}
    os.environ.update(limits)
    try:
        with dask.config.set({"distributed.nanny.pre-spawn-environ": environ}):
            # silence_logs: the nannies' shutdown chatter ("still alive ..., killing") is Dask's, not the user's.
            return LocalCluster(n_workers=workers, threads_per_worker=1, processes=True, memory_limit="auto",
                                silence_logs=logging.ERROR)
    finally:
        for name, value in saved.items():
            if value is None:
                os.environ.pop(name, None)
            else:
                os.environ[name] = value


def run_batch(studies, root, *, workers: int | None = None, scheduler: str | None = None, all_slices: bool = False,
              settings: dict | None = None, log=print, threads_per_worker: int = 1, verbose: bool = False) -> list[dict]:
    """Run the pipeline on every study (or slice) as Dask tasks; returns the cohort rows in task order.

    Parameters
    ----------
    studies : sequence of str or Path
        Study folders (or whatever ``elastomap run`` reads); each one writes ``root/<name>/``.
    root : str or Path
        The cohort folder: the runs, ``cohort.csv``, ``cohort.json`` and ``cohort.png``.
    workers : int, optional
        Worker processes of the local cluster (default: one per core); not with ``scheduler``.
    scheduler : str, optional
        Address of a running Dask scheduler (``tcp://host:8786``) whose workers run the tasks.
    all_slices : bool
        One task per slice (``count_slices``) into ``root/<name>/slice-K/``.
    settings : dict, optional
        Run settings (keys of ``RUN_DEFAULTS``), the same for every task.
    log : callable or None
        Receives a line per finished task and the cluster's description.
    threads_per_worker : int
        BLAS/OpenMP/OpenCV threads of each local worker (each runs one task at a time).
    verbose : bool
        Also log each task's output folder and the stages it recomputed.

    Returns
    -------
    rows : list of dict
        One per task, keys ``COLUMNS``: ``status`` ``"ok"`` or ``"failed"`` (then ``error`` says why),
        the report's scores (None without an infarct mask), ``seconds`` (the task's wall time).

    Raises
    ------
    ValueError
        No study, two studies with the same name, bad settings (``slice`` or ``slice_location_mm`` with
        ``all_slices``), ``workers`` or ``threads_per_worker``.
    RuntimeError
        The scheduler cannot be reached.
    """
    log = log or (lambda line: None)
    settings = merge_settings(RUN_DEFAULTS, None, settings)
    check_cluster_options(workers, scheduler, threads_per_worker)
    root = Path(root)
    if all_slices and (settings.get("slice") is not None or settings.get("slice_location_mm") is not None):
        raise ValueError("--all-slices runs every slice: leave out --slice and --slice-location")
    tasks = plan_tasks(studies, root, all_slices=all_slices, series=settings.get("series"))
    make_folder(root, "cohort folder")  # before any worker starts: an unusable ROOT is a bad argument
    rows = run_tasks(tasks, settings, workers=workers, scheduler=scheduler, log=log,
                     threads_per_worker=threads_per_worker, verbose=verbose)
    write_cohort(rows, root)
    log(summary_line(rows, root / "cohort.csv", "cohort.json, cohort.png"))
    if all_slices:
        write_cohort_segments(root, dict.fromkeys(task.name for task in tasks), log=log)
    return rows


def write_cohort_segments(root: Path, names, *, log) -> None:
    """``ROOT/cohort_segments.csv``: every study's AHA table (``pipeline.aha``, written into ROOT/<study>/aha/), one
    row per study and segment; nothing where no study has a map."""
    from elastomap.pipeline.aha import COLUMNS as SEGMENT_COLUMNS
    from elastomap.pipeline.aha import write_aha

    table = []
    for name in names:
        record = write_aha(root / name)
        if record is not None:
            table += [{"study": name, **row} for row in record["segments"]]
    if not table:
        return
    with open(root / "cohort_segments.csv", "w", newline="", encoding="utf-8") as handle:
        writer = csv.DictWriter(handle, fieldnames=("study", *SEGMENT_COLUMNS))
        writer.writeheader()
        writer.writerows({key: "" if value is None else value for key, value in row.items()} for row in table)
    log(f"AHA segments of {len(table) // 16} stud{'y' if len(table) == 16 else 'ies'}: {root / 'cohort_segments.csv'}")


def run_stack(study, out, *, workers: int | None = None, scheduler: str | None = None, settings: dict | None = None,
              log=print, threads_per_worker: int = 1, verbose: bool = False) -> list[dict]:
    """``elastomap run STACK --all-slices``: every slice of a DICOM or NIfTI stack into ``out/slice-KK/``
    (KK its 0-based index, two digits), as Dask tasks like ``run_batch``'s; ``out/slices.csv``,
    ``slices.json`` and ``slices.png`` hold a row per slice. A slice whose wall is not found (beyond the
    apex or the base) is ``"skipped"`` with the reason, not a failure of the run."""
    log = log or (lambda line: None)
    settings = merge_settings(RUN_DEFAULTS, None, settings)
    check_cluster_options(workers, scheduler, threads_per_worker)
    if settings.get("slice") is not None or settings.get("slice_location_mm") is not None:
        raise ValueError("--all-slices runs every slice: leave out --slice and --slice-location")
    study, out = str(Path(study).absolute()), Path(out).absolute()
    tasks = [Task(study, study_name(study), k, str(out / f"slice-{k:02d}"))
             for k in range(count_slices(study, series=settings.get("series")))]
    make_folder(out, "output folder")
    rows = run_tasks(tasks, settings, workers=workers, scheduler=scheduler, log=log,
                     threads_per_worker=threads_per_worker, verbose=verbose)
    write_cohort(rows, out, name="slices")
    log(summary_line(rows, out / "slices.csv", "slices.json, slices.png"))
    return rows


def check_cluster_options(workers, scheduler, threads_per_worker) -> None:
    """ValueError for ``workers`` with ``scheduler``, or a count that is not a positive integer."""
    if scheduler is not None and workers is not None:
        raise ValueError("workers sizes a local cluster: give workers or scheduler, not both")
    for name, value in (("workers", workers), ("threads_per_worker", threads_per_worker)):
        if value is not None and (isinstance(value, bool) or not isinstance(value, int) or value < 1):
            raise ValueError(f"{name} must be a positive integer, got {value!r}")


def summary_line(rows: list[dict], table: Path, others: str) -> str:
    """The last line of a batch or stack: how many tasks were ok, skipped and failed, and where the table is."""
    counts = {status: sum(row["status"] == status for row in rows) for status in ("ok", "skipped", "failed")}
    skipped = f", {counts['skipped']} skipped" if counts["skipped"] else ""
    return f"{counts['ok']} ok{skipped}, {counts['failed']} failed: {table}, {others}"


def run_tasks(tasks: list[Task], settings: dict, *, workers: int | None, scheduler: str | None, log,
              threads_per_worker: int, verbose: bool) -> list[dict]:
    """The tasks on a local Dask cluster (``workers`` processes) or an existing ``scheduler``'s workers;
    the rows in task order, each task isolated (a lost worker fails its task only). Slices of a stack take
    their ED and ES from the stack's volume curve (``stack_phase_settings``)."""
    from distributed import Client

    cluster = None
    if scheduler is None:
        cluster = local_cluster(workers, threads_per_worker=threads_per_worker)
        client = Client(cluster)
    else:
        try:
            client = Client(scheduler)
        except OSError as error:
            raise RuntimeError(f"cannot reach the Dask scheduler at {scheduler}: {error}") from None
    try:
        info = client.scheduler_info()
        log(f"{len(tasks)} task{'s' * (len(tasks) != 1)} on {len(info['workers'])} worker(s) of "
            f"{'a local cluster' if cluster else scheduler}; thread limits: "
            f"{describe_thread_limits(client.run(worker_thread_environment))}")
        if "dashboard" in info.get("services", {}):
            log(f"dashboard: {client.dashboard_link}")
        task_settings = stack_phase_settings(client, tasks, settings, log)
        return run_on(client, tasks, task_settings, log=log, verbose=verbose)
    finally:
        client.close()
        if cluster is not None:
            cluster.close()


def run_on(client, tasks: list[Task], task_settings: list[dict], *, log, verbose: bool = False,
           line=None) -> list[dict]:
    """Each task with its settings on ``client``'s workers; the rows in task order, a line logged per task
    (``line(done, total, task, row)``, by default ``progress_line``)."""
    line = line or progress_line
    from distributed import as_completed

    rows: list = [None] * len(tasks)
    futures = {client.submit(run_task, task, own, pure=False): index
               for index, (task, own) in enumerate(zip(tasks, task_settings))}
    for done, future in enumerate(as_completed(futures), start=1):
        index = futures[future]
        try:
            rows[index] = future.result()
        except Exception as error:  # a lost worker (KilledWorker) fails its task only
            rows[index] = lost_task_row(tasks[index], task_settings[index], error)
        log(line(done, len(tasks), tasks[index], rows[index]))
        if verbose:
            log(f"         {rows[index]['out']}: recomputed {rows[index]['ran'] or 'nothing'}")
    return rows


def stack_phase_settings(client, tasks: list[Task], settings: dict, log) -> list[dict]:
    """Each task's settings: a stack's slices with the ED and ES of the stack's volume curve.

    ED and ES are events of the whole heart; a slice's own cavity area finds them poorly where the cavity is
    small (apex) or the valve plane moves through it (base). So the slices of each stack (tasks with a slice
    index) are first segmented, their cavity areas summed (``stages.phases.stack_phases``) and the ED and ES
    that the user did not give set for every slice of it. The first pass runs with the frames of the slice's
    last run (its ``run.toml``), so that a rerun reuses its segmentation; a fresh run segments each slice
    twice (the frames are part of the segment stage's key). A stack with one slice, a run that stops at
    ``load`` or a stack whose summed area shows no systole keeps each slice's own detection."""
    task_settings = [settings] * len(tasks)
    given = {key: settings[key] for key in ("ed_frame", "es_frame") if settings[key] is not None}
    stacks: dict[str, list[int]] = {}
    for index, task in enumerate(tasks):
        if task.slice is not None:
            stacks.setdefault(task.name, []).append(index)
    stacks = {name: members for name, members in stacks.items() if len(members) > 1}
    if len(given) == 2 or not stacks or settings["until"] == "load":
        return task_settings
    members = [index for indices in stacks.values() for index in indices]
    log(f"segmenting the {len(members)} slices first: the stack's ED and ES from its summed cavity area")
    first = run_on(client, [tasks[k] for k in members],
                   [{**settings, **_last_phases(tasks[k]), **given, "until": "segment"} for k in members], log=log,
                   line=segmented_line)
    ok = {index for index, row in zip(members, first) if row["status"] == "ok"}
    for name, indices in stacks.items():
        phases = _stack_phases([tasks[k] for k in indices if k in ok], given)
        if phases is None:
            log(f"{name}: no systole in the summed cavity area of its slices; each slice finds its own phases")
            continue
        log(f"{name}: ED {phases.ed}, ES {phases.es} from the summed cavity area of {len(ok & set(indices))} slices")
        for k in indices:
            task_settings[k] = {**settings, "ed_frame": phases.ed, "es_frame": phases.es}
    return task_settings


def _last_phases(task: Task) -> dict:
    """The ED / ES frames that the task's last run was given (its ``run.toml``), {} when none."""
    from elastomap.pipeline.config import load_config

    try:
        run = load_config(Path(task.out) / "run.toml")
    except (OSError, ValueError):
        return {}
    return {key: run[key] for key in ("ed_frame", "es_frame") if key in run}


def _stack_phases(tasks: list[Task], given: dict):
    """The phases of the slices' summed cavity area (``segment/phases.json``), None without a systole."""
    from elastomap.stages.phases import stack_phases

    if not tasks:
        return None
    areas = [json.loads((Path(task.out) / "segment" / "phases.json").read_text())["cavity_area_mm2"] for task in tasks]
    times = [json.loads((Path(task.out) / "load" / "study.json").read_text())["frame_times_s"] for task in tasks]
    frames = Counter(map(len, times)).most_common(1)[0][0]  # the stack's frame count
    times_s = np.median([t for t in times if len(t) == frames], axis=0)
    try:
        phases = stack_phases(areas, times_s, **given)
    except ValueError:
        return None
    return phases if phases.has_systole else None


def lost_task_row(task: Task, settings: dict, error: BaseException) -> dict:
    """The row of a task whose worker died (memory limit, crash) before it could return one."""
    row = {"study": task.name, "slice": settings.get("slice") if task.slice is None else task.slice, "status": "failed",
           "method": settings["method"], "out": task.out,
           "error": f"worker lost: {type(error).__name__}: {error}"}
    return {column: row.get(column) for column in COLUMNS}


def progress_line(done: int, total: int, task: Task, row: dict) -> str:
    seconds = "" if row["seconds"] is None else f"{row['seconds']:6.1f} s"
    if row["status"] != "ok":
        detail = row["error"]
    else:
        median = "" if row["median_kpa"] is None else (f"median E {row['median_kpa']:.1f} kPa" if row["scale"] != "relative"
                                                       else "relative map")
        scores = "no infarct scores (no mask, or an empty one)" if row["auc"] is None else \
            f"auc {row['auc']:.3f}, ratio {row['ratio']:.2f}"
        detail = ", ".join(part for part in (scores, median) if part)
    if row["status"] == "ok" and not row["ran"]:
        detail += " (all stages reused)"
    width = len(str(total))
    return f"[{done:>{width}}/{total}] {task.label:<20} {row['status']:<6} {seconds:>8}  {detail}"


def segmented_line(done: int, total: int, task: Task, row: dict) -> str:
    """The stack's first pass, a line per slice segmented (``stack_phase_settings``)."""
    detail = f"{row['seconds']:.1f} s" if row["status"] == "ok" else f"{row['status']}: {row['error']}"
    return f"  segmented [{done:>{len(str(total))}}/{total}] {task.label} {detail}"


def write_cohort(rows: list[dict], root: Path, name: str = "cohort") -> None:
    """``NAME.csv`` and ``NAME.json`` (one row per task, columns ``COLUMNS``) and ``NAME.png`` in ``root``."""
    with open(root / f"{name}.csv", "w", newline="", encoding="utf-8") as handle:
        writer = csv.DictWriter(handle, fieldnames=COLUMNS)
        writer.writeheader()
        writer.writerows({key: "" if value is None else value for key, value in row.items()} for row in rows)
    (root / f"{name}.json").write_text(json.dumps(rows, indent=2, default=float) + "\n", encoding="utf-8")
    write_cohort_figure(root / f"{name}.png", rows, name)


def write_cohort_figure(path: Path, rows: list[dict], title: str = "cohort") -> None:
    """Strip plots (points over a box) of AUC, stiffness ratio and median E across the ok rows, and the
    counts of ok, skipped and failed tasks."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    ok = [row for row in rows if row["status"] == "ok"]
    # Axes from 0, so that a spread reads against the size of the value (and a ratio against 1).
    panels = (("auc", "infarct AUC"), ("ratio", "stiffness ratio infarct / remote"), ("median_kpa", "median E (kPa)"))
    fig = Figure(figsize=(16, 4.6))
    FigureCanvasAgg(fig)
    axes = fig.subplots(1, 4)
    # Evenly spread offsets instead of random jitter: the same rows give the same picture.
    for ax, (key, title) in zip(axes, panels):
        values = np.array([row[key] for row in ok if row[key] is not None and math.isfinite(row[key])], dtype=float)
        ax.set_title(title, fontsize=13)
        ax.tick_params(labelsize=11)
        if not len(values):
            ax.set_xticks([])
            ax.text(0.5, 0.5, "no values", ha="center", va="center", transform=ax.transAxes, fontsize=12)
            continue
        ax.boxplot(values, positions=[0], widths=0.5, showfliers=False, medianprops={"color": "k"})
        offsets = np.linspace(-0.15, 0.15, len(values)) if len(values) > 1 else np.zeros(1)
        ax.plot(offsets, values, "o", color="tab:blue", ms=7, alpha=0.8)
        top = values.max()
        if key == "ratio":
            truths = sorted({row["ratio_true"] for row in ok if row["ratio_true"] is not None})
            for k, truth in enumerate(truths):
                ax.axhline(truth, color="tab:red", ls="--", lw=1.2, label="true ratio" if k == 0 else None)
            ax.axhline(1.0, color="0.5", ls=":", lw=1.2, label="no contrast")
            ax.legend(fontsize=11, loc="lower right")
            top = max([top, *truths])
        ax.set_ylim(0, 1.05 if key == "auc" else 1.15 * top)
        ax.set_xlim(-0.6, 0.6)
        ax.set_xticks([])
        ax.set_xlabel(f"n = {len(values)}, median {np.median(values):.3g}", fontsize=12)
    skipped = sum(row["status"] == "skipped" for row in rows)
    failed = len(rows) - len(ok) - skipped
    bars = axes[3].bar(["ok", "skipped", "failed"], [len(ok), skipped, failed], color=["tab:green", "tab:orange", "tab:red"])
    axes[3].bar_label(bars, fontsize=13)
    axes[3].set_title("tasks", fontsize=13)
    axes[3].set_ylim(0, max(len(ok), skipped, failed, 1) * 1.2)
    axes[3].yaxis.get_major_locator().set_params(integer=True)
    axes[3].tick_params(labelsize=12)
    fig.suptitle(f"{title}: {len(rows)} task{'s' * (len(rows) != 1)}, {len(ok)} ok, {skipped} skipped, {failed} failed",
                 fontsize=14)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
