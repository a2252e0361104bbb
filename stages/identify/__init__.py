"""Identifiers of Young's modulus per element: LS, EKF, FSDI and NPFSI behind one interface.

>>> result = identify("npfsi", problem, IdentifierSettings(theta0=75.0))
"""
from __future__ import annotations

import copy
from dataclasses import dataclass, field, replace
from typing import Callable

from elastomap.stages.identify.ekf import identify_ekf
from elastomap.stages.identify.fsdi import identify_fsdi
from elastomap.stages.identify.ls import identify_ls
from elastomap.stages.identify.ls_matrix_free import (
    data_level_matrix_free,
    identify_ls_matrix_free,
    matrix_free_reason,
    uses_matrix_free,
)
from elastomap.stages.identify.ls_regularised import choose_prior, data_level
from elastomap.stages.identify.npfsi import identify_npfsi
from elastomap.stages.identify.problem import IdentificationProblem
from elastomap.stages.identify.settings import METHODS, IdentificationResult, IdentifierSettings, PriorChoice

_IDENTIFIERS = {"ls": identify_ls, "ekf": identify_ekf, "fsdi": identify_fsdi, "npfsi": identify_npfsi}
_FILTERS = ("ekf", "fsdi", "npfsi")
PRIOR_RETRIES = 2  # half decades: a stronger prior keeps the filter's linearisation closer to the data's level

Progress = Callable[[int, int], None]


def identify(
    method: str,
    problem: IdentificationProblem,
    settings: IdentifierSettings | None = None,
    *,
    progress: Progress | None = None,
    prepared: PreparedPrior | None = None,
) -> IdentificationResult:
    """Run one identifier.

    Parameters
    ----------
    method : {"ls", "ekf", "fsdi", "npfsi"}
    problem : IdentificationProblem
    settings : IdentifierSettings, optional
    progress : callable, optional
        ``progress(done, total)`` after each frame update.
    prepared : PreparedPrior, optional
        ``prepare_prior(problem, settings)`` of the same problem and settings, so that several
        methods on one data set share the level and the weight choice (the same numbers each
        would compute alone).
    """
    if method not in _IDENTIFIERS:
        raise ValueError(f"method must be one of {METHODS}, got {method!r}")
    settings = settings or IdentifierSettings()
    if prepared is not None and replace(settings, theta0=prepared.settings.theta0) != prepared.settings:
        raise ValueError("prepared was made for other settings: pass prepare_prior(problem, settings) of these")
    matrix_free = uses_matrix_free(method, problem, settings)
    prepared = prepared or prepare_prior(problem, settings, for_filters=method in _FILTERS and not matrix_free)
    settings = prepared.settings
    if matrix_free:
        if "estimate" not in prepared.matrix_free:
            prepared.matrix_free["estimate"] = identify_ls_matrix_free(problem, settings, method=method, progress=progress)
        result = as_method(prepared.matrix_free["estimate"], method)
    elif method in _FILTERS:
        if prepared.choice is None:  # a filter the matrix-free path does not stand for (FSDI) at scale
            prepared = replace(prepared, choice=choose_prior(problem, settings))
        result = _IDENTIFIERS[method](problem, settings, progress=progress, prior=prepared.choice)
    else:
        result = _IDENTIFIERS[method](problem, settings, progress=progress)
    if not matrix_free:
        result = retry_stronger_prior(method, problem, settings, result, prepared.choice, progress=progress)
    if prepared.level is not None:
        result.diagnostics["level_kpa"] = prepared.level
    return result


def as_method(result: IdentificationResult, method: str) -> IdentificationResult:
    """The matrix-free estimate reported as ``method``'s, with the reason it stands for that method."""
    diagnostics = copy.deepcopy(result.diagnostics)
    diagnostics.pop("path_reason", None)
    if method != "ls":
        diagnostics["path_reason"] = matrix_free_reason(method)
    return replace(result, method=method, diagnostics=diagnostics)


@dataclass(frozen=True)
class PreparedPrior:
    """What every method on one problem shares: the settings with theta0 set to the data's level
    (``level``, kPa; None without a spatial prior), the filters' ``PriorChoice`` (None until a
    filter needs it) and, at scale, the matrix-free estimate that LS, the EKF and NPFSI all stand for
    (``matrix_free``: computed by the first of them, kept for the others)."""

    settings: IdentifierSettings
    level: float | None = None
    choice: PriorChoice | None = None
    matrix_free: dict = field(default_factory=dict, compare=False)


def prepare_prior(problem: IdentificationProblem, settings: IdentifierSettings, *, for_filters: bool = True) -> PreparedPrior:
    """The spatial prior's centre and, for the filters, its weight (``PreparedPrior``). Above
    ``ls_matrix_free.MATRIX_FREE_ABOVE`` elements the level comes from forward runs alone."""
    if settings.prior == "none":
        return PreparedPrior(settings, None, PriorChoice(None))
    # The spatial prior is centred on the data's level, found globally: theta0 is then a start no more.
    at_scale = uses_matrix_free("ls", problem, replace(settings, ls_residual="output"))
    level = (data_level_matrix_free if at_scale else data_level)(problem, settings)
    settings = replace(settings, theta0=level)
    # At scale the filters' weight is the matrix-free path's own choice (``identify``): no dense LS for it here.
    return PreparedPrior(settings, level, choose_prior(problem, settings) if for_filters and not at_scale else None)


def retry_stronger_prior(method: str, problem: IdentificationProblem, settings: IdentifierSettings,
                         result: IdentificationResult, choice: PriorChoice | None = None, *,
                         progress: Progress | None = None) -> IdentificationResult:
    """A filter that diverged with a data-chosen prior weight W is run again with W stronger by a half
    decade, at most ``PRIOR_RETRIES`` times, rather than reported at once; each try is recorded in
    ``diagnostics["prior_retries"]``. A given W, or no prior, is the user's choice and is not changed.
    The retries keep ``choice``'s LS estimate as the first pass's TV weights."""
    weight = result.diagnostics.get("prior_weight")
    if method not in ("ekf", "npfsi") or settings.prior == "none" or settings.prior_weight is not None or weight is None:
        return result  # FSDI's divergence is its equation error's, which no prior weight mends
    first, retries = result, []
    for _ in range(PRIOR_RETRIES):
        if not result.diagnostics.get("diverged"):
            break
        retries.append({"prior_weight": float(weight), "reason": result.diagnostics.get("reason", "")})
        weight = float(weight) * 10.0**0.5
        stronger = PriorChoice(weight, {"prior_weight": weight}, None if choice is None else choice.estimate,
                               None if choice is None else choice.edge_weights)
        result = _IDENTIFIERS[method](problem, settings, progress=progress, prior=stronger)
        result.diagnostics["prior_weight_source"] = "evidence, then strengthened after a divergence"
    if retries:
        for key in ("prior_weights_tried", "discrepancy_weight", "prior_weight_warnings"):
            if key in first.diagnostics:
                result.diagnostics[key] = first.diagnostics[key]
        result.diagnostics["prior_retries"] = retries
        result.diagnostics.setdefault("prior_weight_warnings", []).append(
            f"{method} diverged with W = {retries[0]['prior_weight']:.3g} ({retries[0]['reason']}); "
            f"rerun with W = {float(result.diagnostics['prior_weight']):.3g}"
            + (" and still diverged" if result.diagnostics.get("diverged") else ""))
    return result


__all__ = ["METHODS", "IdentificationProblem", "IdentificationResult", "IdentifierSettings", "PreparedPrior", "identify",
           "prepare_prior"]
