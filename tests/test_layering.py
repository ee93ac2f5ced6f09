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


def _module_name(path: Path, root: Path) -> str:
    rel = path.relative_to(root).with_suffix("")
    parts = rel.parts[:-1] if rel.name == "__init__" else rel.parts
    return ".".join(parts)


def _imports_of_ours(path: Path, ours: set[str]) -> set[str]:
    """Modules of ours that ``path`` imports anywhere (top level or inside functions)."""
    tree = ast.parse(path.read_text(), filename=str(path))
    found = set()
    for node in ast.walk(tree):
        names = []
        if isinstance(node, ast.Import):
            names = [a.name for a in node.names]
        elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            names = [node.module] + [f"{node.module}.{a.name}" for a in node.names]
        found |= {n for n in names if n in ours}
    return found


def import_circles(package: str, root: Path = ROOT) -> list[set[str]]:
    """The strongly connected sets (> 1 module) of the import graph of ``package`` (Tarjan)."""
    files = {_module_name(f, root): f for f in sorted((root / package).rglob("*.py"))}
    graph = {m: _imports_of_ours(f, set(files)) - {m} for m, f in files.items()}
    index, low, stack, on, out = {}, {}, [], set(), []

    def visit(v):
        index[v] = low[v] = len(index)
        stack.append(v)
        on.add(v)
        for w in graph[v]:
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            comp = set()
            while True:
                w = stack.pop()
                on.discard(w)
                comp.add(w)
                if w == v:
                    break
            if len(comp) > 1:
                out.append(comp)

    for v in graph:
        if v not in index:
            visit(v)
    return out


def test_no_import_circle_in_the_library_outside_the_matcher_registry():
    circles = import_circles("gravnav")
    # the matcher registry and its built-ins register each other (a plugin pattern of gravnav/matchers)
    assert [c for c in circles if not all(m.startswith("gravnav.matchers") for m in c)] == []
    assert not any({"gravnav.plots", "gravnav.experiment.report"} <= c for c in circles)


def test_the_circle_finder_finds_circles(tmp_path):
    pkg = tmp_path / "pkg"
    pkg.mkdir()
    (pkg / "__init__.py").write_text("")
    (pkg / "a.py").write_text("def f():\n    from pkg.b import g\n")
    (pkg / "b.py").write_text("from pkg import a\n")
    (pkg / "c.py").write_text("import pkg.a\n")
    assert import_circles("pkg", tmp_path) == [{"pkg.a", "pkg.b"}]


def test_no_benchmarks_package_is_installed_nor_imported():
    import tomllib

    from setuptools import find_packages

    cfg = tomllib.loads((ROOT / "pyproject.toml").read_text())["tool"]["setuptools"]["packages"]["find"]
    packages = find_packages(where=str(ROOT), include=cfg["include"], exclude=cfg.get("exclude", ()))
    assert "gravnav" in packages and "services" in packages and "messages" in packages
    assert not [p for p in packages if p.split(".")[0] not in {"gravnav", "messages", "services"}], packages
    for pkg in ("gravnav", "messages", "services"):
        for f in sorted((ROOT / pkg).rglob("*.py")):
            assert "benchmarks" not in imported_top_levels(f), f
# ------------------------------------------------------------------ the shape of services/ (ARCHITECTURE.md)
SERVICES_DIR = ROOT / "services"
#: One module per `gravnav serve NAME`.
PROCESSES = ("router", "map", "simulator", "replayer", "matcher", "recorder", "evaluator", "foxglove_bridge")


def services_imported(path: Path) -> set[str]:
    """The ``services.X[.Y]`` modules a file imports (also inside functions)."""
    tree = ast.parse(path.read_text(), filename=str(path))
    out = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            out |= {a.name for a in node.names if a.name.startswith("services.")}
        elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            if node.module == "services":
                out |= {f"services.{a.name}" for a in node.names}
            elif node.module.startswith("services."):
                out.add(node.module)
    return out


def test_every_process_module_is_at_the_top_of_services_and_the_cli_serves_them_all():
    from services.cli import SERVICES

    assert tuple(SERVICES) == PROCESSES
    for name in PROCESSES:
        assert (SERVICES_DIR / f"{name}.py").is_file(), name


def test_processes_import_runtime_and_files_never_each_other():
    process_modules = {f"services.{p}" for p in PROCESSES}
    for name in PROCESSES:
        f = SERVICES_DIR / f"{name}.py"
        wrong = services_imported(f) & (process_modules | {"services.launcher", "services.bench_plan", "services.cli"})
        assert not wrong, (f.name, sorted(wrong))


def test_runtime_and_files_never_import_a_process_and_files_never_the_runtime():
    top = {f"services.{p.stem}" for p in SERVICES_DIR.glob("*.py")}
    assert "services.matcher" in top and "services.launcher" in top
    for f in sorted((SERVICES_DIR / "runtime").rglob("*.py")):
        assert not services_imported(f) & top, (str(f.relative_to(ROOT)), sorted(services_imported(f) & top))
    for f in sorted((SERVICES_DIR / "files").rglob("*.py")):
        wrong = {m for m in services_imported(f) if not m.startswith("services.files")}
        assert not wrong, (str(f.relative_to(ROOT)), sorted(wrong))
        assert "zenoh" not in imported_top_levels(f), f


def test_no_function_of_services_is_longer_than_80_lines():
    long = {}
    for f in sorted(SERVICES_DIR.rglob("*.py")):
        for node in ast.walk(ast.parse(f.read_text(), filename=str(f))):
            if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef)) and node.end_lineno - node.lineno + 1 > 80:
                long[f"{f.relative_to(ROOT)}:{node.name}"] = node.end_lineno - node.lineno + 1
    assert long == {}


def test_services_convert_times_with_the_library_conventions():
    """No raw ``1e9`` (or ``1_000_000_000``) in services/: ``gravnav.conventions`` s_to_ns / ns_to_s do it."""
    raw = []
    for f in sorted(SERVICES_DIR.rglob("*.py")):
        for node in ast.walk(ast.parse(f.read_text(), filename=str(f))):
            if isinstance(node, ast.Constant) and type(node.value) in (int, float) and node.value == 1e9:
                raw.append(f"{f.relative_to(ROOT)}:{node.lineno}")
    assert raw == []


def test_a_matcher_process_imports_no_scipy_module_it_does_not_use():
    """Start-up weight: a matcher's imports (process module, map client, run context, registry, scenario) pull in
    neither scipy.linalg (the INS model's ``expm``, used only to simulate) nor scipy.ndimage (only map building):
    twelve processes on a small host each paid ~0.6 s of CPU for them (measured 0.91 -> 0.29 s of imports)."""
    import subprocess
    import sys

    code = ("import sys, services.matcher, services.runtime.map_client, services.runtime.run_context, "
            "gravnav.matchers.registry, gravnav.scenario.world; "
            "print(sorted(m for m in sys.modules if m in ('scipy.linalg', 'scipy.ndimage', 'scipy.stats', 'xarray', "
            "'matplotlib')))")
    out = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "[]", out.stdout


def test_the_bench_plan_is_made_without_scipy_stats(tmp_path):
    """Everything the bench starts waits for its plan: the CLI, the scenario and the run id import no scipy.stats
    (a 95% interval needs it, one seed has none; measured: the plan took 1.2-1.4 s of the launcher's start with it,
    0.3-0.45 s without)."""
    import subprocess
    import sys

    code = ("import sys, services.cli; from services.bench_plan import simulated_plan; "
            "simulated_plan('paper-sim', out=sys.argv[1], seed=0); print('scipy.stats' in sys.modules)")
    out = subprocess.run([sys.executable, "-c", code, str(tmp_path / "bench")], cwd=ROOT, capture_output=True, text=True,
                         check=True)
    assert out.stdout.strip() == "False", out.stdout + out.stderr
