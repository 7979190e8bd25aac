"""Whether the scene's JSON Schema and ``parse_scene`` agree on a document.

Shared by the scene tests, the property tests and the API fuzz test. The schema cannot
state every rule; :data:`SCHEMA_SILENT_RULES` matches the messages of those it cannot
(a schema-valid document refused only for them is no disagreement).
"""

from __future__ import annotations

import re
from functools import cache

import jsonschema

from kernels.scene import SceneError, parse_scene, scene_json_schema

# Rules no JSON Schema states: look_at differs from position, up is not parallel to the
# view, a triangle has an area, a transform is invertible and keeps the vertices finite,
# a direction is non-zero, a mesh has one normal per vertex, an index or a material name
# points at something the scene has, the size limits.
SCHEMA_SILENT_RULES = re.compile(
    r"must differ from camera\.position|must not be parallel|triangle is degenerate"
    r"|must be invertible|beyond the float64 range|give one per vertex"
    r"|must be non-zero|is out of range|unknown material|exceeds? the limit"
    # Animation: what a path names, key order, a value of the field's kind, every frame.
    r"|must be ≥ frames\.start|animatable field|does not exist|leading zeros|defines no material"
    r"|animated by animate|sort the keys|, as \S+ is, got|needs frames|^frame \d+: "
    r"|^notify_url: "  # the server's webhook allow-lists (service/api/notify.py)
)


def _ecma_pattern(validator, pattern, instance, schema):
    """``pattern`` as JSON Schema means it (ECMA-262): a final ``$`` matches only at the
    end, where Python's ``re`` also matches before a final newline ("x\\n")."""
    if not isinstance(instance, str):
        return
    python = pattern[:-1] + r"\Z" if pattern.endswith("$") else pattern
    if not re.search(python, instance):
        yield jsonschema.ValidationError(f"{instance!r} does not match {pattern!r}")


@cache
def validator() -> jsonschema.protocols.Validator:
    ecma = jsonschema.validators.extend(jsonschema.Draft202012Validator, {"pattern": _ecma_pattern})
    return ecma(scene_json_schema())


def verdicts(data) -> tuple[bool, list]:
    """(the schema accepts ``data``, the parser's errors: [] when it accepts it)."""
    valid = validator().is_valid(data)
    try:
        parse_scene(data)
    except SceneError as exc:
        return valid, exc.errors
    return valid, []


def schema_only_errors(errors) -> list:
    """The errors among ``errors`` that the schema could have stated."""
    return [e for e in errors if not SCHEMA_SILENT_RULES.search(e.message)]
