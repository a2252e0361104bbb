"""The spatial prior's weight W chosen from the data, robustly: a continuation path over log W.

The evidence (MacKay 1992, doi:10.1162/neco.1992.4.3.415; ``priors.log_evidence``) of a weight is
only meaningful at the MAP estimate of that weight: evaluated along a Gauss-Newton run that is
still far from it (the former rule, re-choosing W at every step from theta0), a distant start made
the evidence of the linearised problem favour the weakest prior, and the run then diverged with it
(issue 16: W = 1 and region RMSE 64 / 81 / 33 kPa from theta0 = 95 kPa, W = 100 and 1.2 / 2.6 /
1.8 kPa from 75 on the same data).

So here each candidate W gets its own converged MAP estimate, and the path makes those estimates
independent of the start:

1. W descends a half-decade grid from ``W_START`` (a prior so strong that the moduli are one level
   plus small variations: the misfit is then a near-convex function of one number, reached from
   any theta0), each MAP warm-started from the previous one, so every estimate is a small step
   from a converged one;
2. the log evidence is evaluated at each converged estimate; the descent stops once it has fallen
   ``EVIDENCE_DROP`` below its best (the evidence of a linear-Gaussian problem is unimodal in log W),
   or at ``W_END``; where the best is the strongest prior, the path climbs above ``W_START`` instead;
3. W is the vertex of the parabola through the best grid point's log evidence and its neighbours';
4. a best at either end of the searched range, or a MAP whose misfit rose against the stronger
   prior's (a diverging solve: left out, the walk goes on from the last sound estimate), is
   reported in ``warnings``.

Independent check: the discrepancy principle with the noise level taken from the data. The
misfit chi^2 of the least-regularised estimate on the path estimates the attainable noise floor
(the noise std itself is estimated from the data, so chi^2 per measurement is not 1: model error
adds to it); the discrepancy weight is the largest W whose misfit lies within two standard
deviations of chi^2 (2 sqrt(2 n), n measurements) of that floor: the strongest prior that still
fits the data to their noise. It is an upper bound, not a rival choice (with 10^5 measurements the
band is wide and the principle over-smooths: on the benchmark, h = 2, 30 dB, it allows W = 10^4
where the evidence picks 100 and the region RMSE is lowest); an evidence choice above it is
reported in ``warnings``.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from elastomap.stages.identify.priors import log_evidence

# W scales the prior so that a neighbour difference is held to prior_std theta0 / sqrt(W) (``priors``):
# at theta0 = 75 kPa, prior_std 0.5, W = 10^4 holds it to 0.4 kPa (the moduli nearly one level),
# W = 0.1 to 120 kPa (neighbours hardly coupled); the path extends up to W_MAX when needed.
W_START, W_END, W_MAX = 10.0**4, 10.0**-1, 10.0**7
W_STEP_DECADES = 0.5
EVIDENCE_DROP = 10.0  # log-evidence units (nats) below the best at which the walk stops


@dataclass(frozen=True)
class MapFit:
    """A converged MAP estimate at one weight: theta (Ne,) kPa, its misfit chi2, log evidence,
    whether the solve converged, and what the caller's solver returns beside (``state``)."""

    weight: float
    theta: np.ndarray
    chi2: float
    log_evidence: float
    converged: bool
    state: object = None


@dataclass(frozen=True)
class WeightChoice:
    """The chosen W, its MAP fit, every W tried (ascending) with its log evidence and chi^2, the
    discrepancy-principle W, and warnings for the user (empty when nothing needs saying)."""

    weight: float
    fit: MapFit
    tried: list = field(default_factory=list)
    discrepancy_weight: float | None = None
    warnings: list = field(default_factory=list)

    def diagnostics(self) -> dict:
        return {"prior_weight": self.weight, "prior_weight_source": "evidence along the W path",
                "prior_weights_tried": [[w, ev, chi2] for w, ev, chi2 in self.tried],
                "discrepancy_weight": self.discrepancy_weight, "prior_weight_warnings": list(self.warnings)}


def evidence_of(F: np.ndarray, g: np.ndarray, chi2: float, offset: np.ndarray, Q: np.ndarray) -> float:
    """Log evidence of prior information Q (Ne, Ne) at an estimate with Gauss-Newton data (F, g, chi2)."""
    return log_evidence(F, g, chi2, offset, Q)[0]


def choose_weight(solve_map, n_measurements: int, *, start: float = W_START) -> WeightChoice:
    """Walk the W path with ``solve_map(W, start) -> MapFit`` (start None: theta0) and pick W.

    ``solve_map`` must return the MAP estimate at weight W, started from ``start`` (an earlier
    ``MapFit``), with its log evidence at that estimate. ``n_measurements`` is the number of scalar
    measurements in chi^2 (for the discrepancy bound); the path descends from W = ``start``. The chosen W is the vertex of the parabola
    through the log evidence at the best grid weight and its two neighbours (in log W); its fit is
    the best grid weight's, a warm start for the caller's final solve at W.
    """
    fits: dict[float, MapFit] = {}
    warnings: list[str] = []

    def walk(exponent: float, step: float, limit: float, start: MapFit | None) -> None:
        """Solve at 10^exponent, 10^(exponent + step), ... until the evidence has dropped or ``limit``."""
        previous, best = start, None
        while (exponent - limit) * np.sign(step) <= 1e-9:
            key = round(exponent, 6)
            if key in fits:
                fit = fits[key]
            else:
                fit = solve_map(10.0**exponent, previous)
                if not np.isfinite(fit.log_evidence) or not np.all(np.isfinite(fit.theta)):
                    fit = MapFit(fit.weight, fit.theta, fit.chi2, -np.inf, False)
                weaker = previous is not None and step < 0
                if weaker and fit.chi2 > previous.chi2 * (1 + 1e-6) + 1e-9:
                    # A weaker prior fits at least as well at its own optimum: this solve went astray. It is
                    # not a MAP estimate, so it cannot be chosen, and the path goes on from the last sound one.
                    warnings.append(f"the MAP solve at W = {fit.weight:.3g} fitted worse than at W = "
                                    f"{previous.weight:.3g} (it diverged): left out, the path continued from the "
                                    "stronger prior's estimate")
                    fits[key] = MapFit(fit.weight, fit.theta, fit.chi2, -np.inf, False)
                    exponent += step
                    continue
                fits[key] = fit
            if best is None or fit.log_evidence > best.log_evidence:
                best = fit
            elif fit.log_evidence < best.log_evidence - EVIDENCE_DROP:
                return
            previous = fit
            exponent += step

    top, bottom = np.log10(start), np.log10(W_END)
    walk(top, -W_STEP_DECADES, bottom, None)
    for _ in range(int(round((np.log10(W_MAX) - top) / W_STEP_DECADES))):
        exponents = sorted(fits)
        best_key = max(exponents, key=lambda k: fits[k].log_evidence)
        if best_key != exponents[-1]:
            break
        # The strongest prior tried is the best: the optimum lies above, so the path goes up from it.
        walk(exponents[-1] + W_STEP_DECADES, W_STEP_DECADES, exponents[-1] + W_STEP_DECADES, fits[best_key])
    exponents = sorted(fits)
    values = np.array([fits[k].log_evidence for k in exponents])
    i = int(np.argmax(values))
    best = fits[exponents[i]]
    chosen = best.weight
    if 0 < i < len(exponents) - 1 and np.all(np.isfinite(values[i - 1:i + 2])):
        x, y = np.array(exponents[i - 1:i + 2]), values[i - 1:i + 2]
        a, b, _ = np.polyfit(x, y, 2)
        if a < 0:
            chosen = float(10.0 ** np.clip(-b / (2 * a), x[0], x[2]))
    tried = [(fits[k].weight, fits[k].log_evidence, fits[k].chi2) for k in exponents]
    if i == len(exponents) - 1:
        warnings.append(f"the evidence is largest at the strongest prior tried (W = {best.weight:.3g}): the data "
                        "cannot tell the moduli apart from one level")
    if i == 0:
        warnings.append(f"the evidence is largest at the weakest prior tried (W = {best.weight:.3g}): the prior "
                        "hardly helps; check the noise estimate")
    if not best.converged:
        warnings.append(f"the MAP solve at W = {best.weight:.3g} did not converge in its iterations")
    discrepancy = discrepancy_weight(tried, n_measurements)
    if discrepancy is not None and chosen > discrepancy * (1 + 1e-9):
        warnings.append(f"the evidence's W = {chosen:.3g} is above the discrepancy principle's bound "
                        f"W = {discrepancy:.3g}: its fit misses the data by more than their noise")
    return WeightChoice(chosen, best, tried, discrepancy, warnings)


def discrepancy_weight(tried: list, n_measurements: int) -> float | None:
    """The largest W whose misfit is within 2 sqrt(2 n) of the smallest misfit on the path, or None.

    ``tried`` holds (W, log evidence, chi2) triples. The smallest misfit (the weakest converged
    prior) stands for the noise floor, which is estimated rather than known here.
    """
    finite = [(w, chi2) for w, ev, chi2 in tried if np.isfinite(ev) and np.isfinite(chi2)]
    if len(finite) < 2:
        return None
    floor = min(chi2 for _, chi2 in finite)
    tolerance = 2.0 * np.sqrt(2.0 * n_measurements)
    within = [w for w, chi2 in finite if chi2 <= floor + tolerance]
    return float(max(within))
