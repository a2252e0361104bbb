"""Settings of ``elastomap run``: defaults, a TOML settings file, and the command line over both.

A settings file holds the keys of ``RUN_DEFAULTS`` at its top level and/or in a ``[run]`` table;
dashes and underscores are the same (``element-size-mm`` is ``element_size_mm``) and ``from`` is
``from_stage``::

    [run]
    method = "ekf"
    element-size-mm = 2.5
    bounds = [0.1, 10.0]

    [segment]               # any field of stages.segment.SegmentSettings (mm, or fractions)
    stack-offset-mm = 15.0

Precedence is command line > settings file > defaults (``merge_settings``). ``dump_toml`` writes
the settings of a run back as such a file, so ``OUT/run.toml`` can rerun it.
"""
from __future__ import annotations

import difflib
import json
import math
import tomllib
from collections.abc import Mapping
from pathlib import Path

from elastomap.stages.names import METHODS, TRACKERS
from elastomap.stages.wall_settings import WALL_PRIORS, WallSettings

STAGE_NAMES = ("load", "segment", "track", "mesh", "sample", "identify", "report")
# "auto": velocity when the study has phase-contrast velocity, else flow (magnitude-only input).
TRACKER_NAMES = ("auto", *TRACKERS)

_WALL = WallSettings()  # the identify stage's defaults, stated there once

RUN_DEFAULTS: dict = {
    "method": "npfsi",
    "tracker": "auto",
    "element_size_mm": 3.0,
    "element_order": 1,
    "use_mask": False,
    "lv_center": None,
    "truth_motion": False,
    "reference_kpa": _WALL.theta0,
    "poisson": 0.47,
    "prior_std": _WALL.prior_std,
    "gamma": _WALL.gamma,
    "process_std": _WALL.process_std,
    "passes": _WALL.passes,
    "bounds": list(_WALL.bounds),
    "prior_length_mm": _WALL.prior_length,
    "model_error": _WALL.model_error,
    "ls_residual": _WALL.ls_residual,
    "wall_prior": _WALL.prior,
    # How the wall is loaded (SPEC section 11): "pressure", the free body under the study's cavity pressure or,
    # without one, a nominal waveform on the detected phases; "prescribed", the measured endo- and epicardial
    # motion imposed and only the interior's equations fitted (relative stiffness).
    "wall_load": "pressure",
    "until": "report",
    "from_stage": None,
    "force": False,
    # Load settings (pipeline.load.LOAD_OPTIONS): what to read from DICOM or NIfTI input; None = not given.
    "slice": None,
    "slice_location_mm": None,
    "venc": None,
    "series": None,
    "frame_interval_s": None,
    "infarct_mask": None,
    # The cardiac phases, frame indices 0-based: override meta.json's ed_frame / es_frame and the detection from the
    # cavity area (a DICOM or NIfTI study has no meta.json; a stack's runs take them from the stack's volume curve).
    "ed_frame": None,
    "es_frame": None,
    # Overrides of the segmenter's settings (stages.segment.SegmentSettings), from a [segment] table.
    "segment": {},
}

# What a setting left out (None) means, for the comments of ``dump_toml``.
UNSET_MEANS = {
    "lv_center": "located automatically",
    "passes": "the method's own number of passes",
    "from_stage": "every stage reused when current",
    "slice": "the middle slice of a DICOM / NIfTI stack",
    "slice_location_mm": "the slice chosen by --slice",
    "venc": "read from the DICOM headers",
    "series": "the folder's magnitude series",
    "frame_interval_s": "read from the trigger times or the NIfTI header",
    "infarct_mask": "none (a study folder's infarct_mask.png)",
    "ed_frame": "meta.json's, else detected (a stack: from the summed cavity area of its slices)",
    "es_frame": "meta.json's, else detected (a stack: from the summed cavity area of its slices)",
}

# Keys whose name in a settings file differs from the settings key (``from`` is a Python keyword).
_FILE_NAMES = {"from_stage": "from"}
_ALIASES = {"from": "from_stage"}


def _choice(names):
    def check(key, value, source):
        if not isinstance(value, str):
            raise _type_error(key, "a string", value, source)
        if value not in names:
            raise ValueError(f"{key} in {source} must be one of {', '.join(names)}, got {value!r}")
        return value

    return check


def _flag(key, value, source):
    if not isinstance(value, bool):
        raise _type_error(key, "a boolean (true or false)", value, source)
    return value


def _number(test, wanted):
    """A float setting that passes ``test``; ints are accepted and returned as floats."""

    def check(key, value, source):
        if isinstance(value, bool) or not isinstance(value, int | float):
            raise _type_error(key, "a number (float)", value, source)
        value = float(value)
        if not (math.isfinite(value) and test(value)):
            raise ValueError(f"{key} in {source} must be {wanted}, got {value!r}")
        return value

    return check


def _element_order(key, value, source):
    if isinstance(value, bool) or not isinstance(value, int):
        raise _type_error(key, "an integer", value, source)
    if value not in (1, 2):
        raise ValueError(f"{key} in {source} must be 1 (linear) or 2 (quadratic), got {value!r}")
    return value


def _passes(key, value, source):
    if value is None:
        return None
    if isinstance(value, bool) or not isinstance(value, int):
        raise _type_error(key, "an integer", value, source)
    if value < 1:
        raise ValueError(f"{key} in {source} must be a positive integer, got {value!r}")
    return value


def _bounds(key, value, source):
    wanted = "two numbers [low, high] with 0 < low < 1 < high (relative to reference_kpa)"
    if not isinstance(value, list | tuple) or len(value) != 2:
        raise _type_error(key, wanted, value, source)
    if any(isinstance(v, bool) or not isinstance(v, int | float) for v in value):
        raise _type_error(key, wanted, value, source)
    low, high = (float(v) for v in value)
    if not (math.isfinite(high) and 0 < low < 1 < high):
        raise ValueError(f"{key} in {source} must be {wanted}, got {list(value)!r}")
    return [low, high]


def _lv_center(key, value, source):
    """None, or [row, col] pixels of the left-ventricular centre (two non-negative numbers)."""
    if value is None:
        return None
    wanted = "two non-negative numbers [row, col] (pixels)"
    if not isinstance(value, list | tuple) or len(value) != 2 or any(
            isinstance(v, bool) or not isinstance(v, int | float) or not math.isfinite(v) or v < 0 for v in value):
        raise _type_error(key, wanted, value, source)
    return [float(v) for v in value]


def _from_stage(key, value, source):
    return None if value is None else _choice(STAGE_NAMES)(key, value, source)


def _optional(check):
    """``check`` for a setting whose None means "not given"."""
    return lambda key, value, source: None if value is None else check(key, value, source)


def _index(what: str):
    """A 0-based index setting (``what``: "slice", "frame")."""

    def check(key, value, source):
        if isinstance(value, bool) or not isinstance(value, int):
            raise _type_error(key, f"an integer (a {what} index, 0-based)", value, source)
        if value < 0:
            raise ValueError(f"{key} in {source} must be a {what} index >= 0, got {value!r}")
        return value

    return check


def _path(key, value, source):
    # Absolute where it was given: a batch worker may run in another folder.
    if not isinstance(value, str) or not value.strip():
        raise _type_error(key, "a file path (text)", value, source)
    return str(Path(value).expanduser().absolute())


def _series(key, value, source):
    # A SeriesNumber may come as a TOML integer; it is matched as text like a SeriesInstanceUID.
    if isinstance(value, int) and not isinstance(value, bool):
        return str(value)
    if not isinstance(value, str) or not value.strip():
        raise _type_error(key, "a SeriesInstanceUID or SeriesNumber (text)", value, source)
    return value.strip()


def _segment_overrides(key, value, source):
    """A table of ``SegmentSettings`` fields (dashes or underscores), checked by building the settings."""
    from dataclasses import fields

    from elastomap.stages.segment import SegmentSettings

    if not isinstance(value, dict):
        raise _type_error(key, "a table ([segment]) of segmentation settings", value, source)
    defaults = {f.name: f.default for f in fields(SegmentSettings)}
    overrides = {}
    for name, item in value.items():
        field_name = name.replace("-", "_")
        if field_name not in defaults:
            close = difflib.get_close_matches(field_name, list(defaults), n=1, cutoff=0.6)
            hint = f" (did you mean {close[0]!r}?)" if close else ""
            raise ValueError(f"unknown segmentation setting {name!r} in {source}{hint}; valid: {', '.join(defaults)}")
        # The value takes the type of the setting's default: a count, a number, a word or a pair.
        default, label = defaults[field_name], f"segment.{name}"
        numbers = lambda v: isinstance(v, int | float) and not isinstance(v, bool)  # noqa: E731
        if isinstance(default, int) and not isinstance(default, bool):
            if isinstance(item, bool) or not isinstance(item, int):
                raise _type_error(label, "an integer", item, source)
        elif isinstance(default, float):
            if not numbers(item):
                raise _type_error(label, "a number", item, source)
            item = float(item)
        elif isinstance(default, tuple):
            if not isinstance(item, list | tuple) or len(item) != len(default) or not all(map(numbers, item)):
                raise _type_error(label, f"a list of {len(default)} numbers", item, source)
            item = tuple(float(v) for v in item)
        elif not isinstance(item, str):
            raise _type_error(label, "a word", item, source)
        overrides[field_name] = item
    try:
        SegmentSettings(**overrides)
    except (TypeError, ValueError) as error:
        raise ValueError(f"[segment] in {source}: {error}") from None
    return overrides


_CHECKS = {
    "method": _choice(METHODS),
    "tracker": _choice(TRACKER_NAMES),
    "element_size_mm": _number(lambda v: v > 0, "a positive size in mm"),
    "element_order": _element_order,
    "use_mask": _flag,
    "lv_center": _lv_center,
    "truth_motion": _flag,
    "reference_kpa": _number(lambda v: v > 0, "a positive modulus in kPa"),
    "poisson": _number(lambda v: 0 <= v < 0.5, "a Poisson ratio in [0, 0.5)"),
    "prior_std": _number(lambda v: v > 0, "> 0"),
    "gamma": _number(lambda v: v > 1, "> 1 (the H-infinity bound gamma* = 1)"),
    "process_std": _number(lambda v: v >= 0, ">= 0"),
    "passes": _passes,
    "bounds": _bounds,
    "prior_length_mm": _number(lambda v: v >= 0, ">= 0 mm (0: independent elements)"),
    "model_error": _number(lambda v: v >= 0, ">= 0 (a fraction of the rms displacement)"),
    "ls_residual": _choice(("equation", "output")),
    "wall_prior": _choice(WALL_PRIORS),
    "wall_load": _choice(("pressure", "prescribed")),
    "until": _choice(STAGE_NAMES),
    "from_stage": _from_stage,
    "force": _flag,
    "slice": _optional(_index("slice")),
    "slice_location_mm": _optional(_number(lambda v: True, "a position in mm")),
    "venc": _optional(_number(lambda v: v > 0, "a positive velocity encoding in mm/s")),
    "series": _optional(_series),
    "frame_interval_s": _optional(_number(lambda v: v > 0, "a positive frame interval in s")),
    "infarct_mask": _optional(_path),
    "ed_frame": _optional(_index("frame")),
    "es_frame": _optional(_index("frame")),
    "segment": _segment_overrides,
}


def _type_error(key, wanted, value, source) -> ValueError:
    return ValueError(f"{key} in {source} must be {wanted}, got {value!r} ({type(value).__name__})")


def _file_name(key: str) -> str:
    return _FILE_NAMES.get(key, key)


def check_setting(key: str, value, source: str = "the settings"):
    """Validate one run setting and return it normalised (ints as floats where floats are due).

    Raises ``ValueError`` naming ``key``, ``source`` (a file name, "the command line") and
    what was expected.
    """
    if key not in _CHECKS:
        raise _unknown_key_error(key, source)
    return _CHECKS[key](key, value, source)


def _unknown_key_error(name: str, source: str) -> ValueError:
    valid = [_file_name(key) for key in RUN_DEFAULTS]
    spelled = name.replace("-", "_")
    close = difflib.get_close_matches(spelled, valid + list(RUN_DEFAULTS), n=1, cutoff=0.6)
    hint = f" (did you mean {_file_name(close[0])!r}?)" if close else ""
    return ValueError(f"unknown setting {name!r} in {source}{hint}; valid settings: {', '.join(valid)}")


def load_config(path) -> dict:
    """Read the run settings of a TOML file.

    Returns only the settings the file gives, keyed as in ``RUN_DEFAULTS`` and validated
    (merge them over the defaults with ``merge_settings``). Keys may sit at the top level and/or
    in a ``[run]`` table; ``-`` and ``_`` in a key are the same; ``from`` is ``from_stage``.

    Raises
    ------
    FileNotFoundError
        ``path`` does not exist.
    ValueError
        The file is not valid TOML, or names an unknown setting (with the closest valid one),
        gives a setting twice, or gives a value of the wrong type or range.
    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"settings file {path} does not exist")
    try:
        document = tomllib.loads(path.read_text(encoding="utf-8"))
    except tomllib.TOMLDecodeError as error:
        raise ValueError(f"settings file {path} is not valid TOML: {error}") from None
    except UnicodeDecodeError as error:
        raise ValueError(f"settings file {path} is not UTF-8 text: {error}") from None

    entries = [(name, value) for name, value in document.items() if name != "run"]
    # [segment] is one setting (a table), not a group of run settings.
    if "run" in document:
        if not isinstance(document["run"], dict):
            raise ValueError(f"'run' in {path} must be a table ([run]), got {document['run']!r}")
        entries += [(f"run.{name}", value) for name, value in document["run"].items()]

    settings, given_as = {}, {}
    for name, value in entries:
        bare = name.removeprefix("run.")
        key = bare.replace("-", "_")
        key = _ALIASES.get(key, key)
        if key not in RUN_DEFAULTS:
            raise _unknown_key_error(name, path)
        if key in settings:
            raise ValueError(f"setting {key!r} is given twice in {path}: as {given_as[key]!r} and as {name!r}")
        settings[key] = check_setting(key, value, str(path))
        given_as[key] = name
    return settings


def merge_settings(defaults: Mapping, config: Mapping | None, cli_overrides: Mapping | None) -> dict:
    """The settings of a run: command line over settings file over defaults.

    Parameters
    ----------
    defaults : mapping
        Usually ``RUN_DEFAULTS``; its keys are the settings.
    config : mapping or None
        Settings from ``load_config`` (only the keys the file gives).
    cli_overrides : mapping or None
        Settings from the command line; a value of None means "not given" and is skipped, so
        flags must default to None (``action="store_true", default=None``) to not override the file.

    Raises ``ValueError`` for a key not in ``defaults`` or an invalid command-line value.
    """
    merged = {key: list(value) if isinstance(value, list) else dict(value) if isinstance(value, dict) else value
              for key, value in defaults.items()}
    for source, layer in (("the settings file", config), ("the command line", cli_overrides)):
        for key, value in (layer or {}).items():
            if key not in merged:
                raise _unknown_key_error(key, source)
            if value is not None:
                merged[key] = check_setting(key, value, source) if key in _CHECKS else value
    return merged


def _toml_value(key: str, value) -> str:
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, int):
        return str(value)
    if isinstance(value, float):
        # repr gives the shortest text that reads back as the same float; TOML spells inf and nan alike.
        return repr(value)
    if isinstance(value, str):
        # A JSON string with its escapes is a valid TOML basic string.
        return json.dumps(value, ensure_ascii=False)
    if isinstance(value, list | tuple) and all(
        isinstance(v, int | float) and not isinstance(v, bool) for v in value
    ):
        return "[" + ", ".join(_toml_value(key, v) for v in value) + "]"
    raise ValueError(f"setting {key!r} cannot be written as TOML: {value!r} ({type(value).__name__})")


def dump_toml(settings: Mapping) -> str:
    """Write flat run settings as a TOML ``[run]`` table that ``load_config`` reads back.

    ``from_stage`` is written as ``from``. A None value (TOML has no null) becomes a comment line
    saying what not giving it means (``# slice = (not given: the middle slice of a stack)``) and reads
    back as absent, so ``merge_settings(RUN_DEFAULTS, load_config(file), {})`` gives ``settings`` again.
    """
    lines = ["# elastomap run settings", "[run]"]
    for key, value in settings.items():
        if key == "segment":
            continue
        name = _file_name(key)
        if value is None:
            lines.append(f"# {name} = (not given: {UNSET_MEANS.get(key, 'the default')})")
        else:
            lines.append(f"{name} = {_toml_value(key, value)}")
    if "segment" in settings:
        lines += ["", "# the segmenter's settings that differ from stages.segment.SegmentSettings", "[segment]"]
        lines += [f"{name} = {_toml_value(name, list(value) if isinstance(value, tuple) else value)}"
                  for name, value in settings["segment"].items()]
    return "\n".join(lines) + "\n"
