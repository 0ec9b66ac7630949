"""A batch of trials stored with the trial axis last, presented to the maths as a batch-first array.

The maths is batch-first: ``(..., n)`` with the batch axes leading. On XLA:CPU
that puts the tiny component axes (2, 4, 9, 19) innermost, so almost nothing
vectorises; the fast layout keeps the trial axis innermost, where every
elementwise operation is a contiguous loop across trials. ``jax.vmap`` with
``in_axes=-1`` does not deliver it (its batching rules for ``concatenate``
and ``dot_general`` move the trial axis to the front).

:class:`TrialsLast` does: it holds ``data`` of shape ``(*shape, T)`` and
behaves as an array of logical shape ``shape``: indexing, arithmetic and the
array-API functions the maths uses (:class:`Namespace`) act on the logical
axes and carry the trial axis along at the end. Arrays without a trial axis
(the reference path, constants, scan inputs shared by all trials) mix with it
by broadcasting, as they would with a batch axis in front. The step functions
run unchanged: ``robustrack.core.xp.namespace`` returns :class:`Namespace` when
an argument is a :class:`TrialsLast`.

Only what the maths uses is implemented; anything else raises instead of
silently doing the wrong thing. It wraps any array-API array (the tests wrap
numpy arrays and compare with the plain batch-first run).
"""

from __future__ import annotations

import operator
from collections.abc import Callable, Sequence
from typing import Any

import array_api_compat

Array = Any

__all__ = ["Namespace", "TrialsLast", "unwrap", "wrap"]


def _axis(axis: int) -> int:
    """A logical axis as a physical one (the trial axis is appended at the end)."""
    return axis - 1 if axis < 0 else axis


class TrialsLast:
    """``data`` (*shape, T) seen as an array of logical shape ``shape`` (see the module docstring)."""

    __slots__ = ("data",)
    # numpy must hand mixed operations to our reflected operators, not make object arrays.
    __array_ufunc__ = None

    def __init__(self, data: Array) -> None:
        self.data = data

    @property
    def shape(self) -> tuple[int, ...]:
        return tuple(self.data.shape[:-1])

    @property
    def ndim(self) -> int:
        return self.data.ndim - 1

    @property
    def dtype(self) -> Any:
        return self.data.dtype

    @property
    def trials(self) -> int:
        return int(self.data.shape[-1])

    def __array_namespace__(self, api_version: str | None = None) -> Namespace:
        return Namespace(array_api_compat.array_namespace(self.data))

    def __getitem__(self, index: Any) -> TrialsLast:
        if not isinstance(index, tuple):
            index = (index,)
        for i in index:
            if not (i is None or i is Ellipsis or isinstance(i, (int, slice))):
                raise TypeError(f"TrialsLast supports basic indexing only, not {type(i).__name__}")
        if Ellipsis not in index:
            index = (*index, Ellipsis)
        return TrialsLast(self.data[(*index, slice(None))])

    def __repr__(self) -> str:
        return f"TrialsLast(shape={self.shape}, trials={self.trials}, dtype={self.dtype})"

    def __bool__(self) -> bool:
        raise TypeError("the truth value of a batch of trials is ambiguous (use where)")

    def __float__(self) -> float:
        raise TypeError("a batch of trials is not a scalar")


def _physical(v: Any) -> Any:
    """An operand as physical data: trial arrays as stored, other arrays broadcast over the trial axis."""
    if isinstance(v, TrialsLast):
        return v.data
    if isinstance(v, (bool, int, float, complex)):
        return v
    return v[..., None]


def _binary(op: Callable[[Any, Any], Any]) -> tuple[Callable[..., TrialsLast], Callable[..., TrialsLast]]:
    def forward(self: TrialsLast, other: Any) -> TrialsLast:
        return TrialsLast(op(self.data, _physical(other)))

    def reflected(self: TrialsLast, other: Any) -> TrialsLast:
        return TrialsLast(op(_physical(other), self.data))

    return forward, reflected


for _name, _op in [
    ("add", operator.add),
    ("sub", operator.sub),
    ("mul", operator.mul),
    ("truediv", operator.truediv),
    ("pow", operator.pow),
    ("mod", operator.mod),
    ("and", operator.and_),
    ("or", operator.or_),
    ("xor", operator.xor),
]:
    _f, _r = _binary(_op)
    setattr(TrialsLast, f"__{_name}__", _f)
    setattr(TrialsLast, f"__r{_name}__", _r)
for _name, _op in [
    ("eq", operator.eq),
    ("ne", operator.ne),
    ("lt", operator.lt),
    ("le", operator.le),
    ("gt", operator.gt),
    ("ge", operator.ge),
]:
    setattr(TrialsLast, f"__{_name}__", _binary(_op)[0])
for _name, _op in [("neg", operator.neg), ("pos", operator.pos), ("abs", operator.abs), ("invert", operator.invert)]:
    setattr(TrialsLast, f"__{_name}__", lambda self, _op=_op: TrialsLast(_op(self.data)))
TrialsLast.__hash__ = None  # type: ignore[assignment]


def _matrices(v: Any, xp: Any) -> Any:
    """Logical matrices (..., r, c) as physical (..., T or 1, r, c): the trial axis a batch axis of a library call."""
    if isinstance(v, TrialsLast):
        return xp.moveaxis(v.data, -1, -3)
    return xp.asarray(v)[..., None, :, :]


def _from_matrices(v: Any, xp: Any) -> TrialsLast:
    return TrialsLast(xp.moveaxis(v, -3, -1))


class _Linalg:
    def __init__(self, xp: Any) -> None:
        self._xp = xp

    def cholesky(self, x: Any) -> Any:
        """The library's batched factorisation (the platform table's 'library' form: robustrack.core.primitives)."""
        if not isinstance(x, TrialsLast):
            return self._xp.linalg.cholesky(x)
        return _from_matrices(self._xp.linalg.cholesky(_matrices(x, self._xp)), self._xp)

    def diagonal(self, x: Any) -> Any:
        if not isinstance(x, TrialsLast):
            return self._xp.linalg.diagonal(x)
        d = x.data
        n = d.shape[-2]
        return TrialsLast(self._xp.stack([d[..., i, i, :] for i in range(n)], axis=-2))


class Namespace:
    """The array-API functions of the maths, on :class:`TrialsLast` arrays mixed with plain ones.

    Creation functions (``asarray``, ``full``, ``eye``...) make plain arrays
    (no trial axis); they broadcast when they meet trial arrays.
    """

    def __init__(self, xp: Any) -> None:
        self._xp = xp
        self.linalg = _Linalg(xp)
        for name in ("bool", "int8", "int64", "float32", "float64", "nan", "inf", "pi", "e"):
            setattr(self, name, getattr(xp, name))

    def __getattr__(self, name: str) -> Any:
        raise AttributeError(f"TrialsLast's namespace does not implement {name!r}")

    # Creation: plain arrays.
    def asarray(self, x: Any, dtype: Any = None) -> Any:
        if isinstance(x, TrialsLast):
            return x if dtype is None else TrialsLast(self._xp.astype(x.data, dtype))
        return self._xp.asarray(x, dtype=dtype)

    def full(self, shape: Sequence[int], fill_value: Any, dtype: Any = None) -> Any:
        return self._xp.full(tuple(shape), fill_value, dtype=dtype)

    def ones(self, shape: Sequence[int], dtype: Any = None) -> Any:
        return self._xp.ones(tuple(shape), dtype=dtype)

    def zeros(self, shape: Sequence[int], dtype: Any = None) -> Any:
        return self._xp.zeros(tuple(shape), dtype=dtype)

    def eye(self, n: int, dtype: Any = None) -> Any:
        return self._xp.eye(n, dtype=dtype)

    # Combination: a trial array among the operands makes the result one.
    def _trials(self, arrays: Sequence[Any]) -> int | None:
        return next((a.trials for a in arrays if isinstance(a, TrialsLast)), None)

    def _full_physical(self, arrays: Sequence[Any], T: int) -> list[Any]:
        out = []
        for a in arrays:
            if isinstance(a, TrialsLast):
                out.append(a.data)
            else:
                a = self._xp.asarray(a)
                out.append(self._xp.broadcast_to(a[..., None], (*a.shape, T)))
        return out

    def stack(self, arrays: Sequence[Any], axis: int = 0) -> Any:
        T = self._trials(arrays)
        if T is None:
            return self._xp.stack(list(arrays), axis=axis)
        return TrialsLast(self._xp.stack(self._full_physical(arrays, T), axis=_axis(axis)))

    def concat(self, arrays: Sequence[Any], axis: int = 0) -> Any:
        T = self._trials(arrays)
        if T is None:
            return self._xp.concat(list(arrays), axis=axis)
        return TrialsLast(self._xp.concat(self._full_physical(arrays, T), axis=_axis(axis)))

    def where(self, condition: Any, x1: Any, x2: Any) -> Any:
        if self._trials([condition, x1, x2]) is None:
            return self._xp.where(condition, x1, x2)
        return TrialsLast(self._xp.where(_physical(condition), _physical(x1), _physical(x2)))

    def broadcast_to(self, x: Any, shape: Sequence[int]) -> Any:
        """``x`` broadcast to the logical ``shape`` (a trial array keeps its trial axis last)."""
        if isinstance(x, TrialsLast):
            return TrialsLast(self._xp.broadcast_to(x.data, (*shape, x.trials)))
        return self._xp.broadcast_to(x, tuple(shape))

    def matrix_transpose(self, x: Any) -> Any:
        if not isinstance(x, TrialsLast):
            return self._xp.matrix_transpose(x)
        return TrialsLast(self._xp.swapaxes(x.data, -2, -3))

    def matmul(self, x1: Any, x2: Any) -> Any:
        """``x1 @ x2`` of matrices (..., m, k) and (..., k, n) as one library call, the trials a batch axis."""
        if self._trials([x1, x2]) is None:
            return self._xp.matmul(x1, x2)
        if x1.ndim < 2 or x2.ndim < 2:
            raise TypeError("TrialsLast's matmul takes matrices (..., m, k), not vectors")
        return _from_matrices(self._xp.matmul(_matrices(x1, self._xp), _matrices(x2, self._xp)), self._xp)

    def _reduce(self, name: str, x: Any, axis: int | tuple[int, ...] | None) -> Any:
        f = getattr(self._xp, name)
        if not isinstance(x, TrialsLast):
            return f(x, axis=axis)
        if axis is None:
            axis = tuple(range(x.ndim))
        phys = tuple(_axis(a) for a in axis) if isinstance(axis, tuple) else _axis(axis)
        return TrialsLast(f(x.data, axis=phys))

    def sum(self, x: Any, axis: int | tuple[int, ...] | None = None) -> Any:
        return self._reduce("sum", x, axis)

    def all(self, x: Any, axis: int | tuple[int, ...] | None = None) -> Any:
        return self._reduce("all", x, axis)

    def any(self, x: Any, axis: int | tuple[int, ...] | None = None) -> Any:
        return self._reduce("any", x, axis)

    def max(self, x: Any, axis: int | tuple[int, ...] | None = None) -> Any:
        return self._reduce("max", x, axis)

    def min(self, x: Any, axis: int | tuple[int, ...] | None = None) -> Any:
        return self._reduce("min", x, axis)


def _elementwise(name: str) -> Callable[[Namespace, Any], Any]:
    def method(self: Namespace, x: Any) -> Any:
        f = getattr(self._xp, name)
        return TrialsLast(f(x.data)) if isinstance(x, TrialsLast) else f(x)

    method.__name__ = name
    return method


for _name in ("sin", "cos", "sqrt", "abs", "isfinite", "round", "floor"):
    setattr(Namespace, _name, _elementwise(_name))


def wrap(batch_first: Array, xp: Any) -> TrialsLast:
    """``(T, ...)`` data as a :class:`TrialsLast` (the trial axis moved last)."""
    return TrialsLast(xp.moveaxis(xp.asarray(batch_first), 0, -1))


def unwrap(x: Any, trials: int, xp: Any) -> Array:
    """A result back to physical trials-last data ``(..., T)``; plain arrays are broadcast over the trials."""
    if isinstance(x, TrialsLast):
        return x.data
    x = xp.asarray(x)
    return xp.broadcast_to(x[..., None], (*x.shape, trials))
