"""Argument and field checks shared by every layer, each raising with the owner, name and value.

Two families, with the messages their callers have always given:

- ``check_*`` validate a config field or an argument as it is (a strict int, a finite float, a
  real bool) and raise ``"<owner>: expected <name> ..."``;
- ``as_*`` convert a public argument to its Python type (numpy integers and 0-d integer tensors
  are ints; numpy bools are bools) or raise TypeError.

This module imports nothing of graphfit, so that the operators, the network, the data layer and
everything above them can use it.
"""

import math
import operator
from collections.abc import Callable, Sequence
from typing import Any

import numpy as np

__all__ = [
    "as_bool",
    "as_int",
    "check_at_least",
    "check_bool",
    "check_finite_rows",
    "checked_points",
    "check_float",
    "check_int",
    "check_sweep",
]


def check_bool(owner: str, name: str, value: Any) -> None:
    """Raises TypeError unless ``value`` is a real bool (not 0/1, not a string)."""
    if not isinstance(value, bool):
        raise TypeError(f"{owner}: expected {name} to be a bool, got {value!r}")


def check_int(owner: str, name: str, value: Any, minimum: int) -> None:
    """Raises TypeError unless ``value`` is an int (bool excluded), ValueError if < minimum."""
    if isinstance(value, bool) or not isinstance(value, int):
        raise TypeError(f"{owner}: expected {name} to be an int, got {value!r}")
    if value < minimum:
        raise ValueError(f"{owner}: expected {name} >= {minimum}, got {name}={value}")


def check_float(
    owner: str,
    name: str,
    value: Any,
    *,
    positive: bool,
    below: float | None = None,
    at_most: float | None = None,
) -> None:
    """Raises TypeError unless ``value`` is a real number, ValueError unless it is finite, > 0
    (``positive``) or >= 0, and, where given, < ``below`` or <= ``at_most`` (one of them at
    most); the message gives the whole range, e.g.
    ``"expected a finite decay in [0, 1), got decay=1.5"``."""
    if below is not None and at_most is not None:
        raise TypeError(f"check_float: expected below or at_most, got both ({below}, {at_most})")
    if isinstance(value, bool) or not isinstance(value, int | float):
        raise TypeError(f"{owner}: expected {name} to be a number, got {value!r}")
    in_range = math.isfinite(value) and (value > 0 if positive else value >= 0)
    lower = "(0" if positive else "[0"
    if below is not None:
        in_range = in_range and value < below
        relation = f"in {lower}, {below:g})"
    elif at_most is not None:
        in_range = in_range and value <= at_most
        relation = f"in {lower}, {at_most:g}]"
    else:
        relation = "> 0" if positive else ">= 0"
    if not in_range:
        raise ValueError(f"{owner}: expected a finite {name} {relation}, got {name}={value}")


def check_at_least(owner: str, name: str, value: int, minimum: int) -> None:
    """Raises ValueError if the int ``value`` (already converted, see :func:`as_int`) is below
    ``minimum``."""
    if value < minimum:
        raise ValueError(f"{owner}: expected {name} >= {minimum}, got {value}")


def check_finite_rows(owner: str, name: str, array: np.ndarray) -> None:
    """Raises ValueError naming the first row of the 2-D numpy ``array`` that holds a NaN or an
    infinity, e.g. ``"<owner>: expected finite points, got [0.0, nan, 1.0] at row 3"``.

    Args:
        owner: the public function or class the message starts with.
        name: what the rows are, as the message names them (``"points"``, ``"vertices"``).
        array: (N, C) numeric array, its shape already checked.
    """
    finite = np.isfinite(array).all(axis=1)
    if not finite.all():
        row = int(np.flatnonzero(~finite)[0])
        raise ValueError(f"{owner}: expected finite {name}, got {array[row].tolist()} at row {row}")


def checked_points(owner: str, points: Any, dtype: type = np.float64) -> np.ndarray:
    """``points`` as an (N, 3) array of ``dtype`` with N >= 1 and finite rows, or a ValueError
    starting with ``owner`` that gives the shape or the first non-finite row."""
    points = np.asarray(points, dtype=dtype)
    if points.ndim != 2 or points.shape[1] != 3 or len(points) == 0:
        raise ValueError(
            f"{owner}: expected points of shape (N, 3) with N >= 1, got {points.shape}"
        )
    check_finite_rows(owner, "points", points)
    return points


def as_int(value: Any, name: str, owner: str) -> int:
    """``value`` as a Python int: ints, numpy integers and 0-d integer tensors, never bools or
    floats. Raises TypeError naming ``name`` and the value otherwise."""
    if not isinstance(value, bool | np.bool_):
        try:
            return operator.index(value)
        except TypeError:
            pass
    raise TypeError(f"{owner}: expected {name} as an int, got {value!r}")


def as_bool(value: Any, name: str, owner: str) -> bool:
    """``value`` as a Python bool (bools and numpy bools only). Raises TypeError otherwise."""
    if not isinstance(value, bool | np.bool_):
        raise TypeError(f"{owner}: expected {name} as a bool (True or False), got {value!r}")
    return bool(value)


def check_sweep(
    ks: Sequence[int], methods: Sequence[str], min_neighbors: Callable[[str], int]
) -> tuple[tuple[int, ...], tuple[str, ...]]:
    """Validated (sorted ks, methods) of a sweep of estimators over neighbourhood sizes.

    Args:
        ks: distinct ints, each at least ``min_neighbors(method)`` for every method.
        methods: distinct method names.
        min_neighbors: the smallest k of a method; raises ValueError for an unknown one.

    Raises:
        TypeError, ValueError: naming the bad value.
    """
    if isinstance(methods, str):
        raise TypeError(f"expected methods to be a sequence of names, got the string {methods!r}")
    methods = tuple(methods)
    if not methods:
        raise ValueError("expected at least one method, got none")
    if len(set(methods)) != len(methods):
        raise ValueError(f"expected distinct methods, got {methods}")
    if isinstance(ks, int):
        raise TypeError(f"expected ks to be a sequence of ints, got the int {ks!r}")
    ks = tuple(ks)
    if not ks:
        raise ValueError("expected at least one k, got none")
    if any(isinstance(k, bool) or not isinstance(k, int | np.integer) for k in ks):
        raise TypeError(f"expected ks to be ints, got {ks}")
    ks = tuple(int(k) for k in ks)
    if len(set(ks)) != len(ks):
        raise ValueError(f"expected distinct ks, got {ks}")
    smallest = min(ks)
    for method in methods:
        minimum = min_neighbors(method)
        if smallest < minimum:
            raise ValueError(f"method {method!r} needs k >= {minimum}, got k={smallest}")
    return tuple(sorted(ks)), methods
