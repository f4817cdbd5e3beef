"""The docs stay inside the repository: every relative Markdown link resolves to a file in it, and
no user-facing file points at a path outside it (the development-time ``shared/`` folder); and
docs/api.md's error table names every error code a client can get."""

from __future__ import annotations

import re
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
#: Markdown links ``[text](target)``; the target up to a space, ``#`` or ``)``.
LINK = re.compile(r"\[[^\]]*\]\(([^)\s#]*)(?:#[^)\s]*)?(?:\s[^)]*)?\)")
#: Paths that exist only on the machine the project was developed on.
OUTSIDE = re.compile(r"\.\./shared\b|(?<![\w.-])shared/(?:API|NOTES|paper|robots)\b")

MARKDOWN = sorted([REPO / "README.md", *(REPO / "docs").rglob("*.md"), *(REPO / "examples").rglob("*.md")])
USER_FACING = sorted(
    {
        *MARKDOWN,
        *(p for p in (REPO / "configs").rglob("*") if p.suffix in (".toml", ".urdf", ".py")),
        *(REPO / "examples").rglob("*.py"),
        *(REPO / "wosplan" / "bench").rglob("*.py"),
        *(REPO / "benchmarks").rglob("*.py"),
    }
)


#: Files another branch is editing that still name such a path (strict: drop an entry once fixed).
PENDING: set[str] = set()


def _rel(p: Path) -> str:
    return str(p.relative_to(REPO))


def _cases(paths: list[Path]) -> list[object]:
    why = "names a path outside the repository; being edited elsewhere"
    mark = pytest.mark.xfail(strict=True, reason=why)
    return [pytest.param(p, marks=mark) if _rel(p) in PENDING else p for p in paths]


@pytest.mark.parametrize("path", MARKDOWN, ids=_rel)
def test_relative_links_resolve_inside_the_repository(path: Path) -> None:
    bad = []
    for target in LINK.findall(path.read_text(encoding="utf-8")):
        if not target or re.match(r"[a-z][a-z0-9+.-]*:", target):  # an anchor, or a URL (https:, mailto:)
            continue
        dest = (path.parent / target).resolve()
        if not dest.is_relative_to(REPO) or not dest.exists():
            bad.append(target)
    assert bad == []


@pytest.mark.parametrize("path", _cases(USER_FACING), ids=_rel)
def test_no_path_outside_the_repository(path: Path) -> None:
    lines = path.read_text(encoding="utf-8").splitlines()
    assert [f"{i}: {line.strip()}" for i, line in enumerate(lines, 1) if OUTSIDE.search(line)] == []


def test_the_checks_see_a_bad_link(tmp_path: Path) -> None:
    assert LINK.findall("see [a](../shared/x.md#y) and [b](docs/api.md) and [c](#top)") == [
        "../shared/x.md",
        "docs/api.md",
        "",
    ]
    assert OUTSIDE.search("(`../shared/robots/FACTS.md`)") and OUTSIDE.search("contract (shared/API.md)")
    assert not OUTSIDE.search("docs/robots/FACTS.md") and not OUTSIDE.search("the shared core cache")


def test_every_error_code_the_daemon_raises_is_in_the_api_error_table() -> None:
    from support.api_doc import documented_error_codes

    import wosplan.errors as errors

    def tree(cls: type) -> list[type]:
        return [cls, *(c for sub in cls.__subclasses__() for c in tree(sub))]

    # (serve_refused ends `wosplan serve` before it listens: no client ever receives it)
    codes = {cls.code for cls in tree(errors.WosplanError) if cls.__module__.startswith("wosplan")}
    codes.discard(errors.ServeRefusedError.code)
    documented = documented_error_codes()
    assert {"invalid_request", "cancelled", "not_found", "method_not_allowed", "internal"} <= documented
    assert codes - documented == set()
