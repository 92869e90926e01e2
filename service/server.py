"""uvicorn's HTTP protocol with a deadline on request headers (``python -m service`` uses it).

uvicorn bounds idle keep-alive connections, but data arriving cancels that timer: a client
that sends part of its headers and stalls holds its connection forever, and some thousands of
them exhaust the server's file descriptors (every new request, /healthz included, then waits).
Here a connection whose request headers are not complete ``header_timeout_s`` after it opened
(or after its previous response) is closed. Stalled bodies are the app's: 408 from
:class:`service.middleware.BodyLimitMiddleware`.
"""

from __future__ import annotations

import asyncio

from uvicorn.protocols.http.httptools_impl import HttpToolsProtocol

from service.settings import get_settings


class HeaderDeadlineProtocol(HttpToolsProtocol):
    """``HttpToolsProtocol`` that closes connections whose headers come too late."""

    def __init__(self, *args, **kwargs):
        super().__init__(*args, **kwargs)
        self.header_timeout = get_settings().header_timeout_s
        self._header_timer: asyncio.TimerHandle | None = None

    def _arm(self) -> None:
        self._disarm()
        self._header_timer = self.loop.call_later(self.header_timeout, self._headers_late)

    def _disarm(self) -> None:
        if self._header_timer is not None:
            self._header_timer.cancel()
            self._header_timer = None

    def _headers_late(self) -> None:
        self._header_timer = None
        if not self.transport.is_closing():
            self.transport.close()

    def connection_made(self, transport) -> None:
        super().connection_made(transport)
        self._arm()

    def on_headers_complete(self) -> None:
        self._disarm()
        super().on_headers_complete()

    def on_response_complete(self) -> None:
        idle = not self.pipeline  # else the next request, headers complete, starts now
        super().on_response_complete()
        if idle and not self.transport.is_closing():
            self._arm()

    def connection_lost(self, exc) -> None:
        self._disarm()
        super().connection_lost(exc)
