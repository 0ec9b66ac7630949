"""The estimator interface the loop calls, with the UKF, the square-root UKF and the EKF behind it.

An estimator is a frozen record of its constants (the unscented weights, whether the first update reuses
the time update's sigma points) and pure functions of its own **state**: a dict of arrays whose keys it
declares (:attr:`Estimator.state_keys`; ``x_hat`` the mean (..., n) is always one, the rest are its own:
the UKF's covariance ``P`` and sigma points ``sig``, the square-root UKF's factor ``S``, the EKF's ``P``).
The loop (:func:`robustrack.loop.closed_loop.step`) carries that state under those keys and never looks
inside it but for the mean: it asks for the covariance's diagonal, the full covariance, or the NEES, and
selects per trial between two states (``xp.where`` on every key). Every function takes and returns
arrays of any namespace, batch-first.

Adding an estimator: a class with these methods and a name in :data:`KINDS`, selected by ``filter.kind``
(the EKF is the worked example: :mod:`robustrack.estimation.ekf` and the :class:`EKF` record here).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, Protocol

from robustrack.core.xp import namespace
from robustrack.estimation import ekf, srukf, ukf

__all__ = ["EKF", "KINDS", "UKF", "Estimator", "ProcessNoise", "SquareRootUKF", "State", "from_kind", "select"]

Array = Any
#: An estimator's state: its own arrays by name, ``x_hat`` (..., n) among them.
State = dict[str, Array]


@dataclass(frozen=True)
class ProcessNoise:
    """The process noise of a time update: its covariance ``Q`` (n, n) and a square root ``root`` (n, n),
    ``Q = root root^T``, in the namespace of the step's arrays. Each filter takes the form it needs (the
    square-root UKF the root, the others Q); the loop computes the root once, not per step."""

    Q: Array
    root: Array


class Estimator(Protocol):
    """What the loop needs of a filter, on the filter's own state."""

    state_keys: tuple[str, ...]

    def initialise(self, x0: Array, P0: Array) -> State:
        """The state before step 0 from the prior mean (..., n) and covariance (..., n, n)."""
        ...

    def predict(
        self, s: State, f: Callable[[Array], Array], noise: ProcessNoise, reuse: Any = None
    ) -> tuple[State, Array]:
        """Time update through ``f`` (maps (..., k, n) points) with the process ``noise``: ``(state, ok)``;
        ``reuse`` is what :meth:`nees_and_factor` returned for ``s`` (None: nothing to reuse)."""
        ...

    def update_selected(self, s: State, y: Array, std: Array, sel: slice) -> tuple[State, Any]:
        """Update with ``y = x[..., sel] + v``, ``v ~ N(0, diag(std^2))``: ``(state, ok or None)``."""
        ...

    def update_unscented(
        self, s: State, h: Callable[[Array], Array], y: Array, std: Array, first: bool
    ) -> tuple[State, Array]:
        """Update with ``y = h(x) + v`` (``first``: no other update before it this step): ``(state, ok)``."""
        ...

    def variances(self, s: State) -> Array:
        """The covariance's diagonal (..., n)."""
        ...

    def covariance(self, s: State) -> Array:
        """The covariance (..., n, n)."""
        ...

    def corrupt(self, s: State, mask: Array) -> State:
        """``s`` made unusable where ``mask`` (..., 1, 1) (fault injection for tests)."""
        ...

    def nees_and_factor(self, err: Array, s: State) -> tuple[Array, Array, Any]:
        """``(NEES (...,), finite (...,), what predict may reuse)``: the NEES of the error ``err`` (..., n)."""
        ...

    def reset(self, s: State, P0: Array) -> State:
        """What a failed trial carries on with, so that it stays factorable: P0, or its last factor."""
        ...


def select(mask: Array, a: State, b: State) -> State:
    """``a`` where ``mask`` (...,) else ``b``, key by key (each array's trailing axes broadcast).

    An entry both states share (the same array object: an update leaves the UKF's ``sig`` as it was) is
    taken as it is: no ``where`` to pay for (an identity of objects, not a test of values; traceable).
    """

    def one(x: Array, y: Array) -> Array:
        if x is y:
            return x
        return namespace(mask, x, y).where(mask[(..., *([None] * (x.ndim - mask.ndim)))], x, y)

    return {k: one(a[k], b[k]) for k in a}


def _diag(xp: Any, scale: Array) -> Array:
    """``diag(scale)`` (..., m, m) of ``scale`` (..., m)."""
    return scale[..., None] * xp.eye(scale.shape[-1], dtype=scale.dtype)


@dataclass(frozen=True)
class UKF:
    """The covariance form (:mod:`robustrack.estimation.ukf`): state ``x_hat``, ``P`` and the time update's
    points ``sig``.

    ``reuse_sigma`` (``filter.update_sigma_points: propagated``, the paper's Table 1): the first update of a
    step takes the time update's sigma points instead of drawing them from the predicted mean and covariance.
    """

    weights: ukf.UKFWeights
    reuse_sigma: bool = False
    state_keys: tuple[str, ...] = ("x_hat", "P", "sig")

    def initialise(self, x0: Array, P0: Array) -> State:
        # The first update comes before any predict: its sigma points are the prior's.
        L, _ = ukf.cholesky(P0)
        return {"x_hat": x0, "P": P0, "sig": ukf.sigma_points(x0, L, self.weights.gamma)}

    def predict(
        self, s: State, f: Callable[[Array], Array], noise: ProcessNoise, reuse: Any = None
    ) -> tuple[State, Array]:
        x, P, sig, ok = ukf.predict(s["x_hat"], s["P"], f, noise.Q, self.weights, chol=reuse)
        return {"x_hat": x, "P": P, "sig": sig}, ok

    def update_selected(self, s: State, y: Array, std: Array, sel: slice) -> tuple[State, Any]:
        # The Joseph form cannot fail; a loss of definiteness shows in the next Cholesky.
        x, P = ukf.selected_update(s["x_hat"], s["P"], y, self.noise(y, std), sel)
        return {**s, "x_hat": x, "P": P}, None

    def update_unscented(
        self, s: State, h: Callable[[Array], Array], y: Array, std: Array, first: bool
    ) -> tuple[State, Array]:
        sig = s["sig"] if self.reuse_sigma and first else None  # the time update's points hold only first
        x, P, ok = ukf.unscented_update(s["x_hat"], s["P"], h, y, self.noise(y, std), self.weights, sig=sig)
        return {**s, "x_hat": x, "P": P}, ok

    def noise(self, y: Array, std: Array) -> Array:
        """A sensor's noise covariance ``diag(std^2)`` (..., m, m)."""
        return _diag(namespace(y, std), std * std)

    def variances(self, s: State) -> Array:
        return namespace(s["P"]).linalg.diagonal(s["P"])

    def covariance(self, s: State) -> Array:
        return s["P"]

    def corrupt(self, s: State, mask: Array) -> State:
        P = s["P"]
        xp = namespace(P)
        return {**s, "P": xp.where(mask, -xp.eye(P.shape[-1], dtype=P.dtype), P)}

    def nees_and_factor(self, err: Array, s: State) -> tuple[Array, Array, Any]:
        # One factor serves the NEES and the time update's sigma points.
        chol = ukf.cholesky(s["P"])
        return ukf.nees_from_factor(err, chol[0]), chol[1], chol

    def reset(self, s: State, P0: Array) -> State:
        return {**s, "P": P0}


@dataclass(frozen=True)
class SquareRootUKF:
    """The square-root form (:mod:`robustrack.estimation.srukf`): state ``x_hat``, the lower Cholesky factor ``S`` of P
    and the time update's points ``sig``."""

    weights: ukf.UKFWeights
    reuse_sigma: bool = False
    state_keys: tuple[str, ...] = ("x_hat", "S", "sig")

    def initialise(self, x0: Array, P0: Array) -> State:
        L, _ = ukf.cholesky(P0)
        return {"x_hat": x0, "S": L, "sig": ukf.sigma_points(x0, L, self.weights.gamma)}

    def predict(
        self, s: State, f: Callable[[Array], Array], noise: ProcessNoise, reuse: Any = None
    ) -> tuple[State, Array]:
        x, S, sig, ok = srukf.predict(s["x_hat"], s["S"], f, noise.root, self.weights)
        return {"x_hat": x, "S": S, "sig": sig}, ok

    def update_selected(self, s: State, y: Array, std: Array, sel: slice) -> tuple[State, Any]:
        x, S, ok = srukf.selected_update(s["x_hat"], s["S"], y, self.noise(y, std), sel)
        return {**s, "x_hat": x, "S": S}, ok

    def update_unscented(
        self, s: State, h: Callable[[Array], Array], y: Array, std: Array, first: bool
    ) -> tuple[State, Array]:
        sig = s["sig"] if self.reuse_sigma and first else None
        x, S, ok = srukf.unscented_update(s["x_hat"], s["S"], h, y, self.noise(y, std), self.weights, sig=sig)
        return {**s, "x_hat": x, "S": S}, ok

    def noise(self, y: Array, std: Array) -> Array:
        """A root of a sensor's noise covariance, ``diag(std)`` (..., m, m)."""
        return _diag(namespace(y, std), std)

    def variances(self, s: State) -> Array:
        # P = S S^T: its diagonal is S's row sums of squares.
        S = s["S"]
        return namespace(S).sum(S * S, axis=-1)

    def covariance(self, s: State) -> Array:
        return srukf.covariance(s["S"])

    def corrupt(self, s: State, mask: Array) -> State:
        S = s["S"]
        return {**s, "S": namespace(S).where(mask, namespace(S).nan, S)}

    def nees_and_factor(self, err: Array, s: State) -> tuple[Array, Array, Any]:
        S = s["S"]
        xp = namespace(S)
        return ukf.nees_from_factor(err, S), xp.all(xp.isfinite(S), axis=(-2, -1)), None

    def reset(self, s: State, P0: Array) -> State:
        return s  # the factor kept


@dataclass(frozen=True)
class EKF(UKF):
    """The extended Kalman filter (:mod:`robustrack.estimation.ekf`), covariance form: state ``x_hat`` and ``P`` only.

    It linearises at the current mean in every update; the unscented weights are not used.
    """

    state_keys: tuple[str, ...] = ("x_hat", "P")

    def initialise(self, x0: Array, P0: Array) -> State:
        return {"x_hat": x0, "P": P0}

    def predict(
        self, s: State, f: Callable[[Array], Array], noise: ProcessNoise, reuse: Any = None
    ) -> tuple[State, Array]:
        ok = (ukf.cholesky(s["P"]) if reuse is None else reuse)[1]
        x, P = ekf.predict(s["x_hat"], s["P"], f, noise.Q)
        return {"x_hat": x, "P": P}, ok

    def update_unscented(
        self, s: State, h: Callable[[Array], Array], y: Array, std: Array, first: bool
    ) -> tuple[State, Array]:
        x, P, ok = ekf.update(s["x_hat"], s["P"], h, y, self.noise(y, std))
        return {"x_hat": x, "P": P}, ok


#: ``filter.kind`` -> estimator class.
KINDS: dict[str, type] = {"ukf": UKF, "srukf": SquareRootUKF, "ekf": EKF}


def from_kind(kind: str, weights: ukf.UKFWeights, reuse_sigma: bool = False) -> Estimator:
    """The estimator ``filter.kind`` names, with the unscented weights ``weights`` (``reuse_sigma``: the UKFs'
    ``filter.update_sigma_points: propagated``)."""
    return KINDS[kind](weights, reuse_sigma)
