"""Every tracker side by side against fresh phantoms' truth: endpoint error, sector strain, time.

    python scripts/eval_tracking.py [--seeds 50 51 52] [--kinds filling tagged cycle] [--trackers NAME ...]
                                    [--out results/eval_tracking]
    python scripts/eval_tracking.py STUDY [STUDY ...]      (existing phantom folders instead)

Fresh phantoms (seeds the tests do not use) are rendered under ``--out``: ``filling`` (untagged passive
filling), ``tagged`` (the same with tags) and ``cycle`` (an ED-triggered beat, 25 frames). Each tracker
runs on the segmented wall (the product's path; ``velocity`` only where the study has phase-contrast
maps, ``register`` only with the [torch] extra). Printed per study and tracker: mean and 95th percentile
of the endpoint error (mm) over the frame-0 wall and all frames (the cycle's peak systole too), the
largest error of the end frame's (cycle: peak systole's) circumferential and radial strain averaged over
six 60-degree sectors, and the tracker's time; then the medians per kind. Targets (issue 20, medians):
untagged filling, magnitude only, mean <= 0.10 mm, p95 <= 0.30 mm, sector strain <= 0.01; tagged mean
<= 0.05 mm; cycle peak-systole error <= 0.5 mm and <= 0.5 x the flow tracker's. On a beat the magnitude
trackers' filling window is also scored tracked again from its own first frame (``stages.track_windows``;
the product's path for the trackers of ``stages.trackers.FILLING_RETRACKED``) beside the difference of the
end-diastole-referenced motion.
"""
from __future__ import annotations

import argparse
import json
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
from scipy import ndimage

KINDS = {"filling": [], "tagged": ["--tags"], "cycle": ["--cycle"]}
SECTORS = 6


def render(out: Path, kind: str, seed: int) -> Path:
    study = out / f"{kind}_{seed}"
    if not (study / "truth" / "displacement.npy").exists():
        subprocess.run([sys.executable, "-m", "elastomap.pipeline", "phantom", str(study), "--seed", str(seed), "--force",
                        *KINDS[kind]], check=True, stdout=subprocess.DEVNULL)
    return study


def sector_strains(displacement: np.ndarray, wall: np.ndarray, centre_xy, spacing_mm) -> np.ndarray:
    """(SECTORS, 2) mean circumferential and radial Green-Lagrange strain of a frame's displacement
    (2, H, W) mm over each 60-degree sector of the wall (H, W) bool about ``centre_xy`` (px)."""
    row_mm, col_mm = spacing_mm
    dux_dy, dux_dx = np.gradient(displacement[0], row_mm, col_mm)
    duy_dy, duy_dx = np.gradient(displacement[1], row_mm, col_mm)
    F = np.array([[1 + dux_dx, dux_dy], [duy_dx, 1 + duy_dy]])  # (2, 2, H, W)
    E = 0.5 * (np.einsum("kihw,kjhw->ijhw", F, F) - np.eye(2)[:, :, None, None])
    yy, xx = np.mgrid[:wall.shape[0], :wall.shape[1]]
    angle = np.arctan2((yy - centre_xy[1]) * row_mm, (xx - centre_xy[0]) * col_mm)
    radial = np.stack([np.cos(angle), np.sin(angle)])
    circumferential = np.stack([-np.sin(angle), np.cos(angle)])
    e_rr = np.einsum("ihw,ijhw,jhw->hw", radial, E, radial)
    e_cc = np.einsum("ihw,ijhw,jhw->hw", circumferential, E, circumferential)
    # The wall's edge pixels carry one-sided differences across the boundary: the interior only.
    inside = ndimage.binary_erosion(wall)
    sector = np.floor(np.mod(angle, 2 * np.pi) / (2 * np.pi / SECTORS)).astype(int)
    return np.array([[e_cc[inside & (sector == k)].mean(), e_rr[inside & (sector == k)].mean()] for k in range(SECTORS)])


def trackers_available(has_velocity: bool) -> list[str]:
    names = (["velocity"] if has_velocity else []) + ["flow"]
    try:
        import kornia  # noqa: F401
        import torch  # noqa: F401
    except ImportError:
        print("note: torch/kornia not installed: the register tracker is skipped (pip install -e \".[torch]\")")
        return names
    return names + ["register"]


def evaluate(study: Path, only: list[str] | None = None) -> list[dict]:
    from elastomap.pipeline.load import load_study
    from elastomap.stages.segment import segment
    from elastomap.stages.track import TrackSettings
    from elastomap.stages.trackers import FILLING_RETRACKED, MAGNITUDE_TRACKERS, track_magnitude, track_sequence

    sequence = load_study(study)
    meta = json.loads((study / "meta.json").read_text())
    params = json.loads((study / "truth" / "params.json").read_text())
    periodic = meta.get("phase") == "cycle"
    truth = np.load(study / "truth" / "displacement.npy").astype(np.float64)
    truth_wall = np.load(study / "truth" / "myocardium_mask.npy")[0]
    masks = segment(sequence.magnitude, spacing_mm=sequence.spacing_mm[0]).myocardium
    both = truth_wall & masks[0]
    magnitude = np.hypot(truth[:, 0], truth[:, 1])[:, truth_wall].mean(axis=1)
    frame = int(np.argmax(magnitude)) if periodic else len(truth) - 1  # peak systole, or the end of filling
    centre = np.array(params["center_mm"]) / np.array(sequence.spacing_mm)[::-1]
    true_strain = sector_strains(truth[frame], truth_wall, centre, sequence.spacing_mm)
    rows = []
    for name in [t for t in trackers_available(sequence.velocity is not None) if only is None or t in only]:
        start = time.perf_counter()
        tracked = track_sequence(sequence.magnitude, sequence.velocity, sequence.venc_mm_s, sequence.times,
                                 sequence.spacing_mm, masks, TrackSettings(tracker=name), periodic=periodic)
        seconds = time.perf_counter() - start
        d = tracked.displacement.astype(np.float64) - truth
        epe = np.hypot(d[:, 0], d[:, 1])[:, both]
        strain = sector_strains(tracked.displacement[frame].astype(np.float64), both, centre, sequence.spacing_mm)
        rows.append({"study": study.name, "tracker": name, "mean": float(epe.mean()), "p95": float(np.percentile(epe, 95)),
                     "frame": frame, "frame_mean": float(epe[frame].mean()),
                     "strain": float(np.abs(strain - true_strain).max()), "seconds": seconds})
        r = rows[-1]
        r["frame_radial"], r["frame_along_wall"] = radial_and_along_wall(d[frame], centre, both)
        print(f"{study.name:<14}{name:<10}{r['mean']:>9.3f}{r['p95']:>9.3f}{r['frame_mean']:>12.3f}{r['strain']:>12.4f}"
              f"{seconds:>9.1f}", flush=True)
        print(f"{'':<14}{'':<10}frame {frame}: mean |error| {r['frame_radial']:.3f} mm radial, {r['frame_along_wall']:.3f} mm "
              "along the wall", flush=True)
        if periodic and name in MAGNITUDE_TRACKERS:
            first, last = filling_window(sequence, masks)
            dt = float(sequence.times[1] - sequence.times[0])
            retracked = track_magnitude(name, sequence.magnitude, masks, dt, sequence.spacing_mm, periodic=True,
                                        filling=(first, last)).displacement.astype(np.float64)
            r["filling_from_ed"] = window_error(tracked.displacement.astype(np.float64), truth, first, last, both)
            r["filling_retracked"] = window_error(retracked, truth, first, last, both)
            product = "the second" if name in FILLING_RETRACKED else "the first"
            print(f"{'':<14}{'':<10}filling window {first}-{last}: error {r['filling_from_ed']:.3f} mm from end-diastole, "
                  f"{r['filling_retracked']:.3f} mm tracked from its first frame ({product} is the product's path)", flush=True)
    return rows


def radial_and_along_wall(error: np.ndarray, centre_xy, wall: np.ndarray) -> tuple[float, float]:
    """Mean absolute radial and along-wall (tangential) parts (mm) of an error field (2, H, W) over ``wall``,
    about ``centre_xy`` (px)."""
    rows, cols = np.mgrid[:wall.shape[0], :wall.shape[1]]
    angle = np.arctan2(rows - centre_xy[1], cols - centre_xy[0])
    radial = error[0] * np.cos(angle) + error[1] * np.sin(angle)
    along = -error[0] * np.sin(angle) + error[1] * np.cos(angle)
    return float(np.abs(radial[wall]).mean()), float(np.abs(along[wall]).mean())


def filling_window(sequence, masks: np.ndarray) -> tuple[int, int]:
    """The filling window the pipeline would find (``stages.phases``, meta.json's hints first)."""
    from elastomap.stages.phases import cavity_areas, detect_phases

    hints = sequence.cycle or {}
    phases = detect_phases(cavity_areas(masks, sequence.spacing_mm), sequence.times, phase=hints.get("phase"),
                           ed_frame=hints.get("ed_frame"), es_frame=hints.get("es_frame"))
    return phases.filling


def window_error(displacement: np.ndarray, truth: np.ndarray, first: int, last: int, wall: np.ndarray) -> float:
    """Mean endpoint error (mm) over ``wall`` and frames first+1..last of the motion from frame ``first``."""
    error = (displacement[first + 1:last + 1] - displacement[first]) - (truth[first + 1:last + 1] - truth[first])
    return float(np.hypot(error[:, 0], error[:, 1])[:, wall].mean())


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("studies", nargs="*", type=Path)
    parser.add_argument("--seeds", type=int, nargs="+", default=[50, 51, 52])
    parser.add_argument("--kinds", nargs="+", choices=tuple(KINDS), default=list(KINDS))
    parser.add_argument("--out", type=Path, default=Path("results") / "eval_tracking")
    parser.add_argument("--trackers", nargs="+", help="only these trackers (default: every one the study allows)")
    args = parser.parse_args(argv)
    studies = args.studies or [render(args.out, kind, seed) for kind in args.kinds for seed in args.seeds]
    print(f"{'study':<14}{'tracker':<10}{'mean mm':>9}{'p95 mm':>9}{'frame* mm':>12}{'strain err':>12}{'time s':>9}")
    print("(frame*: the end of filling, or peak systole of a beat; strain err: the worst of six sectors' circumferential "
          "and radial strain at that frame)")
    rows = [row for study in studies for row in evaluate(study, args.trackers)]
    print("\nmedians per kind and tracker")
    kinds = sorted({row["study"].rsplit("_", 1)[0] for row in rows})
    for kind in kinds:
        for name in dict.fromkeys(row["tracker"] for row in rows):
            chosen = [row for row in rows if row["tracker"] == name and row["study"].rsplit("_", 1)[0] == kind]
            if chosen:
                med = {key: float(np.median([row[key] for row in chosen])) for key in ("mean", "p95", "frame_mean", "strain", "seconds")}
                print(f"{kind:<14}{name:<10}{med['mean']:>9.3f}{med['p95']:>9.3f}{med['frame_mean']:>12.3f}"
                      f"{med['strain']:>12.4f}{med['seconds']:>9.1f}   ({len(chosen)} studies)")
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "eval_tracking.json").write_text(json.dumps(rows, indent=1))


if __name__ == "__main__":
    main()
