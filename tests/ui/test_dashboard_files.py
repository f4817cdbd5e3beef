"""The dashboard's shipped files: every import resolves to a file in the package (no CDN, works
offline), and every vendored library has its licence and the version the manifest records."""

from __future__ import annotations

import json
import re
from pathlib import Path

from wosplan.server.ui import STATIC_DIR

IMPORT = re.compile(
    r"""(?:^|\n)\s*(?:import|export)\s[^'"]*?from\s*['"]([^'"]+)['"]"""  # import X from 'spec'
    r"""|(?:^|\n)\s*import\s*['"]([^'"]+)['"]"""  # import 'spec'
)


def _import_map() -> dict[str, str]:
    html = (STATIC_DIR / "index.html").read_text()
    block = re.search(r'<script type="importmap">(.*?)</script>', html, re.S)
    assert block is not None
    return json.loads(block.group(1))["imports"]


def _resolve(spec: str, importer: Path, imports: dict[str, str]) -> Path:
    if spec.startswith("."):
        return (importer.parent / spec).resolve()
    if spec in imports:
        return (STATIC_DIR / imports[spec]).resolve()
    prefixes = [p for p in imports if p.endswith("/") and spec.startswith(p)]
    assert prefixes, f"{importer.name} imports {spec!r}, which the import map does not name"
    p = max(prefixes, key=len)
    return (STATIC_DIR / imports[p] / spec[len(p) :]).resolve()


def test_every_module_import_resolves_to_a_shipped_file():
    imports = _import_map()
    todo = [STATIC_DIR / "js" / "app.js"]
    seen: set[Path] = set()
    while todo:
        f = todo.pop()
        if f in seen:
            continue
        seen.add(f)
        assert f.is_file() and STATIC_DIR in f.parents, f
        for m in IMPORT.finditer(f.read_text()):
            todo.append(_resolve(m.group(1) or m.group(2), f, imports))
    names = {p.relative_to(STATIC_DIR).as_posix() for p in seen}
    assert {"js/scene.js", "js/plots.js", "vendor/three/build/three.core.js"} <= names
    assert "vendor/urdf-loader/src/URDFClasses.js" in names and "vendor/uplot/dist/uPlot.esm.js" in names


def test_page_loads_nothing_from_elsewhere():
    for f in STATIC_DIR.rglob("*"):
        if f.suffix in (".html", ".css") or f.parent.name == "js":
            text = f.read_text()
            assert not re.search(r"""(src|href)=["']https?://""", text), f
            assert "url(http" not in text, f
    for spec in _import_map().values():
        assert spec.startswith("./vendor/"), spec


def test_vendored_libraries_carry_licence_and_recorded_version():
    manifest = (STATIC_DIR / "vendor" / "README.md").read_text()
    dirs = [d for d in (STATIC_DIR / "vendor").iterdir() if d.is_dir()]
    assert {d.name for d in dirs} == {"three", "urdf-loader", "uplot"}
    for d in dirs:
        pkg = json.loads((d / "package.json").read_text())
        assert f"| {pkg['name']} | {pkg['version']} |" in manifest, pkg["name"]
        licence = (d / "LICENSE").read_text()
        assert pkg["license"].split("-")[0] in licence[:200], (d.name, pkg["license"])
