"""Experiment (not in the product): where the register tracker's tagged figure goes (issue 20).

    python scripts/experiment_register_tagged.py [--seeds 50 51 52] [--out results/experiment_register_tagged]

The register tracker reaches 0.13 mm mean endpoint error on tagged filling phantoms against the issue's 0.05
(docs/tracking.md). This separates the tracker from the wall it is given. Per fresh tagged phantom (the seeds of
``scripts/eval_tracking.py``), four runs of ``stages.track_register``: on the segmented wall (the product's path)
or on the phantom's true wall, each with the local intensity fit of the tags' fading as the product has it (a
Gaussian window over every pixel of the crop: pool and surroundings too) or with the window weighted to the
reference wall (normalised convolution: only the wall's tags move with the wall, so only they tell its gain).
Printed: mean and 95th percentile of the endpoint error over the frame-0 wall (true and segmented) and all
frames, and the last frame's mean; then the segmented wall's bias against the truth, as the radius of a circle of
the same area, endo- and epicardium, at the first, middle and last frame (the tags fade from 0.8 to 0.3 deep).
The wall-weighted window is patched in here (kornia's ``gaussian_blur2d`` as the tracker's local fit calls it,
recognised by the crop's shape and a kernel other than the 5 x 5 pre-blur), not in the product.
"""
from __future__ import annotations

import argparse
import contextlib
from pathlib import Path

import numpy as np
from eval_tracking import render  # the same folder: scripts/
from scipy import ndimage


@contextlib.contextmanager
def wall_weighted_local_fit(wall0: np.ndarray, margin_mm: float, pixel_mm: float):
    """While active, the register tracker's local-fit blur over its crop is a blur weighted by ``wall0``."""
    import kornia.filters
    import torch

    from elastomap.stages.track_register import crop_box

    original = kornia.filters.gaussian_blur2d
    rows, cols = crop_box(wall0, int(np.ceil(margin_mm / pixel_mm)))
    weight = torch.as_tensor(wall0[rows, cols], dtype=torch.float64)[None, None]

    def weighted(z, kernel, sigma, *args, **kwargs):
        if tuple(kernel) == (5, 5) or tuple(z.shape[-2:]) != tuple(weight.shape[-2:]):
            return original(z, kernel, sigma, *args, **kwargs)
        norm = original(weight, kernel, sigma).clamp_min(1e-6)
        return original(z * weight, kernel, sigma, *args, **kwargs) / norm

    kornia.filters.gaussian_blur2d = weighted
    try:
        yield
    finally:
        kornia.filters.gaussian_blur2d = original


def equivalent_radii(mask: np.ndarray) -> tuple[float, float]:
    """(endo, epi) mm-per-pixel radii of circles with the cavity's and the epicardium's areas."""
    filled = ndimage.binary_fill_holes(mask)
    return float(np.sqrt((filled & ~mask).sum() / np.pi)), float(np.sqrt(filled.sum() / np.pi))


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seeds", type=int, nargs="+", default=[50, 51, 52])
    parser.add_argument("--out", type=Path, default=Path("results") / "experiment_register_tagged")
    args = parser.parse_args(argv)

    from elastomap.pipeline.load import load_study
    from elastomap.stages.segment import segment
    from elastomap.stages.track_register import RegisterSettings, track_register

    print(f"{'study':<12}{'wall':<11}{'local fit':<11}{'mean':>8}{'p95':>8}{'last':>8}")
    for seed in args.seeds:
        study = render(args.out, "tagged", seed)
        sequence = load_study(study)
        spacing = sequence.spacing_mm
        truth = np.load(study / "truth" / "displacement.npy").astype(np.float64)
        true_walls = np.load(study / "truth" / "myocardium_mask.npy")
        segmented = segment(sequence.magnitude, spacing_mm=spacing[0]).myocardium
        scored = true_walls[0] & segmented[0]
        dt = float(sequence.times[1] - sequence.times[0])
        for wall_name, walls in (("segmented", segmented), ("true", true_walls)):
            for fit_name in ("crop", "wall"):
                patch = (wall_weighted_local_fit(walls[0], RegisterSettings().margin_mm, min(spacing))
                         if fit_name == "wall" else contextlib.nullcontext())
                with patch:
                    tracked = track_register(sequence.magnitude, walls, dt, spacing, tagged=True)
                error = np.hypot(*np.moveaxis(tracked.displacement - truth, 1, 0))[:, scored]
                print(f"{study.name:<12}{wall_name:<11}{fit_name:<11}{error.mean():>8.3f}"
                      f"{np.percentile(error, 95):>8.3f}{error[-1].mean():>8.3f}", flush=True)
        frames = (0, len(truth) // 2, len(truth) - 1)
        bias = np.array([np.subtract(equivalent_radii(segmented[t]), equivalent_radii(true_walls[t])) for t in frames])
        print(f"{'':<12}segmented wall's radius bias (mm) at frames {frames}: endocardium "
              + " / ".join(f"{b:+.2f}" for b in bias[:, 0] * spacing[0])
              + ", epicardium " + " / ".join(f"{b:+.2f}" for b in bias[:, 1] * spacing[0]), flush=True)


if __name__ == "__main__":
    main()
