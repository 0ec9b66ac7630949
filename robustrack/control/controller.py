"""The controller interface the loop calls, with the paper's feedback-linearising law behind it.

A controller is a frozen record of its constants and a pure step: from its own
state (a dict of arrays the loop carries between steps and records as used),
the reference and the estimate, the torque, a singularity flag, the
estimated task-space output and its next state. The loop
(:func:`robustrack.loop.closed_loop.step`) never looks inside the state.

Adding a controller: a class with ``state_keys``, :meth:`initial_state` and :meth:`step`, its
line in :data:`KINDS`, and its name among ``controller.kind``'s choices (robustrack.config.scenario);
the loop builds it by kind (:func:`from_kind`, called by :func:`robustrack.loop.closed_loop.controller`).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from robustrack.model import control_law as control
from robustrack.model.arm import ArmModel, TwoLink

__all__ = ["KINDS", "FeedbackLinearising", "from_kind"]

_PAPER_ARM = TwoLink()

Array = Any


@dataclass(frozen=True)
class FeedbackLinearising:
    """``u = M^ J^^-1 (z_ref'' - J^' w^ - K x^_e) + f^`` with the integral error ``e`` as its state (eq. 12-14).

    ``K`` (n_task, 3 n_task), in the namespace of the step's arrays; ``sin_min`` the elbow-singularity guard;
    ``dt`` [s] the step of the integral; ``arm`` the model whose estimated dynamics and kinematics it inverts.
    """

    K: Array
    sin_min: float
    dt: float
    arm: ArmModel = _PAPER_ARM
    #: The carry keys of its state (:meth:`initial_state`), which the loop passes back to :meth:`step`.
    state_keys: tuple[str, ...] = ("e_int",)

    def initial_state(self, trials: int, n_task: int, xp: Any = np) -> dict[str, Array]:
        """The integral error ``e_int`` (T, n_task) [m s], zero before step 0."""
        return {"e_int": xp.asarray(np.zeros((trials, n_task)))}

    def step(
        self,
        state: dict[str, Array],
        z_ref: Array,
        dz_ref: Array,
        ddz_ref: Array,
        q_hat: Array,
        w_hat: Array,
        beta_hat: Array,
        lengths_hat: Array,
    ) -> tuple[Array, Array, Array, dict[str, Array]]:
        """``(u (..., n), singular (...,), z_hat (..., n_task), next state)`` from the reference ``z_ref``,
        ``dz_ref``, ``ddz_ref`` (..., n_task) and the estimate: joint angles and rates (..., n), the model's
        dynamics parameters ``beta_hat`` (..., n_beta; the paper's a, b, d) and lengths (..., n) [m]."""
        e_int = state["e_int"]
        z_hat = self.arm.forward_kinematics(q_hat, lengths_hat)
        x_e = control.error_state(z_ref, dz_ref, z_hat, q_hat, w_hat, lengths_hat, e_int, self.arm)
        u, singular = control.control_law(
            self.K, x_e, ddz_ref, q_hat, w_hat, beta_hat, lengths_hat, self.sin_min, self.arm
        )
        return u, singular, z_hat, {"e_int": control.integrate_error(e_int, z_ref, z_hat, self.dt)}


#: ``controller.kind`` -> the controller class, built as ``cls(K, sin_min, dt, arm)``.
KINDS: dict[str, type[FeedbackLinearising]] = {"feedback_linearising": FeedbackLinearising}


def from_kind(kind: str, K: Array, sin_min: float, dt: float, arm: ArmModel) -> FeedbackLinearising:
    """The controller of ``kind`` (:data:`KINDS`) with gain ``K`` (n_task, 3 n_task), the singularity guard
    ``sin_min`` [-], the step ``dt`` [s] and the arm model it inverts."""
    if kind not in KINDS:
        raise ValueError(f"unknown controller kind {kind!r}: one of {', '.join(KINDS)}")
    return KINDS[kind](K, sin_min, dt, arm)
