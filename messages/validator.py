"""A minimal JSON Schema validator for the subset ``messages/schema.py`` generates.

Keywords: ``type`` (one or a list), ``const``, ``enum``, ``anyOf``, ``properties``,
``required``, ``additionalProperties`` (bool or schema), ``items``, ``prefixItems``,
``minItems``, ``maxItems``, ``minimum``, ``exclusiveMinimum``. Annotations
(``description``, ``title``, ``$id``, ``contentEncoding``, ``x-*``) are ignored; any
other keyword raises ValueError, so the subset cannot grow silently. Python types
stand for JSON ones: dict = object, list = array, str = string, bool = boolean,
int = integer (and number), float = number (NaN and inf included), None = null.
"""

from __future__ import annotations

_ANNOTATIONS = {"$schema", "$id", "title", "description", "contentEncoding"}
_TYPES = {
    "object": lambda v: isinstance(v, dict),
    "array": lambda v: isinstance(v, list),
    "string": lambda v: isinstance(v, str),
    "boolean": lambda v: isinstance(v, bool),
    "integer": lambda v: isinstance(v, int) and not isinstance(v, bool),
    "number": lambda v: isinstance(v, (int, float)) and not isinstance(v, bool),
    "null": lambda v: v is None,
}


def _same(a, b) -> bool:
    return type(a) is type(b) and a == b or (
        isinstance(a, (int, float)) and isinstance(b, (int, float)) and not isinstance(a, bool) and not isinstance(b, bool) and a == b
    )


def errors(instance, schema: dict | bool, path: str = "$") -> list[str]:
    """Every violation of ``schema`` by ``instance``, as ``"<json path>: <reason>"`` strings."""
    if schema is True:
        return []
    if schema is False:
        return [f"{path}: not allowed"]
    out: list[str] = []
    for key in schema:
        if key not in _ANNOTATIONS and not key.startswith("x-") and key not in _CHECKS:
            raise ValueError(f"unsupported JSON Schema keyword {key!r} at {path}")
    for key, check in _CHECKS.items():
        if key in schema:
            out += check(instance, schema[key], schema, path)
    return out


def validate(instance, schema: dict) -> None:
    """Raise ValueError listing the violations when ``instance`` does not satisfy ``schema``."""
    found = errors(instance, schema)
    if found:
        raise ValueError("; ".join(found))


def _type(v, want, schema, path):
    names = [want] if isinstance(want, str) else want
    if any(_TYPES[n](v) for n in names):
        return []
    return [f"{path}: expected {' or '.join(names)}, got {type(v).__name__}"]


def _const(v, want, schema, path):
    return [] if _same(v, want) else [f"{path}: expected {want!r}, got {v!r}"]


def _enum(v, want, schema, path):
    return [] if any(_same(v, w) for w in want) else [f"{path}: {v!r} is not one of {want!r}"]


def _any_of(v, options, schema, path):
    return [] if any(not errors(v, s, path) for s in options) else [f"{path}: matches none of anyOf"]


def _properties(v, props, schema, path):
    if not isinstance(v, dict):
        return []
    return [e for k, s in props.items() if k in v for e in errors(v[k], s, f"{path}.{k}")]


def _required(v, names, schema, path):
    if not isinstance(v, dict):
        return []
    return [f"{path}: missing property {n!r}" for n in names if n not in v]


def _additional(v, extra, schema, path):
    if not isinstance(v, dict):
        return []
    known = schema.get("properties", {})
    return [e for k in v if k not in known for e in errors(v[k], extra, f"{path}.{k}")]


def _items(v, item, schema, path):
    if not isinstance(v, list):
        return []
    start = len(schema.get("prefixItems", ()))
    return [e for i in range(start, len(v)) for e in errors(v[i], item, f"{path}[{i}]")]


def _prefix_items(v, items, schema, path):
    if not isinstance(v, list):
        return []
    return [e for i, (x, s) in enumerate(zip(v, items)) for e in errors(x, s, f"{path}[{i}]")]


def _min_items(v, n, schema, path):
    return [f"{path}: fewer than {n} items"] if isinstance(v, list) and len(v) < n else []


def _max_items(v, n, schema, path):
    return [f"{path}: more than {n} items"] if isinstance(v, list) and len(v) > n else []


def _is_number(v) -> bool:
    return _TYPES["number"](v)


def _minimum(v, m, schema, path):
    return [f"{path}: {v!r} < {m}"] if _is_number(v) and not v >= m else []


def _exclusive_minimum(v, m, schema, path):
    return [f"{path}: {v!r} <= {m}"] if _is_number(v) and not v > m else []


_CHECKS = {
    "type": _type,
    "const": _const,
    "enum": _enum,
    "anyOf": _any_of,
    "properties": _properties,
    "required": _required,
    "additionalProperties": _additional,
    "prefixItems": _prefix_items,
    "items": _items,
    "minItems": _min_items,
    "maxItems": _max_items,
    "minimum": _minimum,
    "exclusiveMinimum": _exclusive_minimum,
}
