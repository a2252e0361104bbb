"""The American Heart Association's 16 segments of the left ventricle, from a short-axis slice's geometry.

Angles follow ``stages.phantom.anatomy``: degrees in the image plane from the image's +x axis (rightward)
towards +y (downward), so that in the radiological display 0 is lateral, 90 inferior, 180 septal and 270
anterior. The AHA model (Cerqueira et al., Circulation 2002) divides the basal and mid levels into six
60-degree segments starting at the anterior right-ventricular insertion (where the RV wall meets the
septum at its anterior edge) and running anterior -> anteroseptal -> inferoseptal -> inferior ->
inferolateral -> anterolateral (the septum, segments 2-3 and 8-9, lies between the two insertions), and
the apical level into four 90-degree segments (13 anterior, 14 septal, 15 inferior, 16 lateral) with the
septal one centred on the septum.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

LEVELS = ("basal", "mid", "apical")
SEGMENT_NAMES = {1: "basal anterior", 2: "basal anteroseptal", 3: "basal inferoseptal", 4: "basal inferior",
                 5: "basal inferolateral", 6: "basal anterolateral", 7: "mid anterior", 8: "mid anteroseptal",
                 9: "mid inferoseptal", 10: "mid inferior", 11: "mid inferolateral", 12: "mid anterolateral",
                 13: "apical anterior", 14: "apical septal", 15: "apical inferior", 16: "apical lateral"}
# Without an RV found: the septum at 180 degrees (the radiological display), its anterior edge 60 degrees up.
DEFAULT_ANTERIOR_INSERTION_DEG = 240.0
# The RV blood pool against the septum: blood-bright (not myocardium or lung), starting within a
# partial-volume pixel or two of the LV's epicardium, and deep: the RV cavity is a crescent 10-20 mm deep
# at mid-ventricle, epicardial fat a band of 1-4 mm.
RV_BRIGHT_FRACTION = 0.5  # of the LV blood pool's median intensity
RV_GAP_MM = 3.0
RV_MIN_DEPTH_MM = 6.0
RV_MIN_ARC_DEG = 40.0     # a smaller bright arc is a vessel, not the RV
# The AHA model's septum, segments 2-3 (8-9), spans 120 degrees from the anterior to the inferior insertion.
SEPTUM_ARC_DEG = 120.0


@dataclass(frozen=True)
class Insertions:
    """The RV insertion angles (deg, the module's convention), the sense in which the septum runs from the
    anterior insertion (-1: towards decreasing angles, as in the radiological display; +1: a mirrored
    image) and how they were found ("image", "given", "default"). ``anterior_deg`` is segment 1's start;
    from the image it is the inferior insertion moved ``SEPTUM_ARC_DEG`` back along the septum, and
    ``anterior_end_deg`` the RV arc's own anterior end."""

    anterior_deg: float
    inferior_deg: float | None
    source: str
    septum_sense: int = -1
    anterior_end_deg: float | None = None


def segment_of(angle_deg: np.ndarray, level: str, anterior_insertion_deg: float, septum_sense: int = -1) -> np.ndarray:
    """AHA segment numbers (1-16) of directions ``angle_deg`` (...,) on a slice of ``level``, the septum
    running from the anterior insertion in ``septum_sense`` (``Insertions``)."""
    if level not in LEVELS:
        raise ValueError(f"level must be one of {', '.join(LEVELS)}, got {level!r}")
    # Degrees travelled from the anterior insertion towards the septum.
    towards_septum = np.mod(septum_sense * (np.asarray(angle_deg, dtype=np.float64) - anterior_insertion_deg), 360.0)
    if level == "apical":
        # 14 septal is centred on the septum's centre, 60 degrees from the anterior insertion.
        order = np.array([14, 15, 16, 13])  # from 15 degrees past the insertion: septal, inferior, lateral, anterior
        return order[(np.floor(np.mod(towards_septum - 15.0, 360.0) / 90.0).astype(int)) % 4]
    first = 1 if level == "basal" else 7
    # 0-60 anteroseptal, 60-120 inferoseptal, ..., 300-360 anterior.
    offset = np.array([1, 2, 3, 4, 5, 0])[(np.floor(towards_septum / 60.0).astype(int)) % 6]
    return first + offset


def levels_of(positions_mm: np.ndarray, cavity_areas_mm2: np.ndarray) -> list[str]:
    """Basal, mid or apical for slices at ``positions_mm`` (K,) along the long axis: thirds of the span
    between the end slices, the base the end with the larger cavity (the LV narrows to the apex)."""
    positions = np.asarray(positions_mm, dtype=np.float64)
    areas = np.asarray(cavity_areas_mm2, dtype=np.float64)
    if len(positions) == 0:
        return []
    if len(positions) == 1 or np.ptp(positions) == 0:
        return ["mid"] * len(positions)
    order = np.argsort(positions)
    low, high = order[: max(1, len(order) // 3)], order[-max(1, len(order) // 3):]
    base_high = np.median(areas[high]) >= np.median(areas[low])
    fraction = (positions - positions.min()) / np.ptp(positions)  # 0 .. 1 along the normal
    from_base = 1 - fraction if base_high else fraction
    return [LEVELS[min(2, int(f * 3))] for f in from_base]


def anterior_direction_deg(orientation) -> float:
    """The patient's anterior direction in the image plane (deg, the module's convention) from DICOM's
    ImageOrientationPatient (6,) (LPS cosines of increasing column, then row); 270 (up, the radiological
    display) without one."""
    if orientation is None:
        return 270.0
    o = np.asarray(orientation, dtype=np.float64)
    # Anterior is -y in LPS: its components along the image's column (x) and row (y) directions.
    return float(np.degrees(np.arctan2(-o[4], -o[1])) % 360.0)


def rv_insertions(magnitude: np.ndarray, wall: np.ndarray, spacing_mm, *, rays: int = 360,
                  anterior_deg: float = 270.0) -> Insertions | None:
    """The RV insertion angles from the reference frame (H, W) and its wall mask (H, W).

    Along each ray from the LV cavity's centre, the RV cavity is a run of blood-bright samples
    (``RV_BRIGHT_FRACTION`` of the LV pool's median) that starts within ``RV_GAP_MM`` of the epicardium
    (the RV blood lies against the septum) and is at least ``RV_MIN_DEPTH_MM`` deep (epicardial fat,
    as bright in SSFP, is a band of a few mm). The largest arc of such rays, at least ``RV_MIN_ARC_DEG``,
    is the RV; its ends are the insertion points, the anterior one the end nearer to the patient's
    anterior, ``anterior_deg`` (``anterior_direction_deg``). None where no such arc is.

    Segment 1 starts ``SEPTUM_ARC_DEG`` before the inferior end, as the AHA model places the insertions,
    rather than at the arc's anterior end: at the inferior junction the RV's diaphragmatic wall meets the
    septum at an acute angle and its blood is deep up to the junction, so the end is sharp; the anterior
    end is the RV's tapering horn under the fat of the anterior interventricular groove, which thins
    below ``RV_MIN_DEPTH_MM`` at a place that varies from slice to slice (on the three shared patients'
    mid slices the anterior ends spread 22-69 degrees, the inferior ends 0-10: docs/aha.md).
    """
    from scipy import ndimage

    magnitude = np.asarray(magnitude, dtype=np.float64)
    wall = np.asarray(wall, dtype=bool)
    filled = ndimage.binary_fill_holes(wall)
    cavity = filled & ~wall
    if not cavity.any():
        return None
    sy, sx = float(spacing_mm[0]), float(spacing_mm[1])
    rows, cols = np.nonzero(cavity)
    center = np.array([cols.mean(), rows.mean()])
    blood = float(np.median(magnitude[cavity]))
    step = 0.5 * min(sx, sy)
    angles = np.deg2rad(np.arange(rays) * 360.0 / rays)
    steps_mm = np.arange(0.0, 100.0, step)
    xs = center[0] + np.cos(angles)[:, None] * steps_mm[None] / sx
    ys = center[1] + np.sin(angles)[:, None] * steps_mm[None] / sy
    inside = ndimage.map_coordinates(filled.astype(float), [ys, xs], order=0, mode="constant") > 0.5
    bright = ndimage.map_coordinates(magnitude, [ys, xs], order=1, mode="constant") >= RV_BRIGHT_FRACTION * blood
    rv = np.zeros(rays, dtype=bool)
    for k in range(rays):
        if not inside[k].any():
            continue
        epi = len(steps_mm) - 1 - int(np.argmax(inside[k, ::-1]))  # the last sample inside the LV
        after = bright[k, epi + 1:]
        gap = int(RV_GAP_MM / step)
        if not after[:gap + 1].any():
            continue
        first = int(np.argmax(after[:gap + 1]))
        dark = np.flatnonzero(~after[first:])
        depth = (dark[0] if len(dark) else len(after) - first) * step
        rv[k] = depth >= RV_MIN_DEPTH_MM
    arc = _largest_circular_run(rv)
    if arc is None or arc[1] * 360.0 / rays < RV_MIN_ARC_DEG or arc[1] == rays:
        return None
    start, length = arc
    ends_deg = [start * 360.0 / rays, ((start + length - 1) % rays) * 360.0 / rays]
    distance_to_anterior = [abs(np.angle(np.exp(1j * np.deg2rad(e - anterior_deg)))) for e in ends_deg]
    k = int(np.argmin(distance_to_anterior))
    # The arc runs from its first end by increasing angle: from the anterior end, the septum lies that way.
    sense = +1 if k == 0 else -1
    anterior = float(np.mod(ends_deg[1 - k] - sense * SEPTUM_ARC_DEG, 360.0))
    return Insertions(anterior, ends_deg[1 - k], "image", sense, ends_deg[k])


def _largest_circular_run(flags: np.ndarray) -> tuple[int, int] | None:
    """(start index, length) of the longest circular run of True in ``flags`` (n,); None if none is True."""
    if not flags.any():
        return None
    if flags.all():
        return 0, len(flags)
    shift = int(np.argmin(flags))  # a False: unroll the circle there
    rolled = np.roll(flags, -shift)
    best = (0, 0)
    run_start, run = 0, 0
    for k, value in enumerate(rolled):
        if value:
            run_start, run = (k, 1) if run == 0 else (run_start, run + 1)
            if run > best[1]:
                best = (run_start, run)
        else:
            run = 0
    return (best[0] + shift) % len(flags), best[1]
