"""The planning package's shape rules: no function takes more than 6 parameters (self
and cls not counted; inputs travel in small dataclasses), none holds a nested function or lambda
(closures), planner.py stays readable in size, the solver order is data, and nothing links outside
the repository."""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

import wosplan.planning
from wosplan.planning import solvers

PACKAGE = Path(wosplan.planning.__file__).parent
FILES = sorted(PACKAGE.glob("*.py"))
MAX_PARAMS = 6


def _functions(tree: ast.AST):
    return [n for n in ast.walk(tree) if isinstance(n, ast.FunctionDef | ast.AsyncFunctionDef)]


def _param_count(fn: ast.FunctionDef | ast.AsyncFunctionDef) -> int:
    a = fn.args
    names = [x.arg for x in (*a.posonlyargs, *a.args, *a.kwonlyargs)]
    n = len(names) + (a.vararg is not None) + (a.kwarg is not None)
    return n - (bool(names) and names[0] in ("self", "cls"))


@pytest.mark.parametrize("path", FILES, ids=[p.name for p in FILES])
def test_no_function_takes_more_than_six_parameters_or_holds_a_closure(path: Path) -> None:
    tree = ast.parse(path.read_text(encoding="utf-8"))
    too_many = [f"{fn.name} (line {fn.lineno})" for fn in _functions(tree) if _param_count(fn) > MAX_PARAMS]
    assert not too_many, f"{path.name}: more than {MAX_PARAMS} parameters: {too_many}"
    nested = [
        f"{type(inner).__name__} in {fn.name} (line {inner.lineno})"
        for fn in _functions(tree)
        for inner in ast.walk(fn)
        if inner is not fn and isinstance(inner, ast.FunctionDef | ast.AsyncFunctionDef | ast.Lambda)
    ]
    assert not nested, f"{path.name}: nested functions or lambdas: {nested}"


def test_the_rules_would_catch_a_violation() -> None:
    bad = ast.parse("def f(a, b, c, d, e, f, g):\n    return lambda: a\n")
    (fn,) = _functions(bad)
    assert _param_count(fn) == 7
    assert any(isinstance(n, ast.Lambda) for n in ast.walk(fn))
    method = ast.parse("class C:\n    def m(self, a, b, c, d, e, f):\n        pass\n")
    assert _param_count(_functions(method)[0]) == 6


def test_the_planner_module_stays_small() -> None:
    assert len((PACKAGE / "planner.py").read_text(encoding="utf-8").splitlines()) <= 400


def test_the_solver_order_is_data() -> None:
    for name, order in solvers.SOLVER_ORDERS.items():
        assert order and all(callable(getattr(s, "solve", None)) for s in order), name
        assert isinstance(order[-1], solvers.FullOSQP)  # what has no reduced form ends every order
    assert isinstance(solvers.SOLVER_ORDERS["osqp"][0], solvers.ScreenedOSQP)  # OSQP on binding joints
    assert solvers.DEFAULT_SOLVERS is solvers.SOLVER_ORDERS[solvers.DEFAULT_QP_SOLVER]


@pytest.mark.parametrize("path", FILES, ids=[p.name for p in FILES])
def test_nothing_links_outside_the_repository(path: Path) -> None:
    assert "../shared" not in path.read_text(encoding="utf-8")
