"""The estimated state's layout, derived from the arm's joint count and the scenario.

The filter's state is the joint angles ``q`` (n), the joint rates ``w`` (n),
then a chosen list of named model parameters (the paper's ``a, b, d, L1,
L2``). :class:`StateLayout` gives every user of the state (the loop, the
filters' call sites, metrics, logs, plots, the gain synthesis) its slices,
sizes and names, so none of them writes a literal size or index.

Two vectors are involved: the *state* (..., n_state) and the model's full
*parameter vector* (..., n_model) in :attr:`StateLayout.model_params` order,
which holds the true parameters of a trial (``TrialParams.truth``) and which
the dynamics and kinematics take. A parameter that is not estimated takes its
nominal value (the prior mean) wherever the filter or controller needs it.
``StateLayout()`` and ``robustrack.config.build.layout(Scenario())`` are the
paper's 9 states ``[q1, q2, w1, w2, a, b, d, L1, L2]``, in that order.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from functools import cached_property
from typing import TYPE_CHECKING, Any

import numpy as np

from robustrack.core.xp import namespace

if TYPE_CHECKING:
    from robustrack.model.arm import ArmModel

__all__ = ["DYNAMICS_PARAMS", "LENGTH_PARAMS", "MODEL_PARAMS", "StateLayout"]

Array = Any

#: The 2-link model's parameters (two_link.py): the dynamics' base parameters, then the link lengths.
DYNAMICS_PARAMS = ("a", "b", "d")
LENGTH_PARAMS = ("L1", "L2")
MODEL_PARAMS = (*DYNAMICS_PARAMS, *LENGTH_PARAMS)


def _span(positions: list[int]) -> slice:
    """``positions`` as a slice; they must be consecutive and increasing."""
    if not positions or positions != list(range(positions[0], positions[0] + len(positions))):
        raise ValueError(f"positions {positions} are not one consecutive run")
    return slice(positions[0], positions[-1] + 1)


@dataclass(frozen=True)
class StateLayout:
    """Where each named quantity sits in the estimated state ``[q (n), w (n), params]``.

    ``n_joints`` n; ``params`` the estimated parameters in state order (a
    subset of ``model_params``); ``model_params`` the model's parameter
    vector, with ``dynamics_params`` (the arguments of M, C, the RK4 step)
    and ``length_params`` (those of the kinematics) consecutive in it.
    """

    n_joints: int = 2
    params: tuple[str, ...] = MODEL_PARAMS
    model_params: tuple[str, ...] = MODEL_PARAMS
    dynamics_params: tuple[str, ...] = DYNAMICS_PARAMS
    length_params: tuple[str, ...] = LENGTH_PARAMS

    # Slices, sizes and names are cached_property (computed once per layout: the step reads them every
    # step); a frozen dataclass allows it, the cache living in the instance's __dict__, outside its fields.

    def __post_init__(self) -> None:
        unknown = [p for p in self.params if p not in self.model_params]
        if unknown or len(set(self.params)) != len(self.params):
            raise ValueError(f"estimated parameters {self.params} must be distinct names of {self.model_params}")
        _span([self.model_params.index(p) for p in self.dynamics_params])
        _span([self.model_params.index(p) for p in self.length_params])

    @classmethod
    def for_model(cls, arm: ArmModel, params: Sequence[str]) -> StateLayout:
        """The layout of the arm model ``arm`` (its joints and parameter names) whose filter estimates ``params``."""
        return cls(
            n_joints=arm.n,
            params=tuple(params),
            model_params=arm.param_names,
            dynamics_params=arm.dynamics_names,
            length_params=arm.length_names,
        )

    @classmethod
    def from_names(
        cls, names: tuple[str, ...] | list[str], model_params: tuple[str, ...] | list[str] | None = None
    ) -> StateLayout:
        """The layout whose :attr:`names` are ``names`` (as written in a log), of the model whose parameter
        vector is ``model_params`` (base parameters, then the n lengths); without it, guessed from ``names``
        (the paper's names for 2 joints whose estimated parameters are among them)."""
        n = sum(1 for s in names if s.startswith("q"))
        params = tuple(names[2 * n :])
        if model_params is not None:
            model = tuple(model_params)
            layout = cls(n, params, model, model[:-n], model[-n:])
        elif n == 2 and set(params) <= set(MODEL_PARAMS):
            layout = cls(n_joints=n, params=params)
        else:  # an n-link chain's names (robustrack.model.chain)
            from robustrack.model.chain import base_parameter_names, length_names, parameter_names

            layout = cls(n, params, parameter_names(n), base_parameter_names(n), length_names(n))
        if layout.names != tuple(names):
            raise ValueError(f"state names {list(names)} are not [q1..qn, w1..wn, parameters]")
        return layout

    # --- sizes -------------------------------------------------------------

    @cached_property
    def n_joint_state(self) -> int:
        """Size of the plant's own state [q, w]: 2n."""
        return 2 * self.n_joints

    @cached_property
    def n_params(self) -> int:
        return len(self.params)

    @cached_property
    def n_model(self) -> int:
        """Size of the model's parameter vector (the true parameters of a trial)."""
        return len(self.model_params)

    @cached_property
    def n_state(self) -> int:
        """Size of the estimated state: 2n + the estimated parameters."""
        return self.n_joint_state + self.n_params

    @cached_property
    def n_sigma(self) -> int:
        """Sigma points of the unscented transform of the state: 2 n_state + 1."""
        return 2 * self.n_state + 1

    @cached_property
    def n_task(self) -> int:
        """Task-space outputs (end-effector x, y for the planar 2-link arm)."""
        return self.n_joints

    # --- slices of the state (they also apply to the plant's state [q, w]) ---

    @cached_property
    def q(self) -> slice:
        return slice(0, self.n_joints)

    @cached_property
    def w(self) -> slice:
        return slice(self.n_joints, self.n_joint_state)

    @cached_property
    def joint(self) -> slice:
        """[q, w]: the plant's state, the first 2n states."""
        return slice(0, self.n_joint_state)

    @cached_property
    def p(self) -> slice:
        """The estimated parameters."""
        return slice(self.n_joint_state, self.n_state)

    # --- names and lookups -------------------------------------------------

    @cached_property
    def names(self) -> tuple[str, ...]:
        """State names, e.g. ``('q1', 'q2', 'w1', 'w2', 'a', 'b', 'd', 'L1', 'L2')``."""
        n = range(1, self.n_joints + 1)
        return (*(f"q{i}" for i in n), *(f"w{i}" for i in n), *self.params)

    def index(self, name: str) -> int:
        """Position of state ``name`` (a joint state or an estimated parameter)."""
        return self.names.index(name)

    def estimated(self, name: str) -> bool:
        return name in self.params

    def _model_sel(self) -> list[int]:
        """Positions in the model's parameter vector of the estimated parameters, in state order."""
        return [self.model_params.index(p) for p in self.params]

    @cached_property
    def model_dynamics(self) -> slice:
        """The dynamics' parameters in the model's parameter vector."""
        return _span([self.model_params.index(p) for p in self.dynamics_params])

    @cached_property
    def model_lengths(self) -> slice:
        """The link lengths in the model's parameter vector."""
        return _span([self.model_params.index(p) for p in self.length_params])

    @cached_property
    def estimates_all(self) -> bool:
        """Every model parameter is estimated, in model order (the paper's case: no nominal values needed)."""
        return self.params == self.model_params

    # --- conversions -------------------------------------------------------

    def model_vector(self, x: Array, nominal: Array) -> Array:
        """The model's parameter vector (..., n_model) of states ``x`` (..., n_state).

        Estimated parameters come from ``x``; the others from ``nominal`` (n_model,).
        """
        if self.estimates_all:
            return x[..., self.p]
        xp = namespace(x)
        cols = []
        for j, name in enumerate(self.model_params):
            if self.estimated(name):
                i = self.index(name)
                cols.append(x[..., i : i + 1])
            else:
                cols.append(0.0 * x[..., :1] + xp.asarray(nominal, dtype=x.dtype)[j : j + 1])
        return xp.concat(cols, axis=-1)

    def augment(self, joint: Array, model: Array) -> Array:
        """The state (..., n_state) of plant states ``joint`` (..., 2n) and model parameters ``model`` (..., n_model).

        The paper's layout: ``[joint, model]``.
        """
        xp = namespace(joint, model)
        part = model
        if not self.estimates_all:
            part = xp.concat([model[..., i : i + 1] for i in self._model_sel()], axis=-1)
        return xp.concat([joint, part], axis=-1)

    def select_params(self, full: np.ndarray) -> np.ndarray:
        """The estimated parameters' entries (..., n_params) of a model-ordered ``full`` (..., n_model) (numpy)."""
        return np.asarray(full)[..., self._model_sel()]

    def from_full(self, full: np.ndarray) -> np.ndarray:
        """A state-shaped vector (..., n_state) from ``[joint (2n), every model parameter]`` (numpy).

        The scenario's prior mean and std are written for every model parameter (:meth:`Scenario.prior_mean`).
        """
        full = np.asarray(full)
        return np.concatenate([full[..., self.joint], self.select_params(full[..., self.n_joint_state :])], axis=-1)
