"""``elastomap run``: the stages in order, cached, each writing its arrays and a debug picture."""
from __future__ import annotations

import json
import shutil
from pathlib import Path

from elastomap.pipeline.artifacts import ArtifactStore
from elastomap.pipeline.config import RUN_DEFAULTS, STAGE_NAMES, dump_toml, merge_settings
from elastomap.pipeline.load import LOAD_OPTIONS, load_study


class Runner:
    """Decides, stage by stage, whether to reuse or recompute, and logs a line per stage."""

    def __init__(self, store: ArtifactStore, settings: dict, log, verbose: bool):
        self.store, self.settings, self.log, self.verbose = store, settings, log, verbose
        self.status: dict = {}
        self.current = "load"
        start = settings.get("from_stage")
        self.first_forced = STAGE_NAMES.index(start) if start else (0 if settings["force"] else len(STAGE_NAMES))

    def needs(self, name: str, key: str) -> bool:
        forced = STAGE_NAMES.index(name) >= self.first_forced
        run = forced or not self.store.is_current(name, key)
        if run and not forced and self.settings.get("from_stage") and self.log is not None:
            # `--from` / `stage` promise to reuse what comes before: say when that cannot be kept.
            reason = "was not computed yet" if not (self.store.root / name).exists() else "is not current for these settings"
            self.log(f"note: {name} {reason}: recomputing it before {self.settings['from_stage']}")
        self.status[name] = "ran" if run else "reused"
        self.current = name
        return run

    def done(self, name: str, summary: str) -> None:
        if self.log is not None:
            # A reused stage took no time now: its old wall time would read as time spent.
            timing = f"{self.store.seconds(name):6.2f} s" if self.status[name] == "ran" else f"{'cached':>8}"
            self.log(f"{name:<8} {self.status[name]:<7} {timing}  {summary}")
            if self.verbose:
                record = json.loads((self.store.root / name / "stage.json").read_text())
                self.log(f"         settings {record['settings']}  fingerprint {record['fingerprint']}")


def run_pipeline(study_path, out, *, log=print, verbose=False, show_progress=False, **settings) -> dict:
    """Run the stages load .. report (``until``), cached; returns {stage: 'ran'|'reused'}.

    ``settings`` are the keys of ``pipeline.config.RUN_DEFAULTS`` (the command line's options);
    the study is read and checked before anything is written to ``out``.
    """
    settings = merge_settings(RUN_DEFAULTS, None, settings)
    until = settings["until"]
    if settings["from_stage"] and STAGE_NAMES.index(settings["from_stage"]) > STAGE_NAMES.index(until):
        raise ValueError(f"--from {settings['from_stage']} comes after --until {until}")
    study_path = Path(study_path)
    check_output_outside(study_path, Path(out))
    load_options = {key: settings[key] for key in LOAD_OPTIONS}
    try:
        sequence = load_study(study_path, **load_options)
    except KeyboardInterrupt:
        raise KeyboardInterrupt("interrupted while reading the study; nothing was written") from None
    if settings["truth_motion"] and not (study_path / "truth" / "displacement.npy").exists():
        raise FileNotFoundError(f"--truth-motion needs {study_path / 'truth' / 'displacement.npy'} (a phantom study)")
    store = ArtifactStore(out)
    (store.root / "run.toml").write_text(dump_toml(settings))
    runner = Runner(store, settings, log, verbose)
    try:
        return run_stages(runner, sequence, study_path, load_options, settings, log=log, show_progress=show_progress)
    except KeyboardInterrupt:
        # Finished stages are on disk (each written atomically); the one in progress left nothing a run trusts.
        raise KeyboardInterrupt(f"interrupted during {runner.current}; the next run resumes there") from None


def check_output_outside(study_path: Path, out: Path) -> None:
    """Refuse an output folder inside the study folder: stage folders must not be written into the input."""
    if study_path.is_dir() and out.resolve().is_relative_to(study_path.resolve()):
        raise ValueError(f"--out {out} is inside the study {study_path}: the run would write its stage folders into "
                         "the input; choose an output folder outside it")


def run_stages(runner: Runner, sequence, study_path: Path, load_options: dict, settings: dict, *, log,
               show_progress: bool) -> dict:
    """The stages load .. ``until`` on a loaded study, each reused when current; {stage: 'ran'|'reused'}.

    Each stage's key folds in the upstream keys, so a stage is current exactly when everything it
    depends on is unchanged (``stage_steps``)."""
    from elastomap.pipeline.stage_steps import STAGES, RunContext

    ctx = RunContext(sequence, study_path, settings, runner.store, log, show_progress, load_options)
    for stage in STAGES[: STAGE_NAMES.index(settings["until"]) + 1]:
        key = ctx.keys[stage.name] = stage.key(ctx)
        computed = runner.needs(stage.name, key)
        if computed:
            with runner.store.stage(stage.name, key, stage.settings(ctx)) as folder:
                folder.summary = stage.compute(ctx, folder)
            if stage.committed is not None:
                stage.committed(ctx)
        runner.done(stage.name, stage.read(ctx))
        if stage.notes is not None:
            stage.notes(ctx)
    return runner.status


def run_stage(name: str, source, out, *, log=print, verbose=False, show_progress=False, **settings) -> dict:
    """One stage on the artifacts of the run in ``source``, written to ``out``.

    The stages before ``name`` are copied from ``source`` (and reused when still current);
    ``name`` is recomputed with ``settings`` and the run stops after it.
    """
    source, out = Path(source), Path(out)
    study_json = source / "load" / "study.json"
    missing = [stage for stage in STAGE_NAMES[: STAGE_NAMES.index(name)] if not (source / stage / "stage.json").exists()]
    if missing or not study_json.exists():
        before = STAGE_NAMES[STAGE_NAMES.index(name) - 1] if name != "load" else "load"
        raise FileNotFoundError(f"{source} lacks the stage(s) {', '.join(missing or ['load'])} that {name} needs: "
                                f"run `elastomap run STUDY --out {source} --until {before}` first")
    if source.resolve() != out.resolve():
        out.mkdir(parents=True, exist_ok=True)
        for stage in STAGE_NAMES[: STAGE_NAMES.index(name)]:
            if (source / stage / "stage.json").exists():
                shutil.copytree(source / stage, out / stage, dirs_exist_ok=True)
    study = json.loads(study_json.read_text())["source"]
    # The slice, series, ... the earlier run read, unless given again: else the load stage would read another.
    loaded = json.loads((source / "load" / "stage.json").read_text()).get("settings", {})
    settings = {**settings, **{key: loaded.get(key) for key in LOAD_OPTIONS if settings.get(key) is None}}
    return run_pipeline(study, out, log=log, verbose=verbose, show_progress=show_progress,
                        **{**settings, "from_stage": name, "until": name, "force": False})
