"""Scalar and vector types of the scene document and the models' common base."""

from __future__ import annotations

import math
from typing import Annotated, Any

from pydantic import BaseModel, BeforeValidator, ConfigDict, Field, Strict
from pydantic_core import PydanticCustomError

PARALLEL_EPS = 1e-12
"""Two directions count as parallel, a triangle as degenerate, when
|a × b| <= PARALLEL_EPS · |a| |b|."""

# ---------------------------------------------------------------------------
# Scalar and vector types

Real = Annotated[float, Strict(), Field(allow_inf_nan=False)]
"""A finite JSON number (ints accepted, strings and booleans refused)."""


def whole_number(v: Any) -> Any:
    """An integral float (``64.0``, ``6.4e1``) as its int, anything else unchanged.

    JSON has one number type and JSON Schema's ``integer`` is any number whose
    fractional part is zero, so a writer that prints ``64.0`` means 64. What is left
    unchanged (``64.5``, ``true``, ``"64"``, NaN, Infinity) the strict int check refuses.
    """
    if isinstance(v, float) and v.is_integer():  # is_integer() is False for NaN and ±inf
        return int(v)
    return v


def integer(**bounds: Any) -> Any:
    """A whole JSON number within ``bounds`` (pydantic ``Field`` arguments: ``ge=1``):
    ``64`` and ``64.0`` are 64; ``1.5``, ``"2"`` and ``true`` are refused.

    The bounds sit inside the conversion: put outside it (``Annotated[Int, Field(ge=1)]``)
    they still validate, but the JSON schema shows them as ``ge`` instead of ``minimum``.
    """
    return Annotated[int, Strict(), Field(**bounds), BeforeValidator(whole_number)]


Int = integer()
"""A whole JSON number, unbounded (see :func:`integer`)."""


def exactly(n: int, what: str):
    """Refuse anything but a list of exactly ``n`` items, with one error at the list itself."""

    def check(v: Any) -> Any:
        # Any sized sequence (a list from JSON; a tuple or numpy array from Python code).
        sized = hasattr(v, "__len__") and not isinstance(v, (str, bytes, dict))
        if not sized or len(v) != n:
            got = f"{len(v)} items" if sized else json_type(v)
            raise PydanticCustomError("length", f"must be {what}, got {got}")
        return v

    return BeforeValidator(check)


def triple(what: str):
    """A list of exactly 3 ``what``."""
    return exactly(3, f"a list of 3 {what}")


def json_type(v: Any) -> str:
    if v is None:
        return "null"
    if isinstance(v, bool):
        return "a boolean"
    if isinstance(v, (int, float)):
        return "a number"
    if isinstance(v, str):
        return "a string"
    if isinstance(v, dict):
        return "an object"
    return type(v).__name__


Vec3 = Annotated[tuple[Real, Real, Real], triple("numbers")]
_Channel = Annotated[Real, Field(ge=0)]
RGB = Annotated[tuple[_Channel, _Channel, _Channel], triple("numbers (r, g, b)")]
Name = Annotated[str, Strict(), Field(min_length=1, max_length=64, pattern=r"^[A-Za-z0-9_.\-]+$")]


def norm(v: tuple[float, float, float]) -> float:
    return math.sqrt(v[0] * v[0] + v[1] * v[1] + v[2] * v[2])


def sub(a, b) -> tuple[float, float, float]:
    return (a[0] - b[0], a[1] - b[1], a[2] - b[2])


def cross(a, b) -> tuple[float, float, float]:
    return (a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0])


class Model(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True, allow_inf_nan=False)
