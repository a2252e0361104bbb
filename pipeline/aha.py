"""``OUT/aha/``: the maps of a short-axis stack's slices gathered into the AHA's 16 segments (SPEC section 12).

After ``elastomap run STACK --all-slices`` each mapped slice's elements are assigned to a segment
(``stages.aha``: their direction from the cavity's centre, measured from that slice's anterior RV
insertion, and the slice's level from its position along the long axis), and every segment's elements,
over the slices of its level, give the median and the interquartile range of stiffness and
contractility, their uncertainty (the median of the elements' std), the numbers of elements and slices,
and a flag where the segment is poorly identified. Written: ``segments.csv``, ``aha.json`` (also the
insertion angles and level of every slice), ``bullseye.png`` and, for a DICOM stack, the maps as volumes in
the scanner's geometry (``stiffness_map.nii.gz``, ``contractility_map.nii.gz``; ``nifti_maps``).
"""
from __future__ import annotations

import csv
import json
from pathlib import Path

import numpy as np

from elastomap.stages.aha import (
    DEFAULT_ANTERIOR_INSERTION_DEG,
    LEVELS,
    SEGMENT_NAMES,
    Insertions,
    anterior_direction_deg,
    levels_of,
    rv_insertions,
    segment_of,
)
from elastomap.stages.fem.active import ring_center

COLUMNS = ("segment", "name", "level", "stiffness_median", "stiffness_iqr", "stiffness_std", "contractility_median",
           "contractility_iqr", "contractility_std", "n_elements", "n_slices", "poorly_identified", "infarct_fraction")
# A segment is drawn as infarcted on the bull's-eye where most of its elements lie in the infarct mask: there
# its median describes the scar (the late-gadolinium report's 51-100 % transmural classes).
INFARCT_SEGMENT_FRACTION = 0.5
# A segment is poorly identified with fewer elements than a 3 mm mesh puts in a third of a 60-degree arc of a
# thin wall, or where its elements' std exceeds half their median.
MIN_ELEMENTS = 5
POORLY_IDENTIFIED_STD = 0.5
# The septum turns little along a short-axis stack (the LV's long axis is nearly its normal): a slice whose
# anterior insertion lies farther than this from the stack's medoid found another structure.
MAX_INSERTION_SPREAD_DEG = 45.0


def _angle_between(a_deg: float, b_deg: float) -> float:
    return float(abs(np.degrees(np.angle(np.exp(1j * np.radians(a_deg - b_deg))))))


def parse_levels(text: str) -> dict[int, str]:
    """``--levels basal=0-3,mid=4-7,apical=8-11``: the level of each slice index (the KK of ``slice-KK``);
    ValueError saying the expected form."""
    form = "LEVEL=FIRST-LAST[,LEVEL=...] with LEVEL basal, mid or apical and slice indices as in slice-KK, e.g. " \
           "basal=0-3,mid=4-7,apical=8-11"
    levels: dict[int, str] = {}
    for part in filter(None, (p.strip() for p in str(text).split(","))):
        name, _, span = part.partition("=")
        first, _, last = span.partition("-")
        if name.strip() not in LEVELS or not first.strip().isdigit() or (last and not last.strip().isdigit()):
            raise ValueError(f"cannot read {part!r}; give {form}")
        first_k, last_k = int(first), int(last) if last else int(first)
        if last_k < first_k:
            raise ValueError(f"{part!r} runs backwards; give the lower index first")
        for k in range(first_k, last_k + 1):
            if k in levels and levels[k] != name.strip():
                raise ValueError(f"slice {k} is given two levels ({levels[k]} and {name.strip()})")
            levels[k] = name.strip()
    if not levels:
        raise ValueError(f"no level given; give {form}")
    return levels


def slice_folders(out: Path) -> list[Path]:
    """The ``slice-K`` folders of a stack run, in slice order (``slice-2`` before ``slice-10``)."""
    folders = [f for f in Path(out).glob("slice-*") if f.is_dir() and f.name[6:].isdigit()]
    return sorted(folders, key=lambda f: int(f.name[6:]))


def slice_record(folder: Path) -> dict | None:
    """What one slice folder contributes: position, ED cavity area, element angles and values; None when
    the slice has no stiffness map."""
    from elastomap.pipeline.stage_steps import load_mesh

    if not (folder / "identify" / "youngs_modulus.npy").exists():
        return None
    mesh = load_mesh(folder / "mesh" / "mesh.npz")
    study = json.loads((folder / "load" / "study.json").read_text())
    phases = json.loads((folder / "segment" / "phases.json").read_text())
    ed = phases["ed"] if phases["ed"] is not None else 0
    d = mesh.centroids() - ring_center(mesh)
    optional = {name: np.load(folder / "identify" / f"{name}.npy") if (folder / "identify" / f"{name}.npy").exists()
                else None for name in ("std", "active_tension", "active_tension_std")}
    # The mesh's regions are the infarct mask at the element centroids (``wall_mesh.label_regions``).
    infarct = mesh.regions == 1 if (folder / "load" / "infarct_mask.npy").exists() else None
    location = (study.get("slice") or {}).get("location_mm")
    return {"folder": folder, "position_mm": float(location) if location is not None else 0.0,
            "anterior_deg": anterior_direction_deg((study.get("slice") or {}).get("orientation")),
            "cavity_mm2": float(phases["cavity_area_mm2"][ed]), "spacing": study["spacing_mm"],
            "angles": np.mod(np.degrees(np.arctan2(d[:, 1], d[:, 0])), 360.0),
            "E": np.load(folder / "identify" / "youngs_modulus.npy"), "E_std": optional["std"],
            "tension": optional["active_tension"], "tension_std": optional["active_tension_std"], "infarct": infarct}


def insertion_of(record: dict, given_deg: float | None) -> Insertions | None:
    """The slice's RV insertions: given (the septum in the radiological display's sense), found in the
    image, or None."""
    if given_deg is not None:
        return Insertions(float(given_deg), None, "given")
    folder = record["folder"]
    magnitude = np.load(folder / "load" / "magnitude.npy", mmap_mode="r")[0]
    wall = np.load(folder / "segment" / "myocardium.npy", mmap_mode="r")[0].astype(bool)
    return rv_insertions(np.asarray(magnitude), wall, record["spacing"], anterior_deg=record["anterior_deg"])


def _summary(values: list, stds: list) -> tuple:
    if not values:
        return None, None, None
    v = np.concatenate(values)
    s = np.concatenate(stds) if stds and all(x is not None for x in stds) else None
    return (float(np.median(v)), float(np.subtract(*np.percentile(v, [75, 25]))),
            None if s is None else float(np.median(s)))


def write_aha(out: Path, *, rv_insertion_deg: float | None = None, levels: dict[int, str] | None = None,
              log=None) -> dict | None:
    """``out/aha/`` from the ``out/slice-KK/`` folders of a stack run; None (and nothing written) when no
    slice has a map. Slices whose insertion is not found, or lies more than ``MAX_INSERTION_SPREAD_DEG`` from
    the stack's medoid, take the circular mean of the others' (or, where no slice shows the RV, the
    radiological display's, ``DEFAULT_ANTERIOR_INSERTION_DEG``, with a warning).
    ``levels`` (``parse_levels``) gives the slices' levels instead of their positions; a mapped slice it
    leaves out is left out of the segments."""
    say = log or (lambda line: None)
    records = [r for r in (slice_record(folder) for folder in slice_folders(out)) if r is not None]
    if levels is not None:
        left_out = [r["folder"].name for r in records if int(r["folder"].name[6:]) not in levels]
        if left_out:
            say(f"aha: {', '.join(left_out)} not in --levels: left out of the segments")
        records = [r for r in records if int(r["folder"].name[6:]) in levels]
    if not records:
        return None
    slice_levels = (levels_of([r["position_mm"] for r in records], [r["cavity_mm2"] for r in records])
                    if levels is None else [levels[int(r["folder"].name[6:])] for r in records])
    insertions = [insertion_of(r, rv_insertion_deg) for r in records]
    found = [i for i in insertions if i is not None]
    if found:  # a slice without its own, or with an outlying one, takes the others' circular mean and majority sense
        sense = 1 if sum(i.septum_sense for i in found) > 0 else -1
        angles = [i.anterior_deg for i in found if i.septum_sense == sense]
        # The medoid (least summed distance to the others) is the centre an outlier cannot drag.
        medoid = min(angles, key=lambda a: sum(_angle_between(a, b) for b in angles))
        insertions = [None if i is not None and (i.septum_sense != sense or _angle_between(i.anterior_deg, medoid)
                                                 > MAX_INSERTION_SPREAD_DEG) else i for i in insertions]
        inliers = [i.anterior_deg for i in insertions if i is not None]
        mean = float(np.degrees(np.angle(np.mean(np.exp(1j * np.radians(inliers)))))) % 360
        fallback = Insertions(mean, None, "the other slices' mean", sense)
    else:
        fallback = Insertions(DEFAULT_ANTERIOR_INSERTION_DEG, None, "default")
        say(f"warning: aha: the right ventricle was not found on any slice: segment 1 placed at the radiological "
            f"display's {DEFAULT_ANTERIOR_INSERTION_DEG:g} degrees; give --rv-insertion-deg if it is elsewhere")
    pooled = {number: {"E": [], "E_std": [], "a": [], "a_std": [], "infarct": [], "slices": set()}
              for number in SEGMENT_NAMES}
    per_slice = []
    for record, level, insertion in zip(records, slice_levels, insertions):
        insertion = insertion or fallback
        numbers = segment_of(record["angles"], level, insertion.anterior_deg, insertion.septum_sense)
        per_slice.append({"slice": record["folder"].name, "position_mm": record["position_mm"], "level": level,
                          "anterior_insertion_deg": round(insertion.anterior_deg, 1),
                          "inferior_insertion_deg": None if insertion.inferior_deg is None else round(insertion.inferior_deg, 1),
                          "rv_anterior_end_deg": (None if insertion.anterior_end_deg is None
                                                  else round(insertion.anterior_end_deg, 1)),
                          "septum_sense": insertion.septum_sense, "insertion_source": insertion.source})
        for number in np.unique(numbers):
            where = numbers == number
            entry = pooled[int(number)]
            entry["slices"].add(record["folder"].name)
            entry["E"].append(record["E"][where])
            entry["E_std"].append(None if record["E_std"] is None else record["E_std"][where])
            if record["infarct"] is not None:
                entry["infarct"].append(record["infarct"][where])
            if record["tension"] is not None:
                entry["a"].append(record["tension"][where])
                entry["a_std"].append(None if record["tension_std"] is None else record["tension_std"][where])
    rows = []
    for number, entry in pooled.items():
        e_med, e_iqr, e_std = _summary(entry["E"], entry["E_std"])
        a_med, a_iqr, a_std = _summary(entry["a"], entry["a_std"])
        n = int(sum(len(v) for v in entry["E"]))
        poorly = n < MIN_ELEMENTS or (e_std is not None and e_med and e_std > POORLY_IDENTIFIED_STD * abs(e_med))
        rows.append({"segment": number, "name": SEGMENT_NAMES[number], "level": SEGMENT_NAMES[number].split()[0],
                     "stiffness_median": e_med, "stiffness_iqr": e_iqr, "stiffness_std": e_std,
                     "contractility_median": a_med, "contractility_iqr": a_iqr, "contractility_std": a_std,
                     "n_elements": n, "n_slices": len(entry["slices"]), "poorly_identified": bool(poorly),
                     "infarct_fraction": float(np.concatenate(entry["infarct"]).mean()) if entry["infarct"] else None})
    folder = Path(out) / "aha"
    folder.mkdir(parents=True, exist_ok=True)
    with open(folder / "segments.csv", "w", newline="", encoding="utf-8") as handle:
        writer = csv.DictWriter(handle, fieldnames=COLUMNS)
        writer.writeheader()
        writer.writerows({key: "" if value is None else value for key, value in row.items()} for row in rows)
    record = {"segments": rows, "slices": per_slice,
              "stiffness_scale": json.loads((records[0]["folder"] / "identify" / "identify.json").read_text())["scale"]}
    from elastomap.pipeline.figures import write_bullseye
    from elastomap.pipeline.nifti_maps import write_stack_niftis

    write_bullseye(folder / "bullseye.png", rows, stiffness_scale=record["stiffness_scale"],
                   infarct_fraction=INFARCT_SEGMENT_FRACTION)
    record["nifti"] = write_stack_niftis(folder, slice_folders(out))
    (folder / "aha.json").write_text(json.dumps(record, indent=2, default=float) + "\n")
    filled = sum(row["n_elements"] > 0 for row in rows)
    say(f"aha: {filled} of 16 segments filled from {len(records)} slice(s): {folder / 'segments.csv'}, aha.json, "
        "bullseye.png" + "".join(f", {name}" for name in record["nifti"]))
    return record
