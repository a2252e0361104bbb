"""What the recursive identifiers (EKF, NPFSI) share: their passes, the model's transition with its
Jacobian blocks, the motion their regressor is evaluated on, and the existence failure's message."""
from __future__ import annotations

import numpy as np

from elastomap.stages.identify.bridge import NewmarkBridge, model_motion
from elastomap.stages.identify.modal import modal_transition
from elastomap.stages.identify.problem import IdentificationProblem

DEFAULT_PASSES = 1  # the paper's single pass over the frames
# IRLS passes of the TV prior (measured before the first pass took the LS estimate's edge weights:
# the third pass then still halved the region RMSE)
TV_PASSES = 3



def existence_failure(frame: int, pass_index: int) -> str:
    """The diagnostics' reason when the existence condition fails at ``frame`` of pass ``pass_index`` (from 0)."""
    return (f"H-infinity existence condition Sigma > 0 failed at frame {frame} of pass {pass_index + 1}: "
            "raise gamma or lower error_weight")



def transition(problem: IdentificationProblem, k: int, z: np.ndarray, substeps: int, motion=None):
    """Mean and Jacobian blocks of the Newmark prediction from frame k: (x^-, Jx, Jt), in the
    model's modal coordinates (``modal``; the plain tangent sweep is ``dense_reference.ekf_transition``).
    ``motion`` (U, V) (n_frames, nf): Jt on its frame k instead of the state's (``regressor_motion``)."""
    nf = problem.n_free
    regressor = None if motion is None else (motion[0][k], motion[1][k])
    return modal_transition(NewmarkBridge(problem, z[2 * nf :], substeps), k, z[:nf], z[nf : 2 * nf], regressor)



def regressor_motion(problem: IdentificationProblem, settings, x0: np.ndarray, reference: np.ndarray):
    """The motion the filters' Jt is evaluated on (``IdentifierSettings.regressor_motion``): None for
    the filter's own state, else the model's noise-free motion at ``reference`` (Ne,) kPa from x0."""
    if settings.regressor_motion != "model":
        return None
    return model_motion(problem, reference, x0, settings.substeps)

