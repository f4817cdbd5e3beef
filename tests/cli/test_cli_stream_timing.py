"""``wosplan serve --stream-timing`` (flag over env, ``grid`` by default) reaches the service."""

from __future__ import annotations

from wosplan.cli.main import main


def test_serve_stream_timing_flag_and_env_reach_the_settings(monkeypatch):
    import wosplan.server.run as run

    seen = []
    monkeypatch.setattr(run, "serve", lambda settings, *args, **kw: seen.append(settings))
    monkeypatch.delenv("WOSPLAN_STREAM_TIMING", raising=False)
    assert main(["serve", "--port", "1"]) == 0
    assert main(["serve", "--port", "1", "--stream-timing", "paper"]) == 0
    monkeypatch.setenv("WOSPLAN_STREAM_TIMING", "paper")
    assert main(["serve", "--port", "1"]) == 0
    assert main(["serve", "--port", "1", "--stream-timing", "grid"]) == 0
    assert [s.stream_timing for s in seen] == ["grid", "paper", "paper", "grid"]
    monkeypatch.setenv("WOSPLAN_STREAM_TIMING", "sometimes")
    assert main(["serve", "--port", "1"]) != 0
    assert len(seen) == 4


def test_service_limits_refuse_an_unknown_stream_timing():
    import pytest

    from wosplan.errors import ValidationError
    from wosplan.service.robot import ServiceLimits

    assert ServiceLimits().stream_timing == "grid"
    with pytest.raises(ValidationError, match="stream_timing"):
        ServiceLimits(stream_timing="sometimes")
