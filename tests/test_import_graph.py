"""The import graph of ``contextvla``, read statically (AST, no import is run).

- No cycle among the modules' top-level imports (``if TYPE_CHECKING:`` blocks excluded).
- With the imports inside functions as well (the lazy ones), only the cycles listed in
  ``KNOWN_LAZY_CYCLES`` remain, each with the reason it is still there: a new one fails here.
- ``contextvla.config`` (and hence the dataset code and the CLI's help) does not import torch.
"""

import ast
import subprocess
import sys
from pathlib import Path

SRC = Path(__file__).resolve().parents[1] / "src"
PACKAGE = "contextvla"

KNOWN_LAZY_CYCLES = {
    # ContextVLAPolicy.from_pi0 / from_paligemma / from_pretrained (a LoRA directory) are documented
    # constructors on the class whose implementations build that class (weights.pi0.load_pi0,
    # adapters.load_adapter_dir): the class cannot import them at the top, they import it.
    frozenset({"contextvla.adapters", "contextvla.policy", "contextvla.weights.pi0"}),
    # reproduce / ranking (the experiment drivers in contextvla.apps, owned elsewhere): left as they are.
    frozenset({"contextvla.apps.ranking", "contextvla.apps.reproduce"}),
}


def _modules(root: Path = SRC) -> dict[str, tuple[Path, bool]]:
    out = {}
    for f in (root / PACKAGE).rglob("*.py"):
        parts = list(f.relative_to(root).with_suffix("").parts)
        is_pkg = parts[-1] == "__init__"
        out[".".join(parts[:-1] if is_pkg else parts)] = (f, is_pkg)
    return out


def _is_type_checking(test: ast.expr) -> bool:
    return (isinstance(test, ast.Name) and test.id == "TYPE_CHECKING") or (
        isinstance(test, ast.Attribute) and test.attr == "TYPE_CHECKING")


def _imports(name: str, mods: dict, lazy: bool) -> set[str]:
    path, is_pkg = mods[name]
    base = name.split(".") if is_pkg else name.split(".")[:-1]
    found: set[str] = set()

    def visit(body):
        for node in body:
            if isinstance(node, ast.If):
                visit(node.orelse if _is_type_checking(node.test) else node.body + node.orelse)
            elif isinstance(node, ast.Try):
                visit(node.body + node.orelse + node.finalbody + [s for h in node.handlers for s in h.body])
            elif isinstance(node, (ast.With, ast.For, ast.While)):
                visit(node.body)
            elif isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef, ast.ClassDef)):
                if lazy or isinstance(node, ast.ClassDef):
                    visit(node.body)
            elif isinstance(node, ast.Import):
                found.update(a.name for a in node.names if a.name.split(".")[0] == PACKAGE)
            elif isinstance(node, ast.ImportFrom):
                if node.level:
                    module = ".".join(base[: len(base) - node.level + 1] + ([node.module] if node.module else []))
                else:
                    module = node.module or ""
                if module.split(".")[0] != PACKAGE:
                    continue
                for a in node.names:
                    sub = f"{module}.{a.name}"
                    found.add(sub if sub in mods else module)

    visit(ast.parse(path.read_text()).body)
    deps = set()
    for dep in found:
        if dep not in mods:
            continue
        parts = dep.split(".")
        # importing a.b.c runs the packages a.b too (but a module's own packages are not a dependency)
        for i in range(2, len(parts) + 1):
            pkg = ".".join(parts[:i])
            if pkg in mods and pkg != name and not name.startswith(pkg + "."):
                deps.add(pkg)
    return deps


def _cycles(graph: dict[str, set[str]]) -> list[frozenset[str]]:
    """Strongly connected components with more than one module (Tarjan)."""
    index, low, stack, on, out = {}, {}, [], set(), []
    counter = [0]
    sys.setrecursionlimit(max(sys.getrecursionlimit(), 10000))

    def strong(v):
        index[v] = low[v] = counter[0]
        counter[0] += 1
        stack.append(v)
        on.add(v)
        for w in graph[v]:
            if w not in index:
                strong(w)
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
                out.append(frozenset(comp))

    for v in graph:
        if v not in index:
            strong(v)
    return out


def test_no_import_cycle_at_the_top_level():
    mods = _modules()
    cycles = _cycles({m: _imports(m, mods, lazy=False) for m in mods})
    assert not cycles, [sorted(c) for c in cycles]


def test_lazy_imports_add_only_the_known_cycles():
    mods = _modules()
    cycles = set(_cycles({m: _imports(m, mods, lazy=True) for m in mods}))
    assert cycles <= KNOWN_LAZY_CYCLES, [sorted(c) for c in cycles - KNOWN_LAZY_CYCLES]


def test_the_library_does_not_import_the_applications():
    """``contextvla.apps`` (demo, reproduce, ranking, ...) builds on the library; only the CLI's table names them
    (as strings), so no library module imports them, lazily or not."""
    mods = _modules()
    apps = {m for m in mods if m == f"{PACKAGE}.apps" or m.startswith(f"{PACKAGE}.apps.")}
    assert {f"{PACKAGE}.apps.demo", f"{PACKAGE}.apps.reproduce", f"{PACKAGE}.apps.ranking"} <= apps
    users = {m: sorted(_imports(m, mods, lazy=True) & apps) for m in mods if m not in apps}
    assert not {m: deps for m, deps in users.items() if deps}


def test_the_checker_sees_a_planted_cycle(tmp_path):
    """The analysis itself: a imports b at the top, b imports a inside a function (and c under TYPE_CHECKING)."""
    pkg = tmp_path / PACKAGE
    pkg.mkdir()
    (pkg / "__init__.py").write_text("")
    (pkg / "a.py").write_text("from . import b\n")
    (pkg / "b.py").write_text("from typing import TYPE_CHECKING\nif TYPE_CHECKING:\n    from .c import X\n"
                              "def f():\n    from .a import g\n")
    (pkg / "c.py").write_text("from .b import f\n")
    mods = _modules(tmp_path)
    assert _cycles({m: _imports(m, mods, lazy=False) for m in mods}) == []
    assert _cycles({m: _imports(m, mods, lazy=True) for m in mods}) == [frozenset({"contextvla.a", "contextvla.b"})]


def test_the_config_imports_no_torch():
    code = ("import sys; import contextvla.config, contextvla.modes, contextvla.heads, contextvla.backbones, "
            "contextvla.io_keys; print('torch' in sys.modules)")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True,
                         env={"PYTHONPATH": str(SRC), "PATH": "/usr/bin:/bin"})
    assert out.stdout.strip() == "False"
