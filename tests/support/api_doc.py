"""What docs/api.md documents, read from its tables."""

from __future__ import annotations

import re
from pathlib import Path

API_MD = Path(__file__).resolve().parents[2] / "docs" / "api.md"
#: A row of the error table: ``| `code` | status |`` (or ``| `a` / `b` | s / t |``).
_ERROR_ROW = re.compile(r"^\| ((?:`[a-z_]+`(?: / )?)+) \| \d{3}(?: / \d{3})? \|", re.M)


def documented_error_codes() -> set[str]:
    """Every error code of docs/api.md's error table (the contract's and the extensions)."""
    rows = _ERROR_ROW.findall(API_MD.read_text())
    return {code for row in rows for code in re.findall(r"`([a-z_]+)`", row)}
