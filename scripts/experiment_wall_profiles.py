"""Experiment: the wall's borders read by a profile model learned from expert contours, leave-one-patient-out.

    python scripts/experiment_wall_profiles.py [--data DIR [DIR ...]] [--no-rule-offset] [--weight-decay W]
                                                [--ray-stride N]

Issue 18 asks whether a learned component generalises where the rules do not. This one refines the rule
segmenter's contours (``stages/segment.py``) along its rays:

* Along each of the rule contour's rays (``N_ANGLES`` about the pool's centre) the image in which the
  segmenter seeks edges is sampled in millimetres and normalised by the blood's level on that ray and
  the image's dark floor (SSFP contrast is relative: gain, offset and coil shading drop out).
* Each candidate radius within ``BAND_MM`` of the rule's border is described by the normalised
  intensity at ``OFFSETS_MM`` about it (the pool or trabeculae inside, the wall and what lies beyond),
  its distance from the rule's border (unless ``--no-rule-offset``) and, for the epicardium, the wall
  thickness it implies.
* A small network (one hidden layer of ``HIDDEN``) scores the candidates; on each ray the scores are a
  softmax over its candidates, trained (L-BFGS) as the probability of the candidate nearest the expert's
  border; the closed contour of least total -log probability plus a squared change of radius between
  neighbouring rays is found by dynamic programming (``ring_search.circular_path``), its step cost the
  best of ``STEP_COSTS`` on the training patients.

For every Sunnybrook patient under ``../shared/data`` (or the study folders given) the rule segmenter
runs on the contoured slices as a stack; at each slice's ED frame (endo- and epicardium) and ES frame
(endocardium) the rays are sampled (cached under ``results/wall_profiles``). For each patient held out,
a model is trained on the others; printed: the mean |border - expert| (mm, over all rays) of the rule
and of the model, on the training patients and on the one held out. Measured (docs/real-data.md): the
model halves the rule's error on the patients it was trained on and is worse than the rule on the one
held out, so it is not in the product.
"""
from __future__ import annotations

import argparse
import pickle
import sys
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np
from scipy import ndimage, optimize
from skimage.draw import polygon2mask

sys.path.insert(0, str(Path(__file__).resolve().parent))
import eval_real  # noqa: E402

from elastomap.stages.ring_search import circular_path  # noqa: E402
from elastomap.stages.segment import N_ANGLES, SegmentSettings, edge_images, segment_stack  # noqa: E402

OFFSETS_MM = np.arange(-10.0, 10.5, 1.0)  # a border's context: a wall's thickness either side
BAND_MM = 10.0  # how far a border may move from the rule's: about a wall's thickness
CANDIDATE_STEP_MM = 0.5  # finer than the pixels of a clinical cine (1.2-2 mm)
MAX_STEP_MM = 1.0  # a border's radius changes by at most this between rays 2 degrees apart (45 degrees of slope at 30 mm)
MIN_THICKNESS_MM = 3.0  # thinner than the thinnest infarcted wall
HIDDEN = 16


@dataclass(frozen=True)
class BorderModel:
    """One border's network: w1 (F, HIDDEN), b1 (HIDDEN,), w2 (HIDDEN,), feature mean and scale (F,);
    step_cost: the DP's cost per squared candidate step between neighbouring rays."""

    w1: np.ndarray
    b1: np.ndarray
    w2: np.ndarray
    mean: np.ndarray
    scale: np.ndarray
    step_cost: float

    def scores(self, features: np.ndarray) -> np.ndarray:
        """Unnormalised log-scores (...,) of candidate features (..., F)."""
        hidden = np.tanh(((features - self.mean) / self.scale) @ self.w1 + self.b1)
        return hidden @ self.w2


@dataclass(frozen=True)
class WallProfileModel:
    """The endo- and epicardial border models."""

    endo: BorderModel
    epi: BorderModel


def polar_profiles(image: np.ndarray, center_xy, step_mm: float, reach_mm: float, spacing_mm: float,
                   n_angles: int) -> np.ndarray:
    """Intensity (n_angles, R) of ``image`` (H, W) along rays from ``center_xy`` (x, y) px at equal angles
    (0 along +x, towards +y), sampled every ``step_mm`` from 0 to ``reach_mm``; beyond the image, its
    nearest edge."""
    radii = np.arange(0.0, reach_mm + 0.5 * step_mm, step_mm) / spacing_mm
    angles = np.linspace(0, 2 * np.pi, n_angles, endpoint=False)
    xs = center_xy[0] + radii[None] * np.cos(angles)[:, None]
    ys = center_xy[1] + radii[None] * np.sin(angles)[:, None]
    return ndimage.map_coordinates(image, [ys.ravel(), xs.ravel()], order=1, mode="nearest").reshape(xs.shape)


def normalised_profiles(profiles: np.ndarray, r_endo_mm: np.ndarray, step_mm: float) -> np.ndarray:
    """``profiles`` (A, R) sampled every ``step_mm`` from the centre, as (I - floor) / (blood - floor): the
    blood's level per ray the median between 0.3 and 1 times the endocardial radius ``r_endo_mm`` (A,)
    (inflow voids or a papillary tip at the centre left out), smoothed around the ring over 62 degrees
    (coil shading varies slowly in angle); the floor the 5th percentile of all samples (lung, air, noise)."""
    radii = np.arange(profiles.shape[1]) * step_mm
    inside = (radii[None] >= 0.3 * r_endo_mm[:, None]) & (radii[None] <= r_endo_mm[:, None])
    blood = np.array([np.median(row[mask]) if mask.any() else np.nan for row, mask in zip(profiles, inside)])
    known = np.isfinite(blood)
    if not known.any():
        raise ValueError("no blood inside the endocardium on any ray")
    blood = np.interp(np.arange(len(blood)), np.flatnonzero(known), blood[known], period=len(blood))
    blood = ndimage.median_filter(blood, size=max(3, len(blood) * 62 // 360), mode="wrap")
    floor = np.percentile(profiles, 5)
    return (profiles - floor) / np.maximum(blood - floor, 1e-12)[:, None]


def candidate_features(norm: np.ndarray, step_mm: float, candidates_mm: np.ndarray, extra: list) -> np.ndarray:
    """(A, J, F) features of candidate radii ``candidates_mm`` (A, J): the normalised profile ``norm``
    (A, R) at ``OFFSETS_MM`` about each candidate (linear interpolation, the ray's last sample beyond
    its end), then each of ``extra`` ((A, J) arrays, mm)."""
    position = (candidates_mm[..., None] + OFFSETS_MM) / step_mm
    position = np.clip(position, 0, norm.shape[1] - 1.0)
    low = np.minimum(np.floor(position).astype(int), norm.shape[1] - 2)
    weight = position - low
    rows = np.arange(norm.shape[0])[:, None, None]
    sampled = (1 - weight) * norm[rows, low] + weight * norm[rows, low + 1]
    return np.concatenate([sampled] + [e[..., None] for e in extra], axis=-1)


def candidates_about(border_mm: np.ndarray, low_mm: np.ndarray | float = 0.0) -> np.ndarray:
    """(A, J) candidate radii mm within ``BAND_MM`` of ``border_mm`` (A,) every ``CANDIDATE_STEP_MM``,
    none below ``low_mm`` (clipped to it, so the candidates stay one grid per ray)."""
    offsets = np.arange(-BAND_MM, BAND_MM + 0.5 * CANDIDATE_STEP_MM, CANDIDATE_STEP_MM)
    return np.maximum(border_mm[:, None] + offsets[None], np.broadcast_to(np.asarray(low_mm, float), border_mm.shape)[:, None])


def endo_features(norm: np.ndarray, step_mm: float, rule_endo_mm: np.ndarray, rule_offset: bool) -> tuple:
    """(candidates (A, J) mm, features (A, J, F)) of the endocardium about the rule's (A,) mm; with
    ``rule_offset`` the candidate's distance from the rule's border is a feature."""
    candidates = candidates_about(rule_endo_mm, 2.0)
    extra = [candidates - rule_endo_mm[:, None]] if rule_offset else []
    return candidates, candidate_features(norm, step_mm, candidates, extra)


def epi_features(norm: np.ndarray, step_mm: float, rule_epi_mm: np.ndarray, endo_mm: np.ndarray, rule_offset: bool) -> tuple:
    """As ``endo_features`` for the epicardium, with the wall thickness from ``endo_mm`` (A,) as a feature."""
    candidates = candidates_about(rule_epi_mm, endo_mm + MIN_THICKNESS_MM)
    extra = ([candidates - rule_epi_mm[:, None]] if rule_offset else []) + [candidates - endo_mm[:, None]]
    return candidates, candidate_features(norm, step_mm, candidates, extra)


def best_border(model: BorderModel, candidates: np.ndarray, features: np.ndarray) -> np.ndarray:
    """Radii (A,) mm: the closed path of least -log softmax of ``model``'s scores over each ray's
    ``candidates`` (A, J) with features (A, J, F), plus its step cost (``circular_path``)."""
    scores = model.scores(features)
    cost = -(scores - _logsumexp(scores))
    # Candidates clipped to a floor repeat the same radius: only the first of them stays allowed.
    repeated = np.zeros_like(cost, dtype=bool)
    repeated[:, 1:] = candidates[:, 1:] <= candidates[:, :-1]
    cost[repeated] = np.inf
    path = circular_path(cost, int(round(MAX_STEP_MM / CANDIDATE_STEP_MM)), model.step_cost)
    return candidates[np.arange(len(path)), path]


def _logsumexp(scores: np.ndarray) -> np.ndarray:
    top = scores.max(axis=-1, keepdims=True)
    return top + np.log(np.exp(scores - top).sum(axis=-1, keepdims=True))


def fit_border(features: np.ndarray, target: np.ndarray, allowed: np.ndarray, *, weight_decay: float = 1e-3,
               rng: np.random.Generator | int = 0, max_iterations: int = 400) -> BorderModel:
    """A ``BorderModel`` (step_cost 0) trained on rays: ``features`` (N, J, F) of each ray's candidates,
    ``target`` (N,) the index of the candidate nearest the expert's border, ``allowed`` (N, J) bool; by
    L-BFGS on the mean -log softmax probability of the target plus ``weight_decay`` times the squared
    weights (mean over the weights)."""
    rng = np.random.default_rng(rng)
    n, j, f = features.shape
    flat = features[allowed]
    mean, scale = flat.mean(axis=0), flat.std(axis=0) + 1e-6
    x = (features - mean) / scale
    mask = np.where(allowed, 0.0, -np.inf)
    sizes = [(f, HIDDEN), (HIDDEN,), (HIDDEN,)]
    split = np.cumsum([np.prod(s) for s in sizes])[:-1]

    def unpack(theta):
        return [part.reshape(s) for part, s in zip(np.split(theta, split), sizes)]

    def objective(theta):
        w1, b1, w2 = unpack(theta)
        hidden = np.tanh(x @ w1 + b1)  # (N, J, H)
        scores = hidden @ w2 + mask
        log_p = scores - _logsumexp(scores)
        p = np.exp(log_p)
        loss = -log_p[np.arange(n), target].mean()
        d_scores = p.copy()
        d_scores[np.arange(n), target] -= 1.0
        d_scores /= n
        d_hidden = d_scores[..., None] * w2 * (1 - hidden**2)
        grads = [np.einsum("njf,njh->fh", x, d_hidden), d_hidden.sum(axis=(0, 1)), np.einsum("nj,njh->h", d_scores, hidden)]
        weights = np.concatenate([w1.ravel(), w2])
        loss += weight_decay * (weights**2).mean()
        grads[0] = grads[0] + 2 * weight_decay * w1 / weights.size
        grads[2] = grads[2] + 2 * weight_decay * w2 / weights.size
        return loss, np.concatenate([g.ravel() for g in grads])

    theta0 = np.concatenate([rng.normal(0, 1 / np.sqrt(f), f * HIDDEN), np.zeros(HIDDEN), rng.normal(0, 1 / np.sqrt(HIDDEN), HIDDEN)])
    result = optimize.minimize(objective, theta0, jac=True, method="L-BFGS-B", options={"maxiter": max_iterations})
    w1, b1, w2 = unpack(result.x)
    return BorderModel(w1, b1, w2, mean, scale, 0.0)


STEP_COSTS = (0.1, 0.3, 1.0, 3.0, 10.0)  # chosen on the training patients' rays


def first_exit_mm(mask: np.ndarray, center_xy, spacing_mm: float, reach_mm: float) -> np.ndarray:
    """(A,) mm: along each ray from ``center_xy``, the radius where ``mask`` (H, W) bool is first left."""
    inside = polar_profiles(mask.astype(float), center_xy, CANDIDATE_STEP_MM, reach_mm, spacing_mm, N_ANGLES) > 0.5
    return np.argmax(~inside, axis=1) * CANDIDATE_STEP_MM


def patient_rays(patient: Path, cache: Path) -> list:
    """Per contoured slice and frame: (norm (A, R), rule endo, rule epi, expert endo, expert epi or None) mm;
    cached under ``cache`` by patient and the segmenter's source (``eval_real.cache_key``)."""
    cached = cache / f"rays_{patient.name}_{eval_real.cache_key({})}.pickle"
    if cached.exists():
        return pickle.loads(cached.read_bytes())
    slices = eval_real.contoured_slices(patient, eval_real.read_slices(patient / "dicom"))
    settings = SegmentSettings()
    segs = segment_stack([item[2] for item in slices], settings, spacing_mm=slices[0][3])
    out = []
    for (_, numbers, frames, spacing, ed, es, _), seg in zip(slices, segs):
        if isinstance(seg, ValueError):
            continue
        edges = edge_images(frames, settings, spacing)
        for number, with_epi in ((ed, True), (es, False)):
            k = numbers.index(number)
            center = seg.centers[k]
            rule_endo = np.hypot(*(seg.endo[k] - center).T) * spacing
            rule_epi = np.hypot(*(seg.epi[k] - center).T) * spacing
            reach = float(rule_epi.max()) + BAND_MM + OFFSETS_MM.max() + CANDIDATE_STEP_MM
            profiles = polar_profiles(edges[k], center, CANDIDATE_STEP_MM, reach, spacing, N_ANGLES)
            norm = normalised_profiles(profiles, rule_endo, CANDIDATE_STEP_MM)
            shape = frames.shape[1:]
            mask = lambda kind: polygon2mask(shape, eval_real.contour(patient, number, kind)[:, ::-1])  # noqa: E731
            expert_endo = first_exit_mm(mask("i"), center, spacing, reach)
            expert_epi = first_exit_mm(mask("o"), center, spacing, reach) if with_epi else None
            out.append((norm, rule_endo, rule_epi, expert_endo, expert_epi))
    cache.mkdir(parents=True, exist_ok=True)
    cached.write_bytes(pickle.dumps(out))
    return out


def training_set(rays: list, border: str, rule_offset: bool) -> tuple:
    """(features (N, J, F), target (N,), allowed (N, J)) over the rays whose expert border lies within
    the candidates."""
    features, targets, allowed = [], [], []
    for norm, rule_endo, rule_epi, expert_endo, expert_epi in rays:
        if border == "endo":
            candidates, f = endo_features(norm, CANDIDATE_STEP_MM, rule_endo, rule_offset)
            expert = expert_endo
        else:
            if expert_epi is None:
                continue
            candidates, f = epi_features(norm, CANDIDATE_STEP_MM, rule_epi, expert_endo, rule_offset)
            expert = expert_epi
        ok = np.ones_like(candidates, dtype=bool)
        ok[:, 1:] = candidates[:, 1:] > candidates[:, :-1]
        target = np.argmin(np.where(ok, np.abs(candidates - expert[:, None]), np.inf), axis=1)
        within = np.abs(candidates[np.arange(len(target)), target] - expert) <= CANDIDATE_STEP_MM
        features.append(f[within])
        targets.append(target[within])
        allowed.append(ok[within])
    return np.concatenate(features), np.concatenate(targets), np.concatenate(allowed)


def border_errors(model: WallProfileModel, rays: list, rule_offset: bool) -> dict:
    """Mean |border - expert| mm over all rays, the rule's and the model's, per border."""
    errors = {"endo rule": [], "endo model": [], "epi rule": [], "epi model": []}
    for norm, rule_endo, rule_epi, expert_endo, expert_epi in rays:
        endo = best_border(model.endo, *endo_features(norm, CANDIDATE_STEP_MM, rule_endo, rule_offset))
        errors["endo rule"].append(np.abs(rule_endo - expert_endo))
        errors["endo model"].append(np.abs(endo - expert_endo))
        if expert_epi is not None:
            epi = best_border(model.epi, *epi_features(norm, CANDIDATE_STEP_MM, rule_epi, endo, rule_offset))
            errors["epi rule"].append(np.abs(rule_epi - expert_epi))
            errors["epi model"].append(np.abs(epi - expert_epi))
    return {key: float(np.mean(np.concatenate(value))) for key, value in errors.items()}


def every_nth_ray(rays: list, stride: int) -> list:
    """The rays thinned to every ``stride``-th (neighbouring rays 2 degrees apart see nearly the same profile)."""
    return [(n[::stride], a[::stride], b[::stride], c[::stride], None if d is None else d[::stride]) for n, a, b, c, d in rays]


def train(rays: list, rule_offset: bool, weight_decay: float, stride: int) -> WallProfileModel:
    """A model fitted on every ``stride``-th of ``rays``; each border's step cost the best of ``STEP_COSTS``
    on all of them."""
    fitted = {border: fit_border(*training_set(every_nth_ray(rays, stride), border, rule_offset), weight_decay=weight_decay)
              for border in ("endo", "epi")}
    model = WallProfileModel(fitted["endo"], fitted["epi"])
    best = {}
    for border in ("endo", "epi"):
        scored = []
        for cost in STEP_COSTS:
            trial = replace(model, **{border: replace(getattr(model, border), step_cost=cost)})
            scored.append((border_errors(trial, rays, rule_offset)[f"{border} model"], cost))
        best[border] = replace(getattr(model, border), step_cost=min(scored)[1])
    return WallProfileModel(best["endo"], best["epi"])


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--data", type=Path, nargs="+", help="study folders (dicom/, contours/); default: every "
                        "sunnybrook_* folder under ../shared/data")
    parser.add_argument("--no-rule-offset", action="store_true", help="leave the distance from the rule's border out of the features")
    parser.add_argument("--weight-decay", type=float, default=1e-3)
    parser.add_argument("--ray-stride", type=int, default=4, help="fit on every N-th ray")
    args = parser.parse_args()
    patients = [p for p in (args.data or sorted(eval_real.DATA.glob("sunnybrook_*"))) if (p / "dicom").is_dir()]
    if len(patients) < 2:
        print("need at least two patients with expert contours; nothing to evaluate")
        return 0
    rays = {}
    for patient in patients:
        rays[patient.name] = patient_rays(patient, Path("results") / "wall_profiles")
        print(f"{patient.name}: {len(rays[patient.name])} contoured frames", flush=True)
    rule_offset = not args.no_rule_offset
    print(f"\nmean |border - expert| mm over all rays; features: profile{' + rule offset' if rule_offset else ''}, "
          f"weight decay {args.weight_decay}")
    print(f"{'held out':<22} {'':>9} {'endo rule':>9} {'endo model':>10} {'epi rule':>9} {'epi model':>9} {'step costs':>12}")
    for held in rays:
        training = [ray for name in rays if name != held for ray in rays[name]]
        model = train(training, rule_offset, args.weight_decay, args.ray_stride)
        for label, scored in (("trained on", training), ("held out", rays[held])):
            e = border_errors(model, scored, rule_offset)
            print(f"{held if label == 'held out' else '':<22} {label:>9} {e['endo rule']:9.2f} {e['endo model']:10.2f} "
                  f"{e['epi rule']:9.2f} {e['epi model']:9.2f} {model.endo.step_cost:6.2f}/{model.epi.step_cost:.2f}", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
