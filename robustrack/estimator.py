"""The estimator interface the loop calls, with the UKF, the square-root UKF and the EKF behind it.

An estimator is a frozen record of its constants (the unscented weights) and
pure functions of ``(x, C)``: the mean (..., n) and the filter's own
uncertainty ``C`` (..., n, n), the covariance P (:class:`UKF`) or its lower
Cholesky factor S (:class:`SquareRootUKF`). The loop
(:func:`robustrack.closed_loop.step`) keeps ``C`` in its carry under
:attr:`Estimator.carry_key` and never looks inside it: it asks for the
covariance's diagonal, the full covariance, or the NEES. Every function takes
and returns arrays of any namespace, batch-first.

Adding an estimator: a class with these methods and a name in :data:`KINDS`,
selected by ``filter.kind`` (the EKF is the worked example: :mod:`robustrack.ekf`
and the :class:`EKF` record here).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, Protocol

from robustrack import ekf, srukf, ukf
from robustrack._xp import namespace

__all__ = ["EKF", "KINDS", "UKF", "Estimator", "SquareRootUKF", "from_kind"]

Array = Any


class Estimator(Protocol):
    """What the loop needs of a filter; ``C`` is the estimator's own uncertainty representation."""

    carry_key: str

    def initialise(self, x0: Array, P0: Array) -> tuple[Array, Array, Array]:
        """``(x, C, sigma points)`` from the prior mean (..., n) and covariance (..., n, n)."""
        ...

    def predict(
        self, x: Array, C: Array, f: Callable[[Array], Array], Q: Array, Q_root: Array, chol: Any = None
    ) -> tuple[Array, Array, Array, Array]:
        """Time update through ``f`` with process noise ``Q = Q_root Q_root^T``: ``(x, C, propagated sigma
        points, ok)``; ``chol`` is what :meth:`nees_and_factor` returned for ``C``."""
        ...

    def update_selected(self, x: Array, C: Array, y: Array, std: Array, sel: slice) -> tuple[Array, Array, Any]:
        """Update with ``y = x[..., sel] + v``, ``v ~ N(0, diag(std^2))``: ``(x, C, ok or None)``."""
        ...

    def update_unscented(
        self, x: Array, C: Array, h: Callable[[Array], Array], y: Array, std: Array, sig: Array | None
    ) -> tuple[Array, Array, Array]:
        """Update with ``y = h(x) + v``: ``(x, C, ok)``."""
        ...

    def variances(self, C: Array) -> Array:
        """The covariance's diagonal (..., n)."""
        ...

    def covariance(self, C: Array) -> Array:
        """The covariance (..., n, n)."""
        ...

    def corrupt(self, C: Array, mask: Array) -> Array:
        """``C`` made unusable where ``mask`` (..., 1, 1) (fault injection for tests)."""
        ...

    def nees_and_factor(self, err: Array, C: Array) -> tuple[Array, Array, Any]:
        """``(NEES (...,), finite (...,), state for predict)``: the NEES of ``err`` and what predict may reuse."""
        ...

    def reset(self, C: Array, P0: Array) -> Array:
        """What a failed trial carries on with, so it stays factorable: P0 or its last C."""
        ...


def _diag(xp: Any, scale: Array) -> Array:
    """``diag(scale)`` (..., m, m) of ``scale`` (..., m)."""
    return scale[..., None] * xp.eye(scale.shape[-1], dtype=scale.dtype)


@dataclass(frozen=True)
class UKF:
    """The covariance form (:mod:`robustrack.ukf`): ``C`` is P."""

    weights: ukf.UKFWeights
    carry_key: str = "P"

    def initialise(self, x0: Array, P0: Array) -> tuple[Array, Array, Array]:
        L, _ = ukf.cholesky(P0)
        return x0, P0, ukf.sigma_points(x0, L, self.weights.gamma)

    def predict(
        self, x: Array, C: Array, f: Callable[[Array], Array], Q: Array, Q_root: Array, chol: Any = None
    ) -> tuple[Array, Array, Array, Array]:
        return ukf.predict(x, C, f, Q, self.weights, chol=chol)

    def update_selected(self, x: Array, C: Array, y: Array, std: Array, sel: slice) -> tuple[Array, Array, Any]:
        # The Joseph form cannot fail; a loss of definiteness shows in the next Cholesky.
        xu, Cu = ukf.selected_update(x, C, y, self.noise(x, std), sel)
        return xu, Cu, None

    def update_unscented(
        self, x: Array, C: Array, h: Callable[[Array], Array], y: Array, std: Array, sig: Array | None
    ) -> tuple[Array, Array, Array]:
        return ukf.unscented_update(x, C, h, y, self.noise(x, std), self.weights, sig=sig)

    def noise(self, x: Array, std: Array) -> Array:
        """A sensor's noise covariance ``diag(std^2)`` (..., m, m)."""
        return _diag(namespace(x, std), std * std)

    def variances(self, C: Array) -> Array:
        return namespace(C).linalg.diagonal(C)

    def covariance(self, C: Array) -> Array:
        return C

    def corrupt(self, C: Array, mask: Array) -> Array:
        xp = namespace(C)
        return xp.where(mask, -xp.eye(C.shape[-1], dtype=C.dtype), C)

    def nees_and_factor(self, err: Array, C: Array) -> tuple[Array, Array, Any]:
        # One factor serves the NEES and the time update's sigma points.
        chol = ukf.cholesky(C)
        return ukf.nees_from_factor(err, chol[0]), chol[1], chol

    def reset(self, C: Array, P0: Array) -> Array:
        return P0


@dataclass(frozen=True)
class SquareRootUKF:
    """The square-root form (:mod:`robustrack.srukf`): ``C`` is the lower Cholesky factor S of P."""

    weights: ukf.UKFWeights
    carry_key: str = "S"

    def initialise(self, x0: Array, P0: Array) -> tuple[Array, Array, Array]:
        L, _ = ukf.cholesky(P0)
        return x0, L, ukf.sigma_points(x0, L, self.weights.gamma)

    def predict(
        self, x: Array, C: Array, f: Callable[[Array], Array], Q: Array, Q_root: Array, chol: Any = None
    ) -> tuple[Array, Array, Array, Array]:
        return srukf.predict(x, C, f, Q_root, self.weights)

    def update_selected(self, x: Array, C: Array, y: Array, std: Array, sel: slice) -> tuple[Array, Array, Any]:
        return srukf.selected_update(x, C, y, self.noise(x, std), sel)

    def update_unscented(
        self, x: Array, C: Array, h: Callable[[Array], Array], y: Array, std: Array, sig: Array | None
    ) -> tuple[Array, Array, Array]:
        return srukf.unscented_update(x, C, h, y, self.noise(x, std), self.weights, sig=sig)

    def noise(self, x: Array, std: Array) -> Array:
        """A root of a sensor's noise covariance, ``diag(std)`` (..., m, m)."""
        return _diag(namespace(x, std), std)

    def variances(self, C: Array) -> Array:
        # P = S S^T: its diagonal is S's row sums of squares.
        return namespace(C).sum(C * C, axis=-1)

    def covariance(self, C: Array) -> Array:
        return srukf.covariance(C)

    def corrupt(self, C: Array, mask: Array) -> Array:
        return namespace(C).where(mask, namespace(C).nan, C)

    def nees_and_factor(self, err: Array, C: Array) -> tuple[Array, Array, Any]:
        xp = namespace(C)
        return ukf.nees_from_factor(err, C), xp.all(xp.isfinite(C), axis=(-2, -1)), None

    def reset(self, C: Array, P0: Array) -> Array:
        return C  # the factor kept


@dataclass(frozen=True)
class EKF(UKF):
    """The extended Kalman filter (:mod:`robustrack.ekf`), covariance form: ``C`` is P, as the UKF's.

    Its linearisation points stand where the UKF's sigma points do: the central-difference stencil of the
    state (2n + 1 points) through the same process and measurement functions. The unscented weights are not
    used, and ``sig`` (the time update's points) is not: each update linearises at the current mean.
    """

    def initialise(self, x0: Array, P0: Array) -> tuple[Array, Array, Array]:
        return x0, P0, ekf.stencil(x0, ekf.steps(x0))

    def predict(
        self, x: Array, C: Array, f: Callable[[Array], Array], Q: Array, Q_root: Array, chol: Any = None
    ) -> tuple[Array, Array, Array, Array]:
        ok = (ukf.cholesky(C) if chol is None else chol)[1]
        return (*ekf.predict(x, C, f, Q), ok)

    def update_unscented(
        self, x: Array, C: Array, h: Callable[[Array], Array], y: Array, std: Array, sig: Array | None
    ) -> tuple[Array, Array, Array]:
        return ekf.update(x, C, h, y, self.noise(x, std))


#: ``filter.kind`` -> estimator class.
KINDS: dict[str, type] = {"ukf": UKF, "srukf": SquareRootUKF, "ekf": EKF}


def from_kind(kind: str, weights: ukf.UKFWeights) -> Estimator:
    """The estimator ``filter.kind`` names, with the unscented weights ``weights``."""
    return KINDS[kind](weights)
