"""The cardiac phases of a sequence: end-diastole, end-systole, and the windows that feed each map.

A scanner's cine is ECG-triggered at the R wave, so it starts at end-diastole (ED, the largest
cavity); the cavity shrinks through systole to end-systole (ES, the smallest), stays nearly constant
through isovolumic relaxation and refills until the next ED. Passive stiffness is identified on the
filling window (after relaxation, when the muscle no longer pulls) and contractility on the systolic
window (ED to ES). A sequence that starts at its smallest cavity holds no systole: it is filling only
(today's phantoms), and the whole sequence feeds the stiffness map as before.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from elastomap.stages.phantom.anatomy import CYCLE_DURATION_S

# Isovolumic relaxation time of the adult left ventricle: 70-90 ms in health (the pressure's fall, ES to
# mitral opening). The muscle's tension goes on decaying into rapid filling: the isovolumic pressure
# falls with a time constant tau of 35-50 ms, and 3.5 tau after its onset (about 160 ms after ES) the
# tension is gone. The filling window, which only a passive wall may feed, starts that long after ES.
ISOVOLUMIC_RELAXATION_S = 0.08
RELAXATION_S = 0.16
# The smallest cavity change read as a contraction: even a severely impaired ventricle (ejection
# fraction 20 %) shrinks its mid-cavity area by about 15 %; segmentation jitter and breathing stay
# below a few per cent.
MIN_AREA_CHANGE = 0.05
PHASES = ("filling", "cycle")
END_SYSTOLE_S = 0.30  # ejection ends about 300 ms after the R wave at 70 beats per minute
# Wiggers-like cavity pressure of a beat of CYCLE_DURATION_S (time s, pressure kPa): ED, end of isovolumic
# contraction (the aortic diastolic pressure, 80 mmHg), peak ejection (120 mmHg), ES, end of isovolumic
# relaxation (4 mmHg), mid-diastole and the next ED (10 mmHg).
WIGGERS_KNOTS = ((0.0, 1.3), (0.05, 10.7), (0.17, 16.0), (END_SYSTOLE_S, 13.0),
                 (END_SYSTOLE_S + ISOVOLUMIC_RELAXATION_S, 0.5), (0.6, 0.9), (CYCLE_DURATION_S, 1.3))


@dataclass(frozen=True)
class CyclePhases:
    """Where the sequence's phases are.

    Attributes
    ----------
    cavity_area_mm2 : ndarray, shape (T,)
    ed, es : int or None
        End-diastole and end-systole frames (None where the sequence holds no systole: ``es`` None and
        ``ed`` the last frame of a filling-only sequence).
    systole : (int, int) or None
        First and last frame of the systolic window (ED .. ES), inclusive.
    filling : (int, int) or None
        First and last frame of the filling window, inclusive; its first frame is the passive reference.
    source : str
        ``"cavity area"``, ``"meta.json"`` (ED and ES given) or ``"filling only"``.
    warnings : tuple of str
    """

    cavity_area_mm2: np.ndarray
    ed: int | None
    es: int | None
    systole: tuple | None
    filling: tuple | None
    source: str
    warnings: tuple = ()

    @property
    def has_systole(self) -> bool:
        return self.systole is not None

    def to_dict(self) -> dict:
        return {"cavity_area_mm2": [round(float(a), 2) for a in self.cavity_area_mm2], "ed": self.ed, "es": self.es,
                "systole": None if self.systole is None else list(self.systole),
                "filling": None if self.filling is None else list(self.filling), "source": self.source,
                "warnings": list(self.warnings)}

    @classmethod
    def from_dict(cls, record: dict) -> "CyclePhases":
        """The phases of ``to_dict``'s record (``segment/phases.json``)."""
        window = lambda w: None if w is None else tuple(w)  # noqa: E731
        return cls(np.asarray(record["cavity_area_mm2"], dtype=np.float64), record["ed"], record["es"],
                   window(record["systole"]), window(record["filling"]), record["source"],
                   tuple(record.get("warnings", ())))

    def describe(self) -> str:
        """One line for the log: which frames feed which map."""
        filling = "none" if self.filling is None else f"frames {self.filling[0]}-{self.filling[1]}"
        if self.systole is None:
            return f"phases ({self.source}): no systole; stiffness from {filling}"
        return (f"phases ({self.source}): ED {self.ed}, ES {self.es}; contractility from frames "
                f"{self.systole[0]}-{self.systole[1]} (systole), stiffness from {filling} (filling)")


def cavity_areas(myocardium: np.ndarray, spacing_mm) -> np.ndarray:
    """Cavity area (T,) mm^2 of each frame: the holes the wall mask (T, H, W) encloses."""
    from scipy import ndimage  # here, not at the top: a cached rerun reads phases.json without it

    myocardium = np.asarray(myocardium, dtype=bool)
    pixel = float(np.prod(spacing_mm))
    return np.array([np.count_nonzero(ndimage.binary_fill_holes(m) & ~m) * pixel for m in myocardium])


def detect_phases(cavity_area_mm2: np.ndarray, times_s: np.ndarray, *, ed_frame: int | None = None,
                  es_frame: int | None = None, phase: str | None = None, given_by: str = "meta.json") -> CyclePhases:
    """ED, ES and the two windows from the cavity area (T,) mm^2 at ``times_s`` (T,) s.

    ``ed_frame`` / ``es_frame`` override the detection; ``given_by`` says where they come from (meta.json, or the
    run's settings: ``--ed-frame``, a stack's volume curve), in the messages and as ``source`` when both are given; ``phase``
    "filling" declares a filling-only sequence (the whole sequence, frame 0 the reference), "cycle" one that holds
    a systole. Raises ValueError for frames out of range or a declared cycle without a systole to find.
    """
    area = np.asarray(cavity_area_mm2, dtype=np.float64)
    times = np.asarray(times_s, dtype=np.float64)
    T = len(area)
    if area.ndim != 1 or times.shape != area.shape or T < 2:
        raise ValueError(f"need one cavity area and one time per frame (>= 2 frames), got {area.shape} and {times.shape}")
    if phase is not None and phase not in PHASES:
        raise ValueError(f'meta.json "phase" must be one of {", ".join(PHASES)}, got {phase!r}')
    for name, frame in (("ed_frame", ed_frame), ("es_frame", es_frame)):
        if frame is not None and not 0 <= frame < T:
            raise ValueError(f"{given_by} {name} is {frame}, outside the sequence's frames 0..{T - 1}")
    if phase == "filling":
        return CyclePhases(area, T - 1, None, None, (0, T - 1), "meta.json")
    given = ed_frame is not None and es_frame is not None
    # A 3-frame running median keeps one frame's segmentation slip from being read as ED or ES; a
    # [1, 2, 1] / 4 average after it breaks the ties the median leaves on a flat minimum.
    steady = area.copy()
    if T >= 3:
        steady[1:-1] = np.median(np.stack([area[:-2], area[1:-1], area[2:]]), axis=0)
        steady[1:-1] = 0.25 * steady[:-2] + 0.5 * steady[1:-1] + 0.25 * steady[2:]
    es = int(es_frame) if es_frame is not None else int(np.argmin(steady))
    if ed_frame is not None:
        ed = int(ed_frame)
    else:
        # ED-triggered cine holds the largest cavity over its first frames (isovolumic contraction keeps the
        # volume; a non-contracting wall may bulge a few per cent): the earliest frame within
        # MIN_AREA_CHANGE of the largest before ES.
        before = steady[: es + 1]
        ed = int(np.flatnonzero(before >= (1 - MIN_AREA_CHANGE) * before.max())[0])
    warnings = []
    change = (steady[ed] - steady[es]) / steady[ed] if steady[ed] > 0 else 0.0
    if es - ed < 1 or (not given and change < MIN_AREA_CHANGE):
        if phase == "cycle" or given:
            raise ValueError(f"no systole found: the cavity area falls by {100 * max(change, 0):.1f} % from ED (frame {ed}) "
                             f"to ES (frame {es}); a contraction shrinks it by at least {100 * MIN_AREA_CHANGE:.0f} %. "
                             f"Check the segmentation (segment/segment.png) or the ed_frame / es_frame of {given_by}")
        return CyclePhases(area, int(np.argmax(area)), None, None, (0, T - 1), "filling only")
    if given and change < MIN_AREA_CHANGE:
        warnings.append(f"the cavity area changes by only {100 * change:.1f} % between the given ED and ES frames")
    after = np.flatnonzero(times >= times[es] + RELAXATION_S - 1e-9)
    filling = None
    if len(after) >= 2:
        filling = (int(after[0]), T - 1)
    else:
        warnings.append(f"fewer than 2 frames after relaxation ({1000 * RELAXATION_S:.0f} ms after ES, frame {es}): "
                        "no filling window, so no passive stiffness of its own")
    return CyclePhases(area, ed, es, (ed, es), filling, given_by if given else "cavity area", tuple(warnings))


def stack_phases(cavity_areas_mm2, times_s: np.ndarray, *, ed_frame: int | None = None,
                 es_frame: int | None = None) -> CyclePhases:
    """ED and ES of a short-axis stack from its volume curve: the slices' cavity areas (each (T,) mm^2) summed.

    ED and ES are events of the whole ventricle (the mitral valve closes, the aortic valve closes), the same for
    every slice of one ECG-triggered acquisition; a small apical cavity's own area curve is a few pixels' worth and
    its slip can move its minimum by frames, while the summed area is the volume curve (over the slice spacing)
    that the large slices dominate. Slices whose frame count differs from ``times_s``'s are left out. Returns
    ``detect_phases`` of the sum, with the ``ed_frame`` / ``es_frame`` the user gave (``source`` "cavity area";
    "filling only" when the stack holds no systole).
    """
    times = np.asarray(times_s, dtype=np.float64)
    curves = [np.asarray(a, dtype=np.float64) for a in cavity_areas_mm2]
    curves = [a for a in curves if a.shape == times.shape]
    if not curves:
        raise ValueError(f"no slice's cavity area has the stack's {len(times)} frames")
    return detect_phases(np.sum(curves, axis=0), times, ed_frame=ed_frame, es_frame=es_frame, given_by="the run's settings")



def wiggers_pressure(times_s: np.ndarray, duration_s: float = CYCLE_DURATION_S) -> tuple[np.ndarray, np.ndarray]:
    """(p (T,) kPa, dp/dt (T,) kPa/s) of the Wiggers-like beat (``WIGGERS_KNOTS``), its times scaled to a beat
    of ``duration_s`` that starts at ED. Monotone cubic (PCHIP) through the knots: no overshoot."""
    from scipy.interpolate import PchipInterpolator

    knots = np.array(WIGGERS_KNOTS)
    curve = PchipInterpolator(knots[:, 0] * duration_s / CYCLE_DURATION_S, knots[:, 1])
    t = np.asarray(times_s, dtype=np.float64)
    return curve(t), curve.derivative()(t)


def nominal_pressure(times_s: np.ndarray, phases: CyclePhases) -> np.ndarray:
    """A nominal cavity pressure (T,) kPa for a study that has none: the Wiggers-like beat with its ED and
    ES on the detected ones (times between them and after ES stretched linearly), or, filling only, its
    diastolic part (end of isovolumic relaxation to ED) over the sequence. Only its shape is
    meaningful: maps identified with it are relative."""
    t = np.asarray(times_s, dtype=np.float64)
    step = float(np.median(np.diff(t))) if len(t) > 1 else 1.0
    end = t[-1] + step  # the next beat's ED
    filling_start = END_SYSTOLE_S + ISOVOLUMIC_RELAXATION_S
    if not phases.has_systole:
        beat = filling_start + (CYCLE_DURATION_S - filling_start) * (t - t[0]) / (t[-1] - t[0])
    else:
        ed, es = t[phases.ed], t[phases.es]
        beat = np.interp(t, [ed, es, end], [0.0, END_SYSTOLE_S, CYCLE_DURATION_S])
    return wiggers_pressure(beat)[0]
