"""Fixtures of the simulated-driver tests."""

from __future__ import annotations

import dataclasses

import pytest

from wosplan.config.loader import load_cell
from wosplan.config.schema import CellConfig


@pytest.fixture(scope="session")
def default_cell() -> CellConfig:
    return load_cell(None)


@pytest.fixture(scope="session")
def cell_of():
    """``cell_of(cell, *ids)``: the same cell with only those robots."""

    def make(cell: CellConfig, *ids: str) -> CellConfig:
        return dataclasses.replace(cell, robots=tuple(r for r in cell.robots if r.id in ids))

    return make
