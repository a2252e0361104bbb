"""Identifiers of Young's modulus per element: LS, EKF, FSDI and NPFSI behind one interface.

>>> result = identify("npfsi", problem, IdentifierSettings(theta0=75.0))
"""
from __future__ import annotations

from typing import Callable

from stages.identify.ekf import identify_ekf
from stages.identify.fsdi import identify_fsdi
from stages.identify.ls import identify_ls
from stages.identify.npfsi import identify_npfsi
from stages.identify.problem import IdentificationProblem
from stages.identify.settings import METHODS, IdentificationResult, IdentifierSettings

_IDENTIFIERS = {"ls": identify_ls, "ekf": identify_ekf, "fsdi": identify_fsdi, "npfsi": identify_npfsi}

Progress = Callable[[int, int], None]


def identify(
    method: str,
    problem: IdentificationProblem,
    settings: IdentifierSettings | None = None,
    *,
    progress: Progress | None = None,
) -> IdentificationResult:
    """Run one identifier.

    Parameters
    ----------
    method : {"ls", "ekf", "fsdi", "npfsi"}
    problem : IdentificationProblem
    settings : IdentifierSettings, optional
    progress : callable, optional
        ``progress(done, total)`` after each frame update.
    """
    if method not in _IDENTIFIERS:
        raise ValueError(f"method must be one of {METHODS}, got {method!r}")
    return _IDENTIFIERS[method](problem, settings or IdentifierSettings(), progress=progress)


__all__ = ["METHODS", "IdentificationProblem", "IdentificationResult", "IdentifierSettings", "identify"]
