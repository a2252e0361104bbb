"""The run settings file (pipeline.config) and the output-folder table (pipeline.inspect)."""
import json
import math
import tomllib

import pytest

from elastomap.pipeline.config import RUN_DEFAULTS, dump_toml, load_config, merge_settings
from elastomap.pipeline.inspect import inspect_records, inspect_run


def write(tmp_path, text, name="run.toml"):
    path = tmp_path / name
    path.write_text(text)
    return path


def test_defaults_dump_and_load_back_to_the_same_settings(tmp_path):
    path = write(tmp_path, dump_toml(RUN_DEFAULTS))
    assert merge_settings(RUN_DEFAULTS, load_config(path), {}) == RUN_DEFAULTS


def test_every_kind_of_value_round_trips_exactly(tmp_path):
    settings = dict(RUN_DEFAULTS, method="ekf", tracker="fused", element_size_mm=2.5, element_order=2,
                    use_mask=True, truth_motion=True, reference_kpa=12.345678901234567, poisson=0.3,
                    prior_std=1e-5, gamma=1.5, process_std=0.01, passes=3, bounds=[0.1, 1e20],
                    until="identify", from_stage="mesh", force=True, slice=3, slice_location_mm=-42.5, venc=1500.0,
                    series="1.2.840.113619.2.5", frame_interval_s=0.0375, lv_center=[128.0, 140.5],
                    infarct_mask=str(tmp_path / "scar.nii.gz"), ed_frame=0, es_frame=9)
    text = dump_toml(settings)
    assert "\nfrom = \"mesh\"" in text and "[run]" in text
    assert load_config(write(tmp_path, text)) == settings


def test_none_is_written_as_a_comment_and_reads_back_as_the_default(tmp_path):
    text = dump_toml(RUN_DEFAULTS)
    assert "# passes = (not given: the method's own number of passes)" in text
    assert "# slice = (not given: the middle slice of a DICOM / NIfTI stack)" in text and "method default" not in text
    loaded = load_config(write(tmp_path, text))
    assert "passes" not in loaded and "from_stage" not in loaded
    assert loaded == {k: v for k, v in RUN_DEFAULTS.items() if v is not None}


def test_dump_is_valid_toml_under_a_run_table():
    document = tomllib.loads(dump_toml(RUN_DEFAULTS))
    assert set(document) == {"run", "segment"} and document["segment"] == {}
    assert document["run"]["bounds"] == [0.05, 20.0]


def test_unknown_key_names_the_key_the_file_a_suggestion_and_the_valid_keys(tmp_path):
    path = write(tmp_path, "[run]\nelement_sise_mm = 2.0\n")
    with pytest.raises(ValueError) as caught:
        load_config(path)
    message = str(caught.value)
    assert "element_sise_mm" in message and str(path) in message
    assert "did you mean 'element_size_mm'" in message
    assert "prior_std" in message and "from" in message


def test_unknown_table_is_an_unknown_key(tmp_path):
    with pytest.raises(ValueError, match="unknown setting 'identify'"):
        load_config(write(tmp_path, "[identify]\ngamma = 2.0\n"))


@pytest.mark.parametrize("line, words", [
    ('element_size_mm = "3"', ["element_size_mm", "number", "'3'"]),
    ("use_mask = 1", ["use_mask", "boolean", "1"]),
    ("element_order = 1.0", ["element_order", "integer", "1.0"]),
    ("element_order = 3", ["element_order", "3"]),
    ("passes = 2.5", ["passes", "integer", "2.5"]),
    ("passes = 0", ["passes", "positive", "0"]),
    ('method = "kalman"', ["method", "npfsi", "'kalman'"]),
    ('tracker = "optical"', ["tracker", "velocity", "'optical'"]),
    ('until = "plot"', ["until", "identify", "'plot'"]),
    ('from = "plot"', ["from_stage", "segment", "'plot'"]),
    ("bounds = [20.0, 0.05]", ["bounds", "0 < low < 1 < high"]),
    ("bounds = [2.0, 5.0]", ["bounds", "relative to reference_kpa"]),
    ("bounds = [-1.0, 2.0]", ["bounds", "[-1.0, 2.0]"]),
    ("bounds = [0.5]", ["bounds", "[0.5]"]),
    ("bounds = 2.0", ["bounds", "2.0"]),
    ("gamma = true", ["gamma", "number", "True"]),
    ("poisson = 0.5", ["poisson", "0.5"]),
    ("slice = -1", ["slice", ">= 0", "-1"]),
    ("slice = 1.5", ["slice", "integer", "1.5"]),
    ('slice-location-mm = "mid"', ["slice_location_mm", "number", "'mid'"]),
    ("venc = 0", ["venc", "positive", "mm/s"]),
    ('series = ""', ["series", "SeriesInstanceUID or SeriesNumber"]),
    ("frame-interval-s = -0.04", ["frame_interval_s", "positive", "-0.04"]),
])
def test_wrong_value_names_the_key_what_was_expected_and_the_value(tmp_path, line, words):
    path = write(tmp_path, f"[run]\n{line}\n")
    with pytest.raises(ValueError) as caught:
        load_config(path)
    for word in [*words, str(path)]:
        assert word in str(caught.value)


def test_a_series_number_may_be_a_toml_integer_and_is_kept_as_text(tmp_path):
    assert load_config(write(tmp_path, "[run]\nseries = 7\nslice = 0\n")) == {"series": "7", "slice": 0}


def test_ints_are_accepted_where_floats_are_expected(tmp_path):
    loaded = load_config(write(tmp_path, "reference_kpa = 60\nbounds = [0.1, 10]\n"))
    assert loaded == {"reference_kpa": 60.0, "bounds": [0.1, 10.0]}
    assert isinstance(loaded["reference_kpa"], float)


def test_dashes_and_underscores_are_the_same_key_at_top_level_and_in_run(tmp_path):
    dashed = load_config(write(tmp_path, "element-size-mm = 2.0\n[run]\nprior-std = 0.25\nuse-mask = true\n", "a.toml"))
    plain = load_config(write(tmp_path, "[run]\nelement_size_mm = 2.0\nprior_std = 0.25\nuse_mask = true\n", "b.toml"))
    assert dashed == plain == {"element_size_mm": 2.0, "prior_std": 0.25, "use_mask": True}


def test_a_key_given_twice_is_an_error(tmp_path):
    with pytest.raises(ValueError, match="given twice"):
        load_config(write(tmp_path, "element-size-mm = 2.0\n[run]\nelement_size_mm = 2.5\n"))


def test_toml_syntax_error_names_the_file(tmp_path):
    path = write(tmp_path, "[run]\nmethod = ekf\n")
    with pytest.raises(ValueError) as caught:
        load_config(path)
    assert str(path) in str(caught.value) and "not valid TOML" in str(caught.value)


def test_missing_file_is_named(tmp_path):
    with pytest.raises(FileNotFoundError, match="nowhere.toml"):
        load_config(tmp_path / "nowhere.toml")


def test_command_line_beats_file_beats_defaults_and_none_means_not_given():
    config = {"method": "ekf", "gamma": 2.0, "use_mask": True}
    cli = {"method": "ls", "gamma": None, "use_mask": None, "passes": 4}
    merged = merge_settings(RUN_DEFAULTS, config, cli)
    assert merged["method"] == "ls"          # command line over file
    assert merged["gamma"] == 2.0            # file over defaults; None on the command line is "not given"
    assert merged["use_mask"] is True
    assert merged["passes"] == 4             # command line over defaults
    assert merged["tracker"] == "auto"       # defaults where nobody says
    assert set(merged) == set(RUN_DEFAULTS)


def test_merge_leaves_the_defaults_untouched_and_checks_the_command_line():
    merged = merge_settings(RUN_DEFAULTS, {}, {})
    merged["bounds"].append(1.0)
    assert RUN_DEFAULTS["bounds"] == [0.05, 20.0]
    with pytest.raises(ValueError, match="command line"):
        merge_settings(RUN_DEFAULTS, {}, {"element_order": 5})
    with pytest.raises(ValueError, match="unknown setting 'studdy'"):
        merge_settings(RUN_DEFAULTS, {}, {"studdy": "x"})


def fake_run(out):
    """A run stopped while writing track: load and segment done, .track.partial left over."""
    out.mkdir()
    for stage, seconds, settings, summary in [
        ("load", 0.5, {"slice": 3}, {"frames": 20}),
        ("segment", 1.25, {"use_mask": False, "smoothing": 0.123456},
         {"wall_area_mm2": 1234.5678, "dice_vs_mask": 0.912345}),
    ]:
        (out / stage).mkdir()
        record = {"stage": stage, "fingerprint": "abc", "settings": settings, "version": "0.1.0",
                  "seconds": seconds, "summary": summary}
        (out / stage / "stage.json").write_text(json.dumps(record))
    (out / ".track.partial").mkdir()
    return out


def test_records_say_ok_interrupted_and_missing_in_pipeline_order(tmp_path):
    records = inspect_records(fake_run(tmp_path / "out"))
    assert [r["stage"] for r in records] == ["load", "segment", "track", "mesh", "sample", "identify", "report"]
    assert [r["state"] for r in records] == ["ok", "ok", "interrupted", "missing", "missing", "missing", "missing"]
    assert math.isclose(records[1]["seconds"], 1.25) and records[2]["seconds"] is None


def test_table_shows_states_seconds_settings_and_figures(tmp_path):
    out = fake_run(tmp_path / "out")
    text = inspect_run(out)
    rows = {line.split()[0]: line for line in text.splitlines() if line.split() and line.split()[0] in
            ("load", "segment", "track", "mesh", "report")}
    assert str(out) in text.splitlines()[0] and "0.1.0" in text.splitlines()[0]
    assert "run.toml" not in text
    assert " ok " in rows["segment"] and "1.25" in rows["segment"]
    assert "use_mask=false" in rows["segment"] and "smoothing=0.1235" in rows["segment"]
    assert "wall_area_mm2=1235" in rows["segment"] and "dice_vs_mask=0.9123" in rows["segment"]
    assert "frames=20" in rows["load"]
    assert "interrupted" in rows["track"] and "missing" in rows["mesh"] and "missing" in rows["report"]


def test_table_mentions_run_toml_and_prints_long_settings_whole_on_wrapped_lines(tmp_path):
    out = fake_run(tmp_path / "out")
    (out / "run.toml").write_text(dump_toml(RUN_DEFAULTS))
    record = json.loads((out / "load" / "stage.json").read_text())
    record["settings"] = {f"setting_{i}": i for i in range(30)}
    (out / "load" / "stage.json").write_text(json.dumps(record))
    text = inspect_run(out)
    assert "run.toml" in text.splitlines()[0] and "…" not in text
    lines = text.splitlines()
    start = next(k for k, line in enumerate(lines) if line.startswith("load"))
    end = next(k for k, line in enumerate(lines) if line.startswith("segment"))
    column = lines[start].index("setting_0")
    # The load row and its continuation lines hold the settings column; two spaces end the column.
    pieces = [line[column:].split("  ")[0] for line in lines[start:end]]
    assert " ".join(pieces).split() == [f"setting_{i}={i}" for i in range(30)]
    assert end - start > 1 and all(len(piece) <= 60 for piece in pieces)


def test_a_relative_modulus_is_labelled_relative_not_kpa(tmp_path):
    out = fake_run(tmp_path / "out")
    (out / "identify").mkdir()
    record = {"stage": "identify", "fingerprint": "abc", "version": "0.1.0", "seconds": 1.0,
              "settings": {"method": "ekf", "reference_kpa": 50.0},
              "summary": {"median_kpa": 50.0, "scale": "relative", "diverged": False}}
    (out / "identify" / "stage.json").write_text(json.dumps(record))
    row = next(line for line in inspect_run(out).splitlines() if line.startswith("identify"))
    assert "relative stiffness (scaled to median 50 kPa)" in row
    assert "median_kpa" not in row and "median=50" in row


@pytest.mark.parametrize("make", ["empty", "absent"])
def test_inspect_without_a_run_raises(tmp_path, make):
    out = tmp_path / "out"
    if make == "empty":
        out.mkdir()
    with pytest.raises(FileNotFoundError, match="no elastomap run in .*elastomap run STUDY --out"):
        inspect_run(out)
