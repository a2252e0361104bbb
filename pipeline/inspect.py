"""What an output folder holds: one row per stage, read from each ``OUT/<stage>/stage.json``.

A stage is ``ok`` when its folder holds a readable ``stage.json``, ``interrupted`` when a
``OUT/.<stage>.partial`` folder is left over from a run that was stopped while writing it (an
older complete folder, if any, is still shown), ``unreadable`` when the folder's ``stage.json``
is missing or not JSON, and ``missing`` otherwise.
"""
from __future__ import annotations

import json
import math
import textwrap
from pathlib import Path

from elastomap.pipeline.config import RUN_DEFAULTS, STAGE_NAMES
from elastomap.pipeline.figures import stiffness_label

SETTINGS_WIDTH = 60  # the settings column wraps onto continuation lines beyond this


def _read_record(folder: Path) -> dict | None:
    try:
        record = json.loads((folder / "stage.json").read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return None
    return record if isinstance(record, dict) else None


def _mapping(value) -> dict:
    return value if isinstance(value, dict) else {}


def inspect_records(out) -> list[dict]:
    """One record per stage, in pipeline order.

    Each record is ``{"stage", "state", "seconds", "settings", "summary", "version",
    "fingerprint"}``; the last five are None (``settings`` and ``summary`` empty dicts) where
    the stage has no readable ``stage.json``.

    Raises ``FileNotFoundError`` when ``out`` does not exist or holds no stage folder.
    """
    out = Path(out)
    if not out.is_dir():
        raise FileNotFoundError(f"no elastomap run in {out}: the folder does not exist; "
                                f"run `elastomap run STUDY --out {out}` first")
    records = []
    for stage in STAGE_NAMES:
        folder, partial = out / stage, out / f".{stage}.partial"
        record = _read_record(folder) if folder.is_dir() else None
        if partial.is_dir():
            state = "interrupted"
        elif record is not None:
            state = "ok"
        elif folder.is_dir():
            state = "unreadable"
        else:
            state = "missing"
        record = record or {}
        seconds = record.get("seconds")
        if isinstance(seconds, bool) or not isinstance(seconds, int | float):
            seconds = None
        records.append({
            "stage": stage,
            "state": state,
            "seconds": seconds,
            "settings": _mapping(record.get("settings")),
            "summary": _mapping(record.get("summary")),
            "version": record.get("version"),
            "fingerprint": record.get("fingerprint"),
        })
    if all(record["state"] == "missing" for record in records):
        raise FileNotFoundError(f"no elastomap run in {out}: run `elastomap run STUDY --out {out}` first")
    return records


def format_value(value) -> str:
    """A compact text of a setting or figure: floats to 4 significant digits, lists without spaces."""
    if isinstance(value, bool):
        return "true" if value else "false"
    if value is None:
        return "none"
    if isinstance(value, float):
        return f"{value:.4g}" if math.isfinite(value) else str(value)
    if isinstance(value, list | tuple):
        return "[" + ",".join(format_value(v) for v in value) + "]"
    if isinstance(value, dict):
        return "{" + ",".join(f"{k}={format_value(v)}" for k, v in value.items()) + "}"
    return str(value)


def format_pairs(pairs: dict) -> str:
    """``key=value key=value ...``, every pair whole."""
    return " ".join(f"{key}={format_value(value)}" for key, value in pairs.items())


def format_summary(record: dict) -> str:
    """A stage's key figures; a relative modulus (``scale=relative``) is said to be so, its ``_kpa`` keys unitless.

    A relative map is only known up to a factor (scaled to a median of ``reference_kpa``): its numbers are not kPa.
    """
    summary = record["summary"]
    if summary.get("scale") != "relative":
        return format_pairs(summary)
    reference = record["settings"].get("reference_kpa", RUN_DEFAULTS["reference_kpa"])
    pairs = {key.removesuffix("_kpa"): value for key, value in summary.items()}
    return f"{format_pairs(pairs)} [{stiffness_label('relative', reference)}]"


def inspect_run(out) -> str:
    """A plain-text table of the stages of the run in ``out``, in pipeline order.

    Columns: stage, state (ok / interrupted / unreadable / missing), seconds, settings
    (``key=value``, all of them, wrapped onto continuation lines at about 60 characters) and the key
    figures of the stage's ``summary``.
    A header line gives the folder, the elastomap version that wrote it and whether
    ``OUT/run.toml`` is there.

    Raises ``FileNotFoundError`` when ``out`` does not exist or holds no stage folder.
    """
    out = Path(out)
    records = inspect_records(out)
    versions = sorted({r["version"] for r in records if r["version"] is not None})
    header = f"elastomap run in {out}"
    if versions:
        header += f" (elastomap {', '.join(versions)}{'; mixed versions' if len(versions) > 1 else ''})"
    if (out / "run.toml").is_file():
        header += f"; settings in {out / 'run.toml'}"

    rows = [("stage", "state", "seconds", "settings", "key figures")]
    for r in records:
        seconds = "-" if r["seconds"] is None else f"{r['seconds']:.2f}"
        settings = textwrap.wrap(format_pairs(r["settings"]), SETTINGS_WIDTH, break_long_words=False,
                                 break_on_hyphens=False) or ["-"]
        rows.append((r["stage"], r["state"], seconds, settings[0], format_summary(r) or "-"))
        rows += [("", "", "", more, "") for more in settings[1:]]
    widths = [max(len(row[i]) for row in rows) for i in range(len(rows[0]) - 1)]

    def line(row):
        cells = [cell.rjust(w) if i == 2 else cell.ljust(w) for i, (cell, w) in enumerate(zip(row, widths))]
        return "  ".join(cells + [row[-1]]).rstrip()

    total = sum(r["seconds"] for r in records if r["seconds"] is not None)
    done = sum(r["state"] == "ok" for r in records)
    footer = f"{done} of {len(records)} stages ok, {total:.2f} s in all"
    return "\n".join([header, "", line(rows[0]), line(["-" * w for w in widths] + ["-" * 11]),
                      *(line(row) for row in rows[1:]), "", footer]) + "\n"
