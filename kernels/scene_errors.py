"""Field errors of the scene document: each names the field by its JSON path.

pydantic reports a location tuple (``("objects", 3, "sphere", "radius")``);
:func:`errors_of` turns it into the path of the spec (``objects[3].radius``)
and a message that says what is wrong and what to write instead.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from typing import Any

from pydantic import ValidationError

__all__ = [
    "FieldError",
    "PathError",
    "SceneError",
    "errors_of",
    "format_loc",
    "join_path",
    "message_of",
    "shown",
]


def join_path(path: str, rel: str) -> str:
    """``objects[3]`` + ``faces[0][2]`` or ``[0][2]`` → one JSON path."""
    if not path or not rel:
        return path or rel
    return f"{path}{rel}" if rel.startswith("[") else f"{path}.{rel}"


@dataclass(frozen=True)
class FieldError:
    path: str
    message: str

    def __str__(self) -> str:
        return f"{self.path}: {self.message}" if self.path else self.message


class SceneError(ValueError):
    """A scene document that breaks the contract; ``errors`` names each field."""

    def __init__(self, errors: list[FieldError]):
        self.errors = errors
        super().__init__("; ".join(str(e) for e in errors))


class PathError(ValueError):
    """Raised inside a model validator to name sub-fields relative to the model.

    ``PathError(path, message)`` names one field; ``PathError([(path, message), ...])``
    several, so that every bad field is reported at once.
    """

    def __init__(self, path: str | list[tuple[str, str]], message: str = ""):
        self.items = [(path, message)] if isinstance(path, str) else list(path)
        super().__init__("; ".join(f"{p}: {m}" for p, m in self.items))


_TAGS = {"sphere", "plane", "triangle", "mesh", "point", "directional"}


def format_loc(loc: tuple) -> str:
    out = ""
    prev_int = False
    for part in loc:
        if isinstance(part, int):
            out += f"[{part}]"
            prev_int = True
            continue
        # Drop the discriminator segment pydantic inserts after a list index.
        if prev_int and part in _TAGS:
            prev_int = False
            continue
        prev_int = False
        if part.startswith("function-") or part.endswith("]"):
            continue
        out += f".{part}" if out else part
    return out


_TYPE_MESSAGES = {
    "int_type": "must be a whole number (64 or 64.0; not 64.5, a string or a boolean)",
    "float_type": "must be a number",
    "bool_type": "must be true or false",
    "string_type": "must be a string",
    "list_type": "must be a list",
    "tuple_type": "must be a list",
    "dict_type": "must be an object",
    "model_type": "must be an object",
    "model_attributes_type": "must be an object",
    "finite_number": "must be a finite number (NaN, Infinity and overflows such as 1e999 are refused)",
}


def shown(v: Any) -> str:
    """A short JSON rendering of a bad input for an error message."""
    try:
        text = json.dumps(v, allow_nan=True, default=str)
    except (TypeError, ValueError):
        text = repr(v)
    return text if len(text) <= 40 else text[:37] + "..."


_STRING_RULES = {
    "asset": "must be 'sha256:' and 64 lowercase hex digits, the id POST /v1/assets returns",
    "file": (
        "must be a relative path (at most 255 characters) of letters, digits, _ . - and /: "
        "no leading /, no .. and no part starting with a dot"
    ),
}

_UNION_TAGS = {
    "objects": "'sphere', 'plane', 'triangle' or 'mesh'",
    "lights": "'point' or 'directional'",
}


# pydantic's bound errors: the context key of the bound, and how a person writes it.
_BOUNDS = {
    "greater_than": ("gt", ">"),
    "greater_than_equal": ("ge", "≥"),
    "less_than": ("lt", "<"),
    "less_than_equal": ("le", "≤"),
}


def message_of(err: dict) -> str:
    kind, ctx = err["type"], err.get("ctx") or {}
    if kind in _TYPE_MESSAGES:
        return f"{_TYPE_MESSAGES[kind]}, got {shown(err.get('input'))}"
    if kind == "missing":
        return "is required"
    if kind == "extra_forbidden":
        return "is not a field of the scene document (unknown fields are refused)"
    if kind in _BOUNDS:
        key, sign = _BOUNDS[kind]
        return f"must be {sign} {ctx[key]:g}"
    if kind == "literal_error":
        return f"must be {ctx.get('expected')}"
    if kind in ("union_tag_invalid", "union_tag_not_found"):
        tags = _UNION_TAGS.get(err["loc"][0] if err["loc"] else "", "")
        got = f", got {ctx['tag']!r}" if kind == "union_tag_invalid" and "tag" in ctx else ""
        return f"needs a 'type' field: one of {tags}{got}"
    field = err["loc"][-1] if err["loc"] else None
    if kind in ("string_pattern_mismatch", "string_too_long") and field in _STRING_RULES:
        return _STRING_RULES[field]
    if kind == "string_pattern_mismatch":
        return "a material name is 1 to 64 characters from A-Z a-z 0-9 _ . -"
    if kind in ("string_too_short", "string_too_long"):
        return "a material name is 1 to 64 characters from A-Z a-z 0-9 _ . -"
    if kind in ("too_short", "too_long"):
        most, key = ("least", "min_length") if kind == "too_short" else ("most", "max_length")
        return f"must have at {most} {ctx.get(key)} items"
    if kind == "value_error":
        return str(ctx.get("error", err["msg"]))
    return err["msg"]


def errors_of(exc: ValidationError) -> list[FieldError]:
    errors = []
    for err in exc.errors():
        path = format_loc(err["loc"])
        error = (err.get("ctx") or {}).get("error")
        if isinstance(error, PathError):
            for rel, message in error.items:
                errors.append(FieldError(join_path(path, rel), message))
        else:
            errors.append(FieldError(path, message_of(err)))
    return errors
