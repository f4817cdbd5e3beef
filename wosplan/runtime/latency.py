"""A CPU wake-up latency request: Linux's PM QoS ``/dev/cpu_dma_latency``.

While a process holds that file open with a value of N microseconds written to it, the kernel
keeps every CPU out of idle states whose exit takes longer than N; 0 keeps them polling. A
teleoperation request arrives after 20-40 ms of idle, and on a VM whose guest idles in
``haltpoll`` the first work after such a gap runs several times slower than back-to-back
(``python -m wosplan.bench.cold`` measures it): the halted vCPU has to be woken and its caches
refilled. Real-time stacks commonly hold this request (cyclictest does); it costs power and, on
a shared host, CPU time the host sees as busy, so it is opt-in (``wosplan serve
--cpu-latency US``). It needs write access to the device (root, usually); without it nothing
changes and the reason is returned.
"""

from __future__ import annotations

import os
import struct

__all__ = ["DEVICE", "CpuLatencyRequest"]

DEVICE = "/dev/cpu_dma_latency"


class CpuLatencyRequest:
    """Hold a PM QoS CPU latency request of ``microseconds`` until :meth:`release` (or the end of
    the ``with`` block, or the process). ``active``: whether the request is held; ``reason``: why
    not, when it is not."""

    def __init__(self, microseconds: int, device: str = DEVICE) -> None:
        if microseconds < 0:
            raise ValueError(f"a CPU latency request is >= 0 us, got {microseconds}")
        self.microseconds = int(microseconds)
        self.device = device
        self.reason: str | None = None
        self._fd: int | None = None

    @property
    def active(self) -> bool:
        return self._fd is not None

    def acquire(self) -> bool:
        """Open the device and write the request; returns whether it is held."""
        if self._fd is not None:
            return True
        try:
            fd = os.open(self.device, os.O_WRONLY)
        except OSError as exc:
            self.reason = f"{self.device}: {exc.strerror}"
            return False
        try:
            os.write(fd, struct.pack("i", self.microseconds))
        except OSError as exc:
            os.close(fd)
            self.reason = f"{self.device}: {exc.strerror}"
            return False
        self._fd = fd
        self.reason = None
        return True

    def release(self) -> None:
        """Drop the request (closing the device ends it); idempotent."""
        fd, self._fd = self._fd, None
        if fd is not None:
            os.close(fd)

    def __enter__(self) -> CpuLatencyRequest:
        self.acquire()
        return self

    def __exit__(self, *exc: object) -> None:
        self.release()
