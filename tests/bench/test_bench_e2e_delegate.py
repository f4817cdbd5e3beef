"""``wosplan bench e2e --mqtt URL`` and ``--cell FILE`` run the mqtt and franka benches: the
options reach those benches' ``run`` (recorded here instead of starting a broker or franka-sim,
which tests/mqtt and tests/franka cover) and their output is printed as they print it."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import pytest

from wosplan.bench import franka, mqtt
from wosplan.cli.main import main as wosplan_main

CELLS = Path(__file__).resolve().parents[2] / "configs" / "cells"


def test_mqtt_url_runs_the_mqtt_bench_with_its_defaults(monkeypatch, capsys) -> None:
    calls: list[tuple[Any, ...]] = []
    figures = {"broker": "mqtt://127.0.0.1:1883", "seconds": 0.5}

    def run(broker: str | None = None, **kw: Any) -> dict[str, Any]:
        calls.append((broker, kw))
        return figures

    monkeypatch.setattr(mqtt, "run", run)
    code = wosplan_main(["bench", "e2e", "--mqtt", "mqtt://127.0.0.1:1883", "--seconds", "0.5", "--json"])
    assert code == 0
    assert calls == [("mqtt://127.0.0.1:1883", {"seconds": 0.5, "subscribers": 10, "state_hz": 50.0})]
    assert json.loads(capsys.readouterr().out) == figures


def test_a_libfranka_cell_runs_the_franka_bench(monkeypatch, capsys) -> None:
    calls: list[float] = []
    figures = {"franka_sim": "x", "robots": []}
    monkeypatch.setattr(franka, "run", lambda seconds=4.0: calls.append(seconds) or figures)
    code = wosplan_main(["bench", "e2e", "--cell", str(CELLS / "franka.toml"), "--seconds", "2", "--json"])
    assert code == 0 and calls == [2.0]
    assert json.loads(capsys.readouterr().out) == figures


def test_a_cell_without_a_libfranka_robot_is_refused_before_anything_runs(monkeypatch, capsys) -> None:
    monkeypatch.setattr(franka, "run", lambda *a, **k: pytest.fail("the franka bench ran"))
    assert wosplan_main(["bench", "e2e", "--cell", str(CELLS / "default.toml")]) == 2
    err = capsys.readouterr().err
    assert "has no libfranka robot" in err and "position, torque" in err
    assert wosplan_main(["bench", "e2e", "--cell", str(CELLS / "missing.toml")]) == 2
    assert "not found" in capsys.readouterr().err


def test_mqtt_and_cell_are_exclusive(capsys) -> None:
    with pytest.raises(SystemExit) as exc:
        wosplan_main(["bench", "e2e", "--mqtt", "mqtt://127.0.0.1:1", "--cell", "x.toml"])
    assert exc.value.code == 2 and "not allowed with" in capsys.readouterr().err
