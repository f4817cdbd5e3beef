"""The package's layering: every import (module level, inside functions, under TYPE_CHECKING) runs
downward, and no two modules import each other, directly or through others.

    errors (and the package root) <- planning <- kinematics/config <- control (dispatch)
        <- drivers <- runtime <- service <- server <- cli (and bench)

A module may import its own layer and the layers below. Driver families are found at run time
through the registry (``wosplan.config.families``: entry points and ``BUILTIN_FAMILIES``, strings
resolved with importlib), which is how the config layer reaches a family without importing it.
"""

from __future__ import annotations

import ast
from collections.abc import Iterator
from pathlib import Path

import pytest

PACKAGE = Path(__file__).resolve().parents[1] / "wosplan"

LAYERS: list[tuple[str, tuple[str, ...]]] = [
    ("errors", ("wosplan", "wosplan.errors")),
    ("planning", ("wosplan.planning",)),
    ("kinematics/config", ("wosplan.kinematics", "wosplan.config", "wosplan._configs")),
    ("control", ("wosplan.dispatch",)),
    ("drivers", ("wosplan.drivers",)),
    ("runtime", ("wosplan.runtime",)),
    ("service", ("wosplan.service",)),
    ("server", ("wosplan.server",)),
    ("cli", ("wosplan.cli", "wosplan.bench")),
]


def _modules() -> dict[str, Path]:
    out: dict[str, Path] = {}
    for path in sorted(PACKAGE.rglob("*.py")):
        rel = path.relative_to(PACKAGE.parent).with_suffix("")
        parts = list(rel.parts)
        if parts[-1] == "__init__":
            parts.pop()
        out[".".join(parts)] = path
    return out


MODULES = _modules()


def layer_of(module: str) -> int:
    """Index in LAYERS of the longest prefix that names ``module``'s layer."""
    best, best_len = -1, -1
    for i, (_, prefixes) in enumerate(LAYERS):
        for p in prefixes:
            if (module == p or module.startswith(p + ".")) and len(p) > best_len:
                best, best_len = i, len(p)
    if module == "wosplan":
        return 0
    assert best >= 0, f"{module} is in no layer: add it to LAYERS"
    return best


def _imports(module: str, path: Path) -> Iterator[tuple[str, int]]:
    """(imported wosplan module, line) for every import statement anywhere in the file."""
    tree = ast.parse(path.read_text(), str(path))
    is_pkg = path.name == "__init__.py"
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            for a in node.names:
                if a.name == "wosplan" or a.name.startswith("wosplan."):
                    yield a.name, node.lineno
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = module.split(".") if is_pkg else module.split(".")[:-1]
                base = base[: len(base) - (node.level - 1)]
                target = ".".join([*base, node.module] if node.module else base)
            else:
                target = node.module or ""
            if not (target == "wosplan" or target.startswith("wosplan.")):
                continue
            for a in node.names:
                sub = f"{target}.{a.name}"
                yield (sub if sub in MODULES else target), node.lineno


GRAPH: dict[str, set[str]] = {}
WHERE: dict[tuple[str, str], int] = {}
for _mod, _path in MODULES.items():
    GRAPH[_mod] = set()
    for _target, _line in _imports(_mod, _path):
        if _target != _mod:
            GRAPH[_mod].add(_target)
            WHERE.setdefault((_mod, _target), _line)


def test_every_import_is_a_module_of_the_package() -> None:
    unknown = sorted({t for deps in GRAPH.values() for t in deps if t not in MODULES})
    assert not unknown, f"imports of wosplan modules that do not exist: {unknown}"


@pytest.mark.parametrize("module", sorted(MODULES))
def test_imports_stay_in_the_layer_or_below(module: str) -> None:
    mine = layer_of(module)
    upward = [
        f"{module}:{WHERE[module, t]} imports {t} ({LAYERS[layer_of(t)][0]} above {LAYERS[mine][0]})"
        for t in sorted(GRAPH[module])
        if t in MODULES and layer_of(t) > mine
    ]
    assert not upward, "\n".join(upward)


def _cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    """Strongly connected components with more than one node (Tarjan, iterative)."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    on_stack: set[str] = set()
    stack: list[str] = []
    out: list[list[str]] = []
    counter = 0
    for root in sorted(graph):
        if root in index:
            continue
        work = [(root, iter(sorted(graph[root])))]
        index[root] = low[root] = counter
        counter += 1
        stack.append(root)
        on_stack.add(root)
        while work:
            node, it = work[-1]
            for nxt in it:
                if nxt not in graph:
                    continue
                if nxt not in index:
                    index[nxt] = low[nxt] = counter
                    counter += 1
                    stack.append(nxt)
                    on_stack.add(nxt)
                    work.append((nxt, iter(sorted(graph[nxt]))))
                    break
                if nxt in on_stack:
                    low[node] = min(low[node], index[nxt])
            else:
                work.pop()
                if work:
                    low[work[-1][0]] = min(low[work[-1][0]], low[node])
                if low[node] == index[node]:
                    comp = []
                    while True:
                        w = stack.pop()
                        on_stack.discard(w)
                        comp.append(w)
                        if w == node:
                            break
                    if len(comp) > 1:
                        out.append(sorted(comp))
    return out


def test_no_import_cycles_between_modules() -> None:
    cycles = _cycles(GRAPH)
    assert not cycles, "import cycles: " + "; ".join(" <-> ".join(c) for c in cycles)


def test_no_import_cycles_between_subpackages() -> None:
    """config and kinematics share a layer, but only one of them may import the other."""

    def pkg(m: str) -> str:
        return ".".join(m.split(".")[:2])

    graph: dict[str, set[str]] = {}
    for m, deps in GRAPH.items():
        graph.setdefault(pkg(m), set()).update(pkg(t) for t in deps if pkg(t) != pkg(m) and t != "wosplan")
    cycles = _cycles(graph)
    assert not cycles, "subpackage cycles: " + "; ".join(" <-> ".join(c) for c in cycles)


def test_the_dispatcher_imports_no_driver() -> None:
    bad = [(m, t) for m, deps in GRAPH.items() if m.startswith("wosplan.dispatch") for t in deps
           if t.startswith("wosplan.drivers")]
    assert not bad, bad


def test_the_checker_sees_function_level_and_type_checking_imports(tmp_path) -> None:
    src = tmp_path / "m.py"
    src.write_text(
        "from typing import TYPE_CHECKING\nif TYPE_CHECKING:\n    from wosplan.server.app import Daemon\n"
        "def f():\n    from wosplan.runtime import cell\n    import wosplan.errors\n"
    )
    found = {t for t, _ in _imports("wosplan.dispatch.m", src)}
    assert found == {"wosplan.server.app", "wosplan.runtime.cell", "wosplan.errors"}
    assert _cycles({"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": {"a"}}) == [["a", "b", "c"]]


def test_every_package_is_listed_for_setuptools() -> None:
    import tomllib

    pyproject = tomllib.loads((PACKAGE.parent / "pyproject.toml").read_text())
    listed = set(pyproject["tool"]["setuptools"]["packages"])
    packages = {m for m, p in MODULES.items() if p.name == "__init__.py"}
    assert packages <= listed, sorted(packages - listed)
