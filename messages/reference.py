"""The message reference (``docs/messages.md``), generated from the checked-in JSON Schemas.

One section per message kind: what it is, the key expressions it travels on (read
from the transport table of ``messages/WIRE.md``), every field with its wire type,
constraints and description (units in brackets, from the schema), and the
example of ``messages.examples`` in the JSON data model. The schemas
(``messages/schemas/<kind>.json``) are the source; this file only lays them out, so
the reference cannot drift from the contract while ``--check`` passes in the tests.

Command line::

    python -m messages.reference --write docs/messages.md   # regenerate
    python -m messages.reference --check docs/messages.md   # exit 1 when stale
"""

from __future__ import annotations

import argparse
import json
import re
import sys
from pathlib import Path

from messages.codec import encode, to_json_model
from messages.examples import EXAMPLES
from messages.schema import SCHEMA_DIR

#: The wire contract whose transport table says where each kind travels.
WIRE_MD = Path(__file__).resolve().parent / "WIRE.md"
#: Default output, relative to the repository root.
DEFAULT_OUT = Path(__file__).resolve().parents[1] / "docs" / "messages.md"
#: Header fields every message carries (described once, listed in every table).
HEADER_FIELDS = ("kind", "v", "run_id", "publisher", "seq", "stamp_ns")

_ROW = re.compile(r"^\|\s*`(?P<key>[^`]+)`\s*\|(?P<payload>[^|]*)\|(?P<by>[^|]*)\|\s*$")


def load_schemas(directory: Path = SCHEMA_DIR) -> dict[str, dict]:
    """Every schema file of ``directory`` by its ``x-gravnav-kind``, in file-name order."""
    out = {}
    for path in sorted(Path(directory).glob("*.json")):
        schema = json.loads(path.read_text(encoding="utf-8"))
        out[schema.get("x-gravnav-kind", path.stem)] = schema
    return out


def transport(wire_md: Path = WIRE_MD) -> dict[str, list[tuple[str, str, str]]]:
    """``kind -> [(key expression, how, by)]`` from the transport table of WIRE.md."""
    routes: dict[str, list[tuple[str, str, str]]] = {}
    if not Path(wire_md).is_file():
        return routes
    for line in Path(wire_md).read_text(encoding="utf-8").splitlines():
        m = _ROW.match(line.strip())
        if not m or not m["key"].startswith("gravnav/"):
            continue
        payload = m["payload"].strip()
        for kind in re.findall(r"`([a-z_]+)`", payload):
            routes.setdefault(kind, []).append((m["key"], payload, m["by"].strip()))
    return routes


def _array_type(p: dict) -> str:
    dtype = p["properties"]["dtype"].get("const", "?")
    dims = []
    for d in p["properties"]["shape"].get("prefixItems", []):
        dims.append(str(d["const"]) if "const" in d else d.get("description", "n"))
    return f"array {dtype} [{', '.join(dims)}]"


def type_text(p: dict) -> str:
    """A short human name of a property schema's wire type."""
    if "const" in p:
        return f"const `{json.dumps(p['const'])}`"
    if "anyOf" in p:
        parts = [type_text(q) for q in p["anyOf"]]
        return " or ".join(parts)
    if p.get("x-msgpack-ext") == 1:
        return _array_type(p)
    t = p.get("type")
    if t == "object":
        extra = p.get("additionalProperties", {})
        vals = extra.get("type", "any") if isinstance(extra, dict) else "any"
        vals = " / ".join(vals) if isinstance(vals, list) else vals
        return f"map str → {vals}"
    if t == "array":
        items = p.get("items")
        inner = type_text(items) if isinstance(items, dict) else "any"
        n = p.get("minItems") if p.get("minItems") == p.get("maxItems") else None
        return f"array of {inner}" + (f" (length {n})" if n is not None else "")
    if t == "null":
        return "null"
    return str(t)


def constraint_text(p: dict) -> str:
    """Bounds and enumerations of a property schema (empty when none)."""
    out = []
    if "enum" in p:
        out.append("one of " + ", ".join(f"`{v}`" for v in p["enum"]))
    if "minimum" in p:
        out.append(f"≥ {p['minimum']}")
    if "exclusiveMinimum" in p:
        out.append(f"> {p['exclusiveMinimum']}")
    if p.get("type") == "array" and isinstance(p.get("items"), dict):
        inner = constraint_text(p["items"])
        if inner:
            out.append(f"each {inner}")
    if p.get("x-msgpack-ext") == 1:
        for d in p["properties"]["shape"].get("prefixItems", []):
            if "const" not in d and "minimum" in d:
                out.append(f"{d.get('description', 'n')} ≥ {d['minimum']}")
    return "; ".join(out)


def _cell(text: str) -> str:
    return str(text).replace("|", "\\|").replace("\n", " ")


def example_json(kind: str) -> str | None:
    """The example message of ``kind`` in the JSON data model (None when there is none)."""
    msg = EXAMPLES.get(kind)
    if msg is None:
        return None
    return json.dumps(to_json_model(encode(msg)), indent=2, ensure_ascii=False)


def kind_section(kind: str, schema: dict, routes: list[tuple[str, str, str]]) -> list[str]:
    """The Markdown lines of one message kind."""
    lines = [f"## `{kind}` — {schema.get('title', kind)}", "", schema.get("description", ""), ""]
    lines.append(f"Schema: [`messages/schemas/{kind}.json`](../messages/schemas/{kind}.json) "
                 f"(`{schema.get('$id', '')}`, schema version {schema.get('x-gravnav-schema-version', '?')}).")
    lines.append("")
    if routes:
        lines += ["| key expression | as | by |", "|---|---|---|"]
        lines += [f"| `{k}` | {_cell(how)} | {_cell(by)} |" for k, how, by in routes]
    else:
        lines.append("Not published on a key of its own (see `messages/WIRE.md`).")
    lines.append("")
    required = set(schema.get("required", []))
    lines += ["| field | type | constraints | description |", "|---|---|---|---|"]
    for name, p in schema.get("properties", {}).items():
        desc = p.get("description", "")
        if name in HEADER_FIELDS and name != "kind":
            desc = f"(header) {desc}"
        mark = "" if name in required else " (optional)"
        lines.append(f"| `{name}`{mark} | {_cell(type_text(p))} | {_cell(constraint_text(p)) or '–'} | {_cell(desc)} |")
    lines.append("")
    ex = example_json(kind)
    if ex is not None:
        lines += ["Example (`messages.examples`, JSON data model: arrays as `{dtype, shape, data}` with base64 data):",
                  "", "```json", ex, "```", ""]
    return lines


def render(schemas: dict[str, dict] | None = None, routes: dict | None = None) -> str:
    """The whole reference document."""
    schemas = load_schemas() if schemas is None else schemas
    routes = transport() if routes is None else routes
    lines = [
        "# Message reference",
        "",
        "<!-- Generated by `python -m messages.reference --write docs/messages.md` from messages/schemas/*.json;"
        " do not edit by hand. -->",
        "",
        "Every message on the gravnav bus is one msgpack map: `kind`, the schema version `v`, the header "
        "(`run_id`, `publisher`, `seq`, `stamp_ns`) and the payload fields of its kind. Every field is required; "
        "an absent value is `nil`. Arrays are msgpack ext type 1 (`[dtype, shape, data]`). The encoding rules, "
        "strict reading and golden fixtures are in [`messages/WIRE.md`](../messages/WIRE.md); this page lists "
        "each kind's fields as the JSON Schemas in `messages/schemas/` define them. Units are in brackets.",
        "",
        "| kind | message | description |",
        "|---|---|---|",
    ]
    for kind, schema in schemas.items():
        lines.append(f"| [`{kind}`](#{_anchor(kind, schema)}) | {schema.get('title', '')} | "
                     f"{_cell(schema.get('description', ''))} |")
    lines.append("")
    for kind, schema in schemas.items():
        lines += kind_section(kind, schema, routes.get(kind, []))
    return "\n".join(lines).rstrip("\n") + "\n"


def _anchor(kind: str, schema: dict) -> str:
    """The GitHub anchor of a kind's section heading."""
    text = f"{kind} — {schema.get('title', kind)}".lower()
    return re.sub(r"[^a-z0-9 _-]", "", text).replace(" ", "-")


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m messages.reference", description=__doc__.split("\n\n")[0],
                                     epilog="example:\n  python -m messages.reference --write docs/messages.md",
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    group = parser.add_mutually_exclusive_group(required=True)
    group.add_argument("--write", action="store_true", help="regenerate the reference")
    group.add_argument("--check", action="store_true", help="exit 1 if the reference is stale")
    parser.add_argument("path", nargs="?", type=Path, default=DEFAULT_OUT, help=f"the reference file (default {DEFAULT_OUT})")
    args = parser.parse_args(argv)
    text = render()
    if args.write:
        args.path.parent.mkdir(parents=True, exist_ok=True)
        args.path.write_text(text, encoding="utf-8")
        print(args.path)
        return 0
    current = args.path.read_text(encoding="utf-8") if args.path.is_file() else None
    if current != text:
        print(f"stale: {args.path} (run python -m messages.reference --write {args.path})", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
