"""What the recursive identifiers (EKF, NPFSI) share: their passes, the model's transition with its
Jacobian blocks, the motion they are linearised about, and the existence failure's message."""
from __future__ import annotations

from dataclasses import dataclass
from typing import Callable

import numpy as np

from elastomap.stages.identify.bridge import NewmarkBridge
from elastomap.stages.identify.modal import ModalTransition, modal_motion, modal_transition
from elastomap.stages.identify.problem import IdentificationProblem
from elastomap.stages.identify.settings import check_estimate

DEFAULT_PASSES = 1  # the paper's single pass over the frames
# IRLS passes of the TV prior (measured before the first pass took the LS estimate's edge weights:
# the third pass then still halved the region RMSE)
TV_PASSES = 3
# Passes with the fixed graph of a refitted TV partition (nothing to reweight): the second starts at the first's
# estimate, its prior and its regressor's motion there, which removes the first pass's linearisation from the
# level (h = 2, 20 dB Poisson, seed 3, NPFSI hard-disc mean: 102.9 kPa after one pass, 104.2 after two, the
# partition-refitted LS 104.6, the region-constant ML with the true partition 104.6).
FIXED_GRAPH_PASSES = 2


def existence_failure(frame: int, pass_index: int) -> str:
    """The diagnostics' reason when the existence condition fails at ``frame`` of pass ``pass_index`` (from 0)."""
    return (f"H-infinity existence condition Sigma > 0 failed at frame {frame} of pass {pass_index + 1}: "
            "raise gamma or lower error_weight")


@dataclass(frozen=True)
class ReferenceMotion:
    """The model's noise-free motion at the reference moduli, which the filters linearise about.

    Attributes
    ----------
    theta : ndarray, shape (Ne,)
        The reference moduli, kPa (the previous pass's estimate; the first pass: the output-error LS
        estimate that chose W).
    path : ndarray, shape (n_frames - 1, substeps + 1, n_dofs)
        The model's noise-free motion at ``theta`` from the initial state as u + beta v (mm) at every substep
        of every frame interval (all dofs), which Jt is taken on.
    step : ModalTransition
        The Newmark frame transition at ``theta`` and its Jacobians.
    """

    theta: np.ndarray
    path: np.ndarray
    step: ModalTransition


def transition(problem: IdentificationProblem, k: int, z: np.ndarray, substeps: int,
               reference: ReferenceMotion | None = None):
    """Mean and Jacobian blocks of the Newmark prediction from frame k: (x^-, Jx, Jt), in the
    model's modal coordinates (``modal``; the plain tangent sweep is ``dense_reference.ekf_transition``).

    Without ``reference``, the paper's extended filter: the model at the state's own moduli
    ``z[2 nf:]``, its Jacobians on the state's motion. With it, the model linearised about the
    reference motion (``reference_motion``):

        x^-_{k+1} = f(x_k, theta_ref) + Jt_ref,k (theta - theta_ref),

    Jx and Jt at theta_ref, Jt on the reference's frame k. f is linear in x for fixed moduli, so the
    augmented system is then exactly linear in z and the filter is the Kalman (H-infinity) filter of
    that linear model: with the known start at rest and no process noise a pass is the Gauss-Newton
    step of the output error from theta_ref (tested), and its passes iterate it. Taking the mean at
    the running estimate while the Jacobians come from the reference (as before) left every modulus
    biased low, most the stiff one (h = 2, 30 dB Poisson, seed 9, hard disc 105 kPa: EKF 99.2,
    NPFSI 101.4, linearised 104.9 and 105.0; the region-constant maximum likelihood 104.9).
    """
    nf = problem.n_free
    if reference is None:
        return modal_transition(NewmarkBridge(problem, z[2 * nf :], substeps), k, z[:nf], z[nf : 2 * nf])
    x, Jx, Jt = reference.step(k, z[:nf], z[nf : 2 * nf], regressor_path=reference.path[k])
    return x + Jt @ (z[2 * nf :] - reference.theta), Jx, Jt


def reference_motion(problem: IdentificationProblem, settings, x0: np.ndarray,
                     reference: np.ndarray) -> ReferenceMotion | None:
    """What the filters linearise about (``IdentifierSettings.regressor_motion``): None for the filter's
    own state, else the model's noise-free motion at ``reference`` (Ne,) kPa from x0 (2 nf,)."""
    if settings.regressor_motion != "model":
        return None
    theta = np.array(reference, dtype=np.float64)
    step = ModalTransition(NewmarkBridge(problem, theta, settings.substeps))
    _, _, path = modal_motion(step.bridge, x0, modes=(step.lam, step.modes), trajectory=True)
    return ReferenceMotion(theta, path, step)


class Diverged(Exception):
    """A filter's update failed at a frame; the message is the diagnostics' ``reason``."""


@dataclass(frozen=True)
class PassStart:
    """How a pass over the frames starts.

    Attributes
    ----------
    index : int
        The pass, from 0.
    start : ndarray, shape (Ne,)
        The moduli the pass starts from, kPa: the prior's mean (theta0) for a restarting TV pass,
        else the previous pass's estimate.
    tv_weights_at : ndarray, shape (Ne,), or None
        The estimate the TV edge weights are taken at (the first pass: the LS estimate that chose
        W, where there is one); None for the other priors.
    reference : ndarray, shape (Ne,)
        The estimate the filter is linearised about (``reference_motion``).
    """

    index: int
    start: np.ndarray
    tv_weights_at: np.ndarray | None
    reference: np.ndarray


@dataclass
class Passes:
    """What ``filter_passes`` produced: the estimate after each update (kPa), the last pass's start
    (``PassStart``) and the filter's last state vector."""

    history: list
    last: PassStart
    z: np.ndarray


def filter_passes(problem: IdentificationProblem, settings, prior, diagnostics: dict, *, default_passes: int,
                  frames: range, begin_pass: Callable, update: Callable, modulus: Callable = np.copy,
                  frame_label: int = 0, bounds: tuple | None = None, count_negative: bool = False,
                  tv: bool = False, restart_tv: bool = True, progress=None) -> Passes:
    """The passes over the frames that every filter makes, around its own predict and update.

    For each pass ``begin_pass(PassStart) -> z`` sets the filter up and returns its state vector
    (the moduli, in the filter's parametrisation, last: ``z[-Ne:]``); for each frame k of ``frames``
    ``update(k, z, pass_index) -> z`` predicts and updates, raising ``Diverged`` when it cannot. After each
    update this counts a non-positive modulus (``count_negative``), projects the moduli onto
    ``bounds`` (lo, hi) where given, stops on a non-finite estimate (frame ``k + frame_label`` in the
    message), records ``modulus(z[-Ne:])`` in kPa and reports progress. With the TV prior (``tv``)
    the passes are IRLS: with ``restart_tv`` each restarts at theta0 with the TV weights of the
    latest estimate; with the fixed graph of a refitted TV partition (``prior.edge_weights``) they are
    not, and ``FIXED_GRAPH_PASSES`` passes each start at the previous one's estimate. A divergence
    ends all passes, with ``diverged`` and ``reason`` in ``diagnostics``.
    """
    ne = problem.n_elements
    fixed_graph = tv and prior.edge_weights is not None  # a refitted partition's graph: nothing to reweight
    tv = tv and not fixed_graph
    passes = settings.passes or (TV_PASSES if tv else FIXED_GRAPH_PASSES if fixed_graph else default_passes)
    theta = np.full(ne, float(settings.theta0))
    history, z = [], None
    for p in range(passes):
        start = np.full(ne, float(settings.theta0)) if tv and restart_tv else theta
        first_reference = prior.estimate if p == 0 and prior.estimate is not None else theta
        last = PassStart(p, start, (theta if p else prior.estimate) if tv else None, first_reference)
        z = begin_pass(last)
        for k in frames:
            try:
                z = update(k, z, p)
            except Diverged as error:
                diagnostics.update(diverged=True, reason=str(error))
                break
            if count_negative:
                diagnostics["negative_updates"] += int(z[-ne:].min() <= 0)
            if bounds is not None:
                z[-ne:] = np.clip(z[-ne:], *bounds)
            reason = check_estimate(z, k + frame_label, p)
            if reason:
                diagnostics.update(diverged=True, reason=reason)
                break
            history.append(modulus(z[-ne:]))
            if progress is not None:
                progress(len(history), passes * len(frames))
        if diagnostics["diverged"]:
            break
        theta = modulus(z[-ne:])
    return Passes(history, last, z)
