"""Segmentation against the phantom's truth on fresh phantoms (seeds the tests do not use).

    python scripts/eval_phantom_segmentation.py [--frames 12]

The tests check a fixed set of phantoms (seed 5); this script guards against tuning to them:
other seeds and conditions (tags, 15-18 dB, irregular rings, realistic surroundings with a
right ventricle, fat and coil shading, hypertrophic walls of 18 mm), each the minimum and median
myocardium Dice over the frames, and the worst frame.
"""
from __future__ import annotations

import argparse
import sys
import tempfile
from pathlib import Path

import imageio.v3 as iio
import numpy as np

from elastomap.pipeline.phantom import make_phantom  # noqa: E402
from elastomap.stages.report import dice  # noqa: E402
from elastomap.stages.segment import segment  # noqa: E402

CASES = [
    dict(seed=21),
    dict(seed=22, tags=True),
    dict(seed=23, snr_db=15.0, shape_irregularity=0.1),
    dict(seed=24, realistic=True),
    dict(seed=25, realistic=True, tags=True, snr_db=18.0),
    dict(seed=26, realistic=True, infarct_center_deg=250.0, shape_irregularity=0.08),
    dict(seed=27, endo_radius_mm=14.0, epi_radius_mm=32.0, snr_db=18.0),
    dict(seed=28, realistic=True, endo_radius_mm=16.0, epi_radius_mm=34.0),
    dict(seed=29, realistic=True, tags=True, endo_radius_mm=16.0, epi_radius_mm=34.0),
]



def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--frames", type=int, default=12)
    args = parser.parse_args(argv)
    print(f"{'phantom':<80}{'min Dice':>10}{'median':>8}{'worst frame':>13}")
    with tempfile.TemporaryDirectory() as work:
        for i, options in enumerate(CASES):
            study = Path(work) / f"case{i}"
            make_phantom(study, frames=args.frames, **options)
            magnitude = np.stack([iio.imread(p) for p in sorted((study / "magnitude").glob("*.png"))]).astype(float)
            truth = np.load(study / "truth" / "myocardium_mask.npy").astype(bool)
            label = ", ".join(f"{k}={v}" for k, v in options.items())
            try:
                found = segment(magnitude).myocardium.astype(bool)
            except ValueError as error:
                print(f"{label:<80}  FAILED: {error}", flush=True)
                continue
            scores = [dice(a, b) for a, b in zip(found, truth)]
            print(f"{label:<80}{min(scores):>10.3f}{np.median(scores):>8.3f}{int(np.argmin(scores)):>13}", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
