"""A WebSocket client that sends and never reads costs the daemon a bounded queue: every request
holds its in-flight slot until the writer has sent its reply (immediate error replies to binary
frames included), so the receive loop stops reading and TCP back-pressure reaches the client,
whose sends block. Once it reads, every reply comes, in order.

A raw socket (small buffers) plays the client: a client library would read in the background."""

from __future__ import annotations

import gc
import socket
import struct
import time

import orjson
import pytest
from server_util import raw_ws, running_server

from wosplan.server.ws import MAX_IN_FLIGHT, Connection

#: Frames offered at most: far more than the socket buffers on either side can hold.
MAX_FRAMES = 200_000


@pytest.fixture(scope="module")
def server():
    with running_server() as served:
        yield served


def _frame(payload: bytes, opcode: int = 0x1) -> bytes:
    # a masked client frame; a zero masking key leaves the payload as it is (RFC 6455 allows it)
    n = len(payload)
    head = bytes([0x80 | opcode]) + (
        bytes([0x80 | n]) if n < 126 else bytes([0x80 | 126]) + struct.pack("!H", n)
    )
    return head + b"\0\0\0\0" + payload


def _connect(server) -> socket.socket:
    return raw_ws(int(server.url.rsplit(":", 1)[1]), sndbuf=4096)


def _flood(s: socket.socket, data: bytes, start: int) -> int:
    """Send ``data`` from byte ``start`` until the socket blocks for 2 s (back-pressure) or all is
    sent; the bytes sent in all."""
    sent = start
    s.settimeout(2.0)
    try:
        while sent < len(data):
            sent += s.send(data[sent : sent + 65536])
    except TimeoutError:
        pass
    s.settimeout(None)
    return sent


def _all_slots_taken(conn: Connection, seconds: float) -> bool:
    end = time.monotonic() + seconds
    while not conn.in_flight.locked():
        if time.monotonic() > end:
            return False
        time.sleep(0.01)
    return True


def _connection(server) -> Connection:
    """The one open Connection of this test's daemon (gc may still hold other tests' ones)."""
    # type(), not isinstance(): gc also holds dead weak proxies, which isinstance() dereferences
    (conn,) = [
        o
        for o in gc.get_objects()
        if type(o) is Connection and o.daemon.cell is server.cell and o.ws in o.daemon.ws_connections
    ]
    return conn


def _read_texts(s: socket.socket, n: int) -> list[dict]:
    buf = bytearray()
    out: list[dict] = []
    while len(out) < n:
        while True:  # parse what is buffered
            if len(buf) < 2:
                break
            op, ln = buf[0] & 0x0F, buf[1] & 0x7F
            off = 2
            if ln == 126:
                if len(buf) < 4:
                    break
                ln, off = struct.unpack("!H", buf[2:4])[0], 4
            elif ln == 127:
                if len(buf) < 10:
                    break
                ln, off = struct.unpack("!Q", buf[2:10])[0], 10
            if len(buf) < off + ln:
                break
            if op == 0x1:
                out.append(orjson.loads(bytes(buf[off : off + ln])))
            del buf[: off + ln]
        if len(out) < n:
            chunk = s.recv(65536)
            assert chunk, f"the daemon closed after {len(out)} of {n} replies"
            buf += chunk
    return out


@pytest.mark.parametrize("kind", ["get-state", "binary"])
def test_a_client_that_never_reads_is_no_longer_read(server, kind):
    if kind == "binary":
        frames = [_frame(b"\x00" * 16, opcode=0x2)] * MAX_FRAMES
    else:
        frames = [
            _frame(orjson.dumps({"id": 1_000_000 + i, "robot_id": "fr3", "type": "get-state"}))
            for i in range(MAX_FRAMES)
        ]
    size = len(frames[0])
    assert all(len(f) == size for f in frames)
    data = b"".join(frames)
    s = _connect(server)
    try:
        # Flood until the receive loop waits for a slot, every slot taken. A send blocked for 2 s
        # while the daemon was merely slow (a loaded machine) is followed by more sending.
        sent_bytes = _flood(s, data, 0)
        conn = _connection(server)
        for _ in range(20):
            if _all_slots_taken(conn, 2.0) or sent_bytes == len(data):
                break
            sent_bytes = _flood(s, data, sent_bytes)
        # back-pressure reached the client: it could not hand over everything
        assert sent_bytes < len(data)
        assert conn.in_flight.locked()
        sent = sent_bytes // size  # the frames sent whole
        assert len(conn.outbox.replies) <= MAX_IN_FLIGHT
        # a reader gets every reply to what it sent whole, in order, none dropped
        replies = _read_texts(s, sent)
        assert len(replies) == sent
        if kind == "binary":
            assert all(r["ok"] is False and r["error"]["details"]["field"] == "frame" for r in replies)
        else:
            assert [r["id"] for r in replies] == [1_000_000 + i for i in range(sent)]
            assert all(r["ok"] for r in replies)
    finally:
        s.close()
