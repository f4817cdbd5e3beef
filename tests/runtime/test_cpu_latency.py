"""CpuLatencyRequest: the PM QoS request is written, held while open and dropped on release."""

from __future__ import annotations

import os
import struct

import pytest

from wosplan.runtime import CpuLatencyRequest


def test_the_request_is_written_held_and_released(tmp_path) -> None:
    dev = tmp_path / "cpu_dma_latency"  # a file stands in for the device: the same writes
    dev.write_bytes(b"")
    with CpuLatencyRequest(0, device=str(dev)) as req:
        assert req.active and req.reason is None
        assert struct.unpack("i", dev.read_bytes()) == (0,)
        fd = req._fd
        os.fstat(fd)  # open while held
    assert not req.active
    with pytest.raises(OSError):
        os.fstat(fd)  # closed: the kernel drops the request with the last open file
    req.release()  # idempotent


def test_an_unwritable_device_changes_nothing_and_says_why(tmp_path) -> None:
    req = CpuLatencyRequest(10, device=str(tmp_path / "missing" / "cpu_dma_latency"))
    assert not req.acquire() and not req.active
    assert "No such file" in req.reason
    with pytest.raises(ValueError):
        CpuLatencyRequest(-1)


def test_serve_takes_the_option() -> None:
    from wosplan.server.config import ServerSettings

    assert ServerSettings(cpu_latency=0).cpu_latency == 0
    with pytest.raises(ValueError):
        ServerSettings(cpu_latency=-5)


def test_serve_holds_the_request_or_warns(tmp_path, monkeypatch, caplog) -> None:
    import wosplan.runtime.latency as latency
    from wosplan.server.run import _cpu_latency

    dev = tmp_path / "cpu_dma_latency"
    dev.write_bytes(b"")

    class _Here(latency.CpuLatencyRequest):
        def __init__(self, microseconds: int) -> None:
            super().__init__(microseconds, device=str(dev))

    assert _cpu_latency(None) is None  # not asked: nothing opened
    monkeypatch.setattr(latency, "CpuLatencyRequest", _Here)
    held = _cpu_latency(0)
    assert held is not None and held.active and struct.unpack("i", dev.read_bytes()) == (0,)
    held.release()
    dev.unlink()
    with caplog.at_level("WARNING", logger="wosplan.server"):
        assert _cpu_latency(0) is None
    assert "--cpu-latency 0 not applied" in caplog.text and "No such file" in caplog.text
