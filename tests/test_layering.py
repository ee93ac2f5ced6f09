"""Library purity: gravnav imports no zenoh, msgpack, messages or services (ARCHITECTURE.md)."""

import ast
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
FORBIDDEN_IN_LIBRARY = {"zenoh", "msgpack", "mcap", "messages", "services"}


def imported_top_levels(path: Path) -> set[str]:
    tree = ast.parse(path.read_text(), filename=str(path))
    names = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            names |= {a.name.split(".")[0] for a in node.names}
        elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            names.add(node.module.split(".")[0])
    return names


def test_library_imports_no_bus_code():
    files = sorted((ROOT / "gravnav").rglob("*.py"))
    assert len(files) > 5
    offenders = {str(f.relative_to(ROOT)): sorted(imported_top_levels(f) & FORBIDDEN_IN_LIBRARY) for f in files}
    assert {k: v for k, v in offenders.items() if v} == {}


def test_messages_depend_on_nothing_of_ours():
    for f in sorted((ROOT / "messages").rglob("*.py")):
        assert not imported_top_levels(f) & {"gravnav", "services"}, f


def test_nothing_imports_the_cli():
    for pkg in ("gravnav", "messages", "services"):
        for f in sorted((ROOT / pkg).rglob("*.py")):
            if f.name == "cli.py":
                continue
            src = f.read_text()
            assert "services.cli" not in src and "from services import cli" not in src, f
