"""The arm model the loop runs, as a value built from the scenario: the paper's closed forms or an n-link chain.

The loop (:func:`robustrack.loop.closed_loop.step`), the controller and the
sensors call an :class:`ArmModel`'s methods, never a module's 2-link
functions, so the arm is data: :class:`TwoLink` is the paper's arm in the
closed forms of :mod:`robustrack.model.two_link` (eqs. 17-25: the reference, bit for bit
the numbers of every earlier release), :class:`Chain` the planar chain of
:mod:`robustrack.model.chain` for any n whose task Jacobian is square: 2 links with
the end-effector position (x, y) as the task (equal to the closed forms to
1e-13, tests/test_chain.py, and in the loop to 1e-9, tests/test_three_link.py),
3 links with the pose (x, y, theta).

Every method is batch-first in the array namespace of its inputs. The
parameters arrive as the model's parameter vector split in two
(:class:`~robustrack.model.layout.StateLayout`): ``beta`` (..., 2n - 1) the
dynamics' base parameters [kg m^2] and ``lengths`` (..., n) [m]. For n >= 3
the dynamics depend on the ratios of the lengths too (docs/arm_model.md), so
:meth:`rk4_step` takes both. ``q``, ``w``, ``u`` (..., n) [rad], [rad/s], [N m];
the task output (..., n_task): [m] for x, y and [rad] for theta.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Literal

from robustrack.core.primitives import rk4, sincos, stack
from robustrack.core.xp import namespace
from robustrack.model import chain
from robustrack.model import two_link as arm

__all__ = ["ELBOW", "ORIENTATION", "POSITION", "ArmModel", "Chain", "TwoLink", "from_form"]

Array = Any

#: Task-space components: the end effector's position (x, y) [m], and a pose's orientation theta [rad].
POSITION = slice(0, 2)
ORIENTATION = slice(2, 3)
#: The elbow, q2, in q: its sine is the singularity of every square task Jacobian here.
ELBOW = 1


@dataclass(frozen=True)
class ArmModel:
    """What the loop needs of an arm: sizes, parameter names, dynamics and task-space kinematics.

    ``n`` joints; ``task`` ``"position"`` (x, y) or ``"pose"`` (x, y, theta; chain.py calls it phi), with
    ``n_task == n`` (a square Jacobian: the feedback linearisation inverts it). Subclasses implement the maths.
    """

    n: int
    task: Literal["position", "pose"]

    @property
    def n_task(self) -> int:
        return 2 if self.task == "position" else 3

    @property
    def dynamics_names(self) -> tuple[str, ...]:
        """Names of the base parameters ``beta``, in order."""
        return chain.base_parameter_names(self.n)

    @property
    def length_names(self) -> tuple[str, ...]:
        return chain.length_names(self.n)

    @property
    def param_names(self) -> tuple[str, ...]:
        """The model's parameter vector: base parameters, then lengths."""
        return (*self.dynamics_names, *self.length_names)

    def singularity(self, q: Array, lengths: Array) -> Array:
        """``|det J| / (L1 L2) = |sin q2|`` (...,) [-]: 0 where the task Jacobian is singular.

        For the 2-link position task and the 3-link pose task alike ``det J = L1 L2 sin q2``
        (the pose's last row, all ones, removes the third link): the elbow.
        """
        return namespace(q).abs(sincos(q[..., ELBOW])[0])

    def position(self, q: Array, lengths: Array) -> Array:
        """End-effector position (x, y) (..., 2) [m]."""
        return self.forward_kinematics(q, lengths)[..., POSITION]


@dataclass(frozen=True)
class TwoLink(ArmModel):
    """The paper's 2-link arm in closed form (:mod:`robustrack.model.two_link`): ``beta = [a, b, d]`` (eq. 18)."""

    n: int = 2
    task: Literal["position", "pose"] = "position"

    @property
    def dynamics_names(self) -> tuple[str, ...]:
        return ("a", "b", "d")

    def rk4_step(self, x: Array, u: Array, beta: Array, lengths: Array, dt: float, substeps: int = 1) -> Array:
        """The plant state ``[q, w]`` (..., 4) after ``dt`` [s] under torque ``u`` held constant."""
        return arm.rk4_step(x, u, beta, dt, substeps)

    def base_parameters(self, masses: Array, lengths: Array, com: Array, inertias: Array) -> Array:
        """``[a, b, d]`` (..., 3) [kg m^2] from the links' physical parameters, each (..., 2): eq. (18)."""
        m, r, i, L = masses, com, inertias, lengths
        a, b, d = arm.abd_from_physical(L[..., 0], r[..., 0], r[..., 1], m[..., 0], m[..., 1], i[..., 0], i[..., 1])
        return stack([a, b, d], axis=-1)

    def forward_kinematics(self, q: Array, lengths: Array) -> Array:
        return arm.forward_kinematics(q, lengths)

    def position(self, q: Array, lengths: Array) -> Array:
        return arm.forward_kinematics(q, lengths)

    def jacobian(self, q: Array, lengths: Array) -> Array:
        return arm.jacobian(q, lengths)

    def jdot_w(self, q: Array, w: Array, lengths: Array) -> Array:
        return arm.jdot_w(q, w, lengths)

    def mass_matrix(self, q: Array, beta: Array, lengths: Array) -> Array:
        return arm.mass_matrix(q, beta)

    def coriolis(self, q: Array, w: Array, beta: Array, lengths: Array) -> Array:
        return arm.coriolis(q, w, beta)


@dataclass(frozen=True)
class Chain(ArmModel):
    """A planar chain of ``n`` links (:mod:`robustrack.model.chain`): ``beta = [a1, b2, a2, ..., bn, an]``."""

    def __post_init__(self) -> None:
        if self.n != self.n_task:
            raise ValueError(
                f"a {self.n}-link arm with the {self.task} task ({self.n_task} outputs) has a non-square Jacobian; "
                "robustrack's feedback linearisation needs 2 links with 'position' or 3 with 'pose'"
            )

    def rk4_step(self, x: Array, u: Array, beta: Array, lengths: Array, dt: float, substeps: int = 1) -> Array:
        n = self.n

        def deriv(s: Array) -> Array:
            q, w = s[..., :n], s[..., n:]
            dw = chain.forward_dynamics(q, w, u, beta, lengths)
            return stack([*(w[..., k] for k in range(n)), *(dw[..., k] for k in range(n))], axis=-1)

        return rk4(deriv, x, dt, substeps)

    def base_parameters(self, masses: Array, lengths: Array, com: Array, inertias: Array) -> Array:
        """``beta`` (..., 2n - 1) [kg m^2] from the links' physical parameters, each (..., n) (docs/arm_model.md)."""
        return chain.base_parameters(masses, lengths, com, inertias)

    def forward_kinematics(self, q: Array, lengths: Array) -> Array:
        return chain.forward_kinematics(q, lengths, self.task)

    def jacobian(self, q: Array, lengths: Array) -> Array:
        return chain.jacobian(q, lengths, self.task)

    def jdot_w(self, q: Array, w: Array, lengths: Array) -> Array:
        return chain.jdot_w(q, w, lengths, self.task)

    def mass_matrix(self, q: Array, beta: Array, lengths: Array) -> Array:
        return chain.mass_matrix(q, beta, lengths)

    def coriolis(self, q: Array, w: Array, beta: Array, lengths: Array) -> Array:
        return chain.coriolis(q, w, beta, lengths)


def from_form(form: str, n: int) -> ArmModel:
    """The arm model of a description's ``form`` and its ``n`` links: the paper's closed forms (``"paper"``), or
    the chain (``"chain"``; 3 links track the pose task)."""
    return TwoLink() if form == "paper" else Chain(n, "position" if n == 2 else "pose")
