"""service.server's header deadline on a fake transport (no socket, no timing of a server)."""

from __future__ import annotations

import asyncio

import uvicorn
from uvicorn.server import ServerState

from service.server import HeaderDeadlineProtocol


class FakeTransport:
    def __init__(self):
        self.events: list[str] = []
        self.closing = False

    def write(self, data: bytes) -> None:
        self.events += ["response"] * data.count(b"HTTP/1.1 200")

    def close(self) -> None:
        self.closing = True
        self.events.append("closed")

    def is_closing(self) -> bool:
        return self.closing

    def get_extra_info(self, name, default=None):
        return default

    def pause_reading(self) -> None:
        pass

    def resume_reading(self) -> None:
        pass


async def slow_second(scope, receive, send):
    await asyncio.sleep(0.5 if scope["path"] == "/slow" else 0.0)
    await send({"type": "http.response.start", "status": 200, "headers": []})
    await send({"type": "http.response.body", "body": b"ok"})


async def _serve(data: bytes, header_timeout: float, wait: float) -> list[str]:
    """Feed ``data`` to a HeaderDeadlineProtocol; what the transport saw within ``wait`` s."""
    config = uvicorn.Config(slow_second, log_level="warning", lifespan="off")
    config.load()
    protocol = HeaderDeadlineProtocol(config=config, server_state=ServerState(), app_state={})
    protocol.header_timeout = header_timeout
    transport = FakeTransport()
    protocol.connection_made(transport)
    protocol.data_received(data)
    await asyncio.sleep(wait)
    events = list(transport.events)
    protocol.connection_lost(None)
    return events


def test_a_pipelined_request_running_past_the_header_deadline_is_not_cut():
    # Its headers came with the first request's: the deadline must not run while it is served.
    data = b"GET /fast HTTP/1.1\r\nHost: x\r\n\r\nGET /slow HTTP/1.1\r\nHost: x\r\n\r\n"
    assert asyncio.run(_serve(data, 0.2, 1.0))[:2] == ["response", "response"]


def test_late_headers_close_the_connection():
    assert asyncio.run(_serve(b"GET /fast HTTP/1.1\r\nHost: x\r\n", 0.2, 0.5)) == ["closed"]
