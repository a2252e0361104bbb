"""What a newcomer meets in the first hour: folders kept safe, one-line errors with the right exit
codes, interrupts that say where the next run resumes, honest warnings, a light command line."""
import errno
import importlib.abc
import json
import subprocess
import sys
import tempfile
from pathlib import Path

import pytest

from elastomap.pipeline.cli import main
from elastomap.pipeline.phantom import STUDY_ENTRIES, make_phantom

ROOT = Path(__file__).resolve().parents[1]
SMALL = dict(size=72, spacing=1.4, frames=10, seed=5)


@pytest.fixture(scope="module")
def study(tmp_path_factory):
    path = tmp_path_factory.mktemp("phantom") / "study"
    make_phantom(path, **SMALL)
    return path


def test_phantom_refuses_an_existing_folder_that_is_not_its_own_and_deletes_nothing(tmp_path, capsys):
    notes = tmp_path / "notes"
    (notes / "sub").mkdir(parents=True)
    (notes / "a.txt").write_text("keep me")
    assert main(["phantom", str(notes), "--frames", "4"]) == 2
    err = capsys.readouterr().err
    assert "not a phantom study written by elastomap" in err and "--force" in err and "Traceback" not in err
    assert sorted(p.name for p in notes.iterdir()) == ["a.txt", "sub"]
    assert not list(tmp_path.glob(".notes*")), "no temporary folder left behind"


def test_phantom_with_force_writes_its_entries_beside_the_users_files(tmp_path):
    notes = tmp_path / "notes"
    (notes / "sub").mkdir(parents=True)
    (notes / "a.txt").write_text("keep me")
    assert main(["phantom", str(notes), "--frames", "4", "--force"]) == 0
    assert (notes / "a.txt").read_text() == "keep me" and (notes / "sub").is_dir()
    assert all((notes / entry).exists() for entry in STUDY_ENTRIES)
    # Its own study may be rewritten without --force, and the user's files still stay.
    assert main(["phantom", str(notes), "--frames", "5"]) == 0
    assert (notes / "a.txt").exists() and len(list((notes / "magnitude").iterdir())) == 5


def test_phantom_onto_a_file_or_under_one_is_one_line_exit_2(tmp_path, capsys):
    blocker = tmp_path / "file"
    blocker.write_text("x")
    assert main(["phantom", str(blocker)]) == 2
    assert main(["phantom", str(blocker / "study")]) == 2
    err = capsys.readouterr().err
    assert err.count("elastomap: error:") == 2 and "is a file, not a folder" in err and "Traceback" not in err
    assert blocker.read_text() == "x"


def test_an_output_folder_under_a_file_is_one_line_exit_2(study, tmp_path, capsys):
    blocker = tmp_path / "file"
    blocker.write_text("x")
    assert main(["run", str(study), "--out", str(blocker / "out")]) == 2
    err = capsys.readouterr().err.strip()
    assert err == f"elastomap: error: cannot write the output folder {blocker / 'out'}: {blocker} is a file, not a folder"


def test_an_output_folder_on_a_read_only_disk_is_one_line_exit_2(study, tmp_path, capsys, monkeypatch):
    def read_only(*args, **kwargs):
        raise OSError(errno.EROFS, "Read-only file system")

    monkeypatch.setattr(tempfile, "TemporaryFile", read_only)
    assert main(["run", str(study), "--out", str(tmp_path / "out")]) == 2
    assert "cannot write the output folder" in (err := capsys.readouterr().err) and "Read-only file system" in err
    assert len(err.strip().splitlines()) == 1


def test_an_output_inside_the_study_is_refused_before_anything_is_written(study, capsys):
    before = sorted(p.name for p in study.iterdir())
    assert main(["run", str(study), "--out", str(study / "out")]) == 2
    assert "inside the study" in capsys.readouterr().err
    assert sorted(p.name for p in study.iterdir()) == before


def test_ctrl_c_during_identify_exits_130_naming_the_stage_and_the_next_run_resumes(study, tmp_path, capsys,
                                                                                  monkeypatch):
    import elastomap.stages.identify.wall as wall

    def interrupted(*args, **kwargs):
        raise KeyboardInterrupt

    real = wall.identify_wall
    monkeypatch.setattr(wall, "identify_wall", interrupted)
    out = tmp_path / "out"
    assert main(["run", str(study), "--out", str(out), "-q"]) == 130
    err = capsys.readouterr().err.strip()
    assert err == "elastomap: interrupted during identify; the next run resumes there"
    assert (out / "sample" / "stage.json").exists() and not (out / "identify").exists()
    monkeypatch.setattr(wall, "identify_wall", real)
    assert main(["run", str(study), "--out", str(out)]) == 0
    lines = capsys.readouterr().out.splitlines()
    assert [line.split()[1] for line in lines if line.split()[0] in ("load", "sample", "identify")] == \
        ["reused", "reused", "ran"]


def test_ctrl_c_while_the_pipeline_is_being_imported_exits_130(study, tmp_path, capsys, monkeypatch):
    class Interrupt(importlib.abc.MetaPathFinder):
        def find_spec(self, name, path=None, target=None):
            if name == "elastomap.pipeline.run":
                raise KeyboardInterrupt
            return None

    monkeypatch.delitem(sys.modules, "elastomap.pipeline.run", raising=False)
    monkeypatch.setattr(sys, "meta_path", [Interrupt(), *sys.meta_path])
    assert main(["run", str(study), "--out", str(tmp_path / "out")]) == 130
    assert capsys.readouterr().err.strip() == "elastomap: interrupted"


def test_an_unexpected_error_is_one_line_exit_1_and_debug_shows_the_traceback(study, tmp_path, capsys, monkeypatch):
    def broken(*args, **kwargs):
        raise ZeroDivisionError("a bug")

    monkeypatch.setattr("elastomap.stages.identify.wall.identify_wall", broken)
    assert main(["run", str(study), "--out", str(tmp_path / "out"), "-q"]) == 1
    err = capsys.readouterr().err.strip()
    assert err.startswith("elastomap: internal error (ZeroDivisionError: a bug)") and "--debug" in err
    assert len(err.splitlines()) == 1
    with pytest.raises(ZeroDivisionError):
        main(["--debug", "run", str(study), "--out", str(tmp_path / "out"), "-q"])


def test_stage_refuses_to_rerun_missing_earlier_stages_silently(study, tmp_path, capsys):
    out = tmp_path / "out"
    assert main(["run", str(study), "--out", str(out), "--until", "mesh", "-q"]) == 0
    assert main(["stage", "identify", "--in", str(out), "--out", str(tmp_path / "other")]) == 2
    err = capsys.readouterr().err
    assert "sample" in err and "--until sample" in err
    assert not (tmp_path / "other").exists()


def test_stage_says_when_an_earlier_stage_must_be_recomputed_for_new_settings(study, tmp_path, capsys):
    out = tmp_path / "out"
    assert main(["run", str(study), "--out", str(out), "--until", "sample", "-q"]) == 0
    assert main(["stage", "sample", "--in", str(out), "--out", str(out), "--element-size-mm", "4"]) == 0
    printed = capsys.readouterr().out
    assert "note: mesh is not current for these settings: recomputing it before sample" in printed


def test_a_reused_stage_does_not_print_its_old_time_as_time_spent(study, tmp_path, capsys):
    out = tmp_path / "out"
    assert main(["run", str(study), "--out", str(out), "--until", "segment"]) == 0
    assert main(["run", str(study), "--out", str(out), "--until", "segment"]) == 0
    second = capsys.readouterr().out.splitlines()[-2:]
    assert all(line.split()[1:3] == ["reused", "cached"] for line in second), second
    assert not any(" s " in line for line in second)


def test_a_two_frame_study_warns_of_too_few_frames_and_too_little_motion(tmp_path, capsys):
    make_phantom(tmp_path / "two", **{**SMALL, "frames": 2})
    assert main(["run", str(tmp_path / "two"), "--out", str(tmp_path / "out")]) == 0
    printed = capsys.readouterr().out
    assert "warning: only 1 frame(s) after the reference" in printed
    assert "less than a pixel (1.4 mm)" in printed
    report = json.loads((tmp_path / "out" / "report" / "report.json").read_text())
    assert any("only 1 frame(s)" in w for w in report["warnings"])
    assert any("less than a pixel" in w for w in report["warnings"])


def test_a_normal_study_carries_no_data_warning(study, tmp_path):
    assert main(["run", str(study), "--out", str(tmp_path / "out"), "-q"]) == 0
    assert json.loads((tmp_path / "out" / "report" / "report.json").read_text())["warnings"] == []


def test_python_warnings_reach_the_user_as_one_clean_line(capsys, monkeypatch):
    import warnings

    def warn_like_a_stage(args):
        warnings.warn("something the user can act on", UserWarning, stacklevel=2)
        return 0

    monkeypatch.setattr("elastomap.pipeline.cli.dispatch", warn_like_a_stage)
    assert main(["inspect", "anything"]) == 0
    assert capsys.readouterr().err == "warning: something the user can act on\n"


def test_phantom_help_gives_every_default_and_the_angle_convention():
    done = subprocess.run([sys.executable, "-m", "elastomap.pipeline", "phantom", "--help"], capture_output=True, text=True,
                          cwd=ROOT)
    text = " ".join(done.stdout.split())
    for option in ("--frames", "--snr-db", "--seed", "--infarct-center-deg", "--infarct-width-deg"):
        assert option in text
    assert text.count("(default:") >= 15
    assert "90 = inferior" in text and "270 = anterior" in text and "180 = septal" in text


@pytest.mark.parametrize("angle, region", [(0, "inferolateral"), (45, "inferolateral"), (90, "inferior"),
                                           (160, "inferoseptal"), (200, "anteroseptal"), (270, "anterior"),
                                           (-20, "anterolateral"), (330, "anterolateral")])
def test_wall_region_names_the_direction_in_the_radiological_convention(angle, region):
    from elastomap.stages.phantom.anatomy import wall_region

    assert wall_region(angle) == region


def test_the_command_line_imports_nothing_heavy_for_help():
    code = ("import sys; from elastomap.pipeline.cli import build_parser; build_parser(); "
            "print(sorted(m for m in ('numpy', 'scipy', 'matplotlib', 'dask', 'cv2', 'skimage') if m in sys.modules))")
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=ROOT)
    assert done.stdout.strip() == "[]", done.stdout + done.stderr


def test_an_identical_rerun_imports_neither_matplotlib_nor_dask_nor_scipy_stats(study, tmp_path):
    out = tmp_path / "out"
    assert main(["run", str(study), "--out", str(out), "-q"]) == 0
    code = (f"import sys; from elastomap.pipeline.cli import main; assert main(['run', {str(study)!r}, '--out', {str(out)!r}, "
            "'-q']) == 0; print(sorted(m for m in ('matplotlib', 'dask', 'scipy.stats', 'meshio') if m in sys.modules))")
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=ROOT)
    assert done.stdout.strip() == "[]", done.stdout + done.stderr
