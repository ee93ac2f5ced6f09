"""docs/: the message reference is current and complete, the architecture names every process."""

from __future__ import annotations

import json
import re
from pathlib import Path

from messages import reference
from messages.schema import SCHEMA_DIR
from messages.types import MESSAGE_TYPES

ROOT = Path(__file__).resolve().parents[1]
MESSAGES_MD = ROOT / "docs" / "messages.md"


def _sections(text: str) -> dict[str, str]:
    """Body of every ``## `kind` — Title`` section, by kind."""
    parts = re.split(r"^## `([a-z_]+)` — .*$", text, flags=re.M)
    return {parts[i]: parts[i + 1] for i in range(1, len(parts), 2)}


def test_message_reference_is_current():
    assert MESSAGES_MD.read_text(encoding="utf-8") == reference.render(), (
        "docs/messages.md is stale: python -m messages.reference --write docs/messages.md")
    assert reference.main(["--check", str(MESSAGES_MD)]) == 0


def test_check_reports_a_stale_reference(tmp_path, capsys):
    stale = tmp_path / "messages.md"
    stale.write_text(reference.render().replace("Position fix", "Position guess"), encoding="utf-8")
    assert reference.main(["--check", str(stale)]) == 1
    assert "stale" in capsys.readouterr().err
    assert reference.main(["--check", str(tmp_path / "missing.md")]) == 1
    assert reference.main(["--write", str(stale)]) == 0
    capsys.readouterr()
    assert reference.main(["--check", str(stale)]) == 0


def test_every_message_kind_has_a_section_with_every_field():
    sections = _sections(MESSAGES_MD.read_text(encoding="utf-8"))
    assert set(sections) == {cls.KIND for cls in MESSAGE_TYPES}
    for kind, body in sections.items():
        schema = json.loads((SCHEMA_DIR / f"{kind}.json").read_text(encoding="utf-8"))
        for field in schema["properties"]:
            assert re.search(rf"^\| `{field}` \|", body, re.M), (kind, field)
        assert f"messages/schemas/{kind}.json" in body
        assert "```json" in body  # the example in the JSON data model


def test_sections_name_the_keys_they_travel_on():
    sections = _sections(MESSAGES_MD.read_text(encoding="utf-8"))
    assert "`gravnav/<run>/fix/<matcher>`" in sections["fix"]
    assert "`gravnav/<run>/sensor/gravity`" in sections["gravity"]
    assert "`gravnav/map/<map>/tile`" in sections["tile_request"] and "`gravnav/map/<map>/tile`" in sections["error"]
    for kind, body in sections.items():
        assert "| key expression |" in body, kind


def test_index_links_resolve_to_section_anchors():
    text = MESSAGES_MD.read_text(encoding="utf-8")
    headings = re.findall(r"^## (.+)$", text, flags=re.M)
    anchors = {re.sub(r"[^a-z0-9 _-]", "", h.lower()).replace(" ", "-") for h in headings}
    links = re.findall(r"\]\(#([^)]+)\)", text)
    assert len(links) == len(MESSAGE_TYPES) and set(links) <= anchors


def test_architecture_names_every_process_and_the_run_protocol():
    text = (ROOT / "docs" / "architecture.md").read_text(encoding="utf-8")
    for name in ("router", "map", "simulator", "replayer", "matcher", "recorder", "evaluator", "launcher"):
        assert f"| {name} |" in text or f"The {name}" in text, name
    for phrase in ("end_of_stream", "liveliness", "run_info", "streaming equals offline", "results.json",
                   "tests/test_layering.py", "messages.md"):
        assert phrase.lower() in text.lower(), phrase
