"""Endpoint error of each tracker against a phantom's truth, over the wall and all frames.

    python scripts/eval_tracking.py [STUDY ...]     (default: sample_data/phantom_default)

Prints mean and 95th percentile of the endpoint error (mm) per tracker, with the truth's
wall masks and with the segmented ones.
"""
from __future__ import annotations

import sys
from pathlib import Path

import numpy as np

from elastomap.pipeline.load import load_study  # noqa: E402
from elastomap.stages.segment import segment  # noqa: E402
from elastomap.stages.track import TRACKERS, TrackSettings, track_flow, track_velocity  # noqa: E402


def evaluate(study: Path) -> None:
    sequence = load_study(study)
    v, mag, dt, spacing = sequence.velocity, sequence.magnitude, float(sequence.times[1]), sequence.spacing_mm
    truth_u = np.load(study / "truth" / "displacement.npy").astype(float)
    truth_masks = np.load(study / "truth" / "myocardium_mask.npy")
    peak = np.hypot(truth_u[:, 0], truth_u[:, 1])[:, truth_masks[0]].max()
    print(f"{study}  (peak truth displacement {peak:.2f} mm)")
    print(f"{'tracker':<10}{'masks':<12}{'mean EPE mm':>12}{'p95 EPE mm':>12}")
    for tracker in TRACKERS:
        for label, masks in (("truth", truth_masks), ("segmented", segment(mag).myocardium)):
            if tracker == "velocity":
                out = track_velocity(v, masks, dt, spacing, TrackSettings(tracker=tracker))
            elif tracker == "flow":
                out = track_flow(mag, masks, dt, spacing)
            else:
                from elastomap.stages.track_fused import track_fused

                out = track_fused(mag, v, masks, dt, spacing)
            both = truth_masks[0] & masks[0]
            d = out.displacement - truth_u
            epe = np.hypot(d[:, 0], d[:, 1])[:, both]
            print(f"{tracker:<10}{label:<12}{epe.mean():>12.3f}{np.percentile(epe, 95):>12.3f}")


def main(argv=None):
    studies = [Path(p) for p in (argv if argv is not None else sys.argv[1:])] or [
        Path(__file__).resolve().parents[1] / "sample_data" / "phantom_default"
    ]
    for study in studies:
        evaluate(study)


if __name__ == "__main__":
    main()
