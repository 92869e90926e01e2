"""Pure ASGI middleware (no per-request task or Request object): metrics and the body limits."""

from __future__ import annotations

import asyncio
import time

import orjson
from prometheus_client import (CollectorRegistry, Counter, Histogram, PlatformCollector,
                               ProcessCollector)

#: Latency buckets, seconds: the decisions take 0.1-2 ms, big batches up to seconds.
BUCKETS = (1e-4, 2.5e-4, 5e-4, 7.5e-4, 1e-3, 1.5e-3, 2.5e-3, 5e-3, 1e-2, 2.5e-2, 5e-2, 0.1,
           0.25, 0.5, 1.0, 2.5, 10.0)
#: Label of requests that matched no route / no known model (keeps label sets bounded: a
#: client-supplied id never becomes a label value unless it is a model of the registry).
NONE = "-"


class Metrics:
    """The service's Prometheus metrics, in a registry of its own (one per app)."""

    def __init__(self) -> None:
        self.registry = CollectorRegistry()
        ProcessCollector(registry=self.registry)
        PlatformCollector(registry=self.registry)
        labels = ("route", "method", "model")
        self.requests = Counter("allocator_requests_total", "HTTP requests, by route and model",
                                labels, registry=self.registry)
        self.errors = Counter("allocator_errors_total", "HTTP responses with status >= 400, "
                              "by route, model and status", (*labels, "status"),
                              registry=self.registry)
        self.latency = Histogram("allocator_request_duration_seconds", "Time from the request "
                                 "reaching the app to the end of its response, seconds",
                                 labels, buckets=BUCKETS, registry=self.registry)
        self.decisions = Counter("allocator_decisions_total", "Slots allocated, by model and "
                                 "policy", ("model", "policy"), registry=self.registry)
        self._children: dict[tuple, tuple] = {}

    def observe(self, route: str, method: str, model: str, status: int, seconds: float) -> None:
        key = (route, method, model)
        children = self._children.get(key)
        if children is None:
            children = (self.requests.labels(*key), self.latency.labels(*key))
            self._children[key] = children
        children[0].inc()
        children[1].observe(seconds)
        if status >= 400:
            self.errors.labels(route, method, model, str(status)).inc()


class MetricsMiddleware:
    """Counts requests and errors and times them, labelled by route template and model id."""

    def __init__(self, app, metrics: Metrics):
        self.app = app
        self.metrics = metrics

    async def __call__(self, scope, receive, send):
        if scope["type"] != "http":
            return await self.app(scope, receive, send)
        start = time.perf_counter()
        status = 500

        async def send_status(message):
            nonlocal status
            if message["type"] == "http.response.start":
                status = message["status"]
            await send(message)

        try:
            await self.app(scope, receive, send_status)
        finally:
            route = scope.get("route")
            model = (scope.get("path_params") or {}).get("model_id")
            registry = getattr(scope["app"].state, "registry", None) if "app" in scope else None
            if model is not None and (registry is None or model not in registry.models):
                model = NONE
            self.metrics.observe(getattr(route, "path", NONE), scope["method"], model or NONE,
                                 status, time.perf_counter() - start)


class BodyTooLarge(Exception):
    """Raised from ``receive`` when a body without Content-Length outgrows the limit."""

    def __init__(self, limit: int):
        super().__init__(f"request body above the limit of {limit} bytes")
        self.limit = limit


class BodyTimeout(Exception):
    """Raised from ``receive`` when a body is not complete ``seconds`` after its headers."""

    def __init__(self, seconds: float):
        super().__init__(f"request body not complete within {seconds:g} s")
        self.seconds = seconds


def too_large_body(limit: int, size: int | None = None) -> dict:
    got = " is" if size is None else f" is {size} bytes,"
    return {"detail": f"body: the request body{got} above the limit of {limit} bytes "
                      "(setting max_body_bytes)", "field": "body"}


class BodyLimitMiddleware:
    """413 for a body above ``max_bytes`` (at once from Content-Length, else while reading);
    408 (:class:`BodyTimeout`) for one not complete ``timeout_s`` after the headers."""

    def __init__(self, app, max_bytes: int, timeout_s: float):
        self.app = app
        self.max_bytes = max_bytes
        self.timeout_s = timeout_s

    async def __call__(self, scope, receive, send):
        if scope["type"] != "http":
            return await self.app(scope, receive, send)
        receive = _timed(receive, asyncio.get_running_loop().time() + self.timeout_s,
                         self.timeout_s)
        length = None
        for key, value in scope["headers"]:
            if key == b"content-length":
                length = value
                break
        if length is not None:
            try:
                size = int(length)
            except ValueError:
                return await _send_json(send, 400, {"detail": "Content-Length: not an integer",
                                                    "field": "Content-Length"})
            if size > self.max_bytes:
                return await _send_json(send, 413, too_large_body(self.max_bytes, size))
            return await self.app(scope, receive, send)
        limit, seen = self.max_bytes, 0

        async def counted():
            nonlocal seen
            message = await receive()
            if message["type"] == "http.request":
                seen += len(message.get("body", b""))
                if seen > limit:
                    raise BodyTooLarge(limit)
            return message

        await self.app(scope, counted, send)


def _timed(receive, deadline: float, seconds: float):
    """``receive`` with a deadline on the body's messages (not on the wait for a disconnect
    after it, which may last as long as the response)."""
    done = False

    async def timed():
        nonlocal done
        if done:
            return await receive()
        try:
            async with asyncio.timeout_at(deadline):
                message = await receive()
        except TimeoutError:
            raise BodyTimeout(seconds) from None
        done = message["type"] != "http.request" or not message.get("more_body", False)
        return message

    return timed


async def _send_json(send, status: int, body: dict) -> None:
    data = orjson.dumps(body)
    await send({"type": "http.response.start", "status": status, "headers": [
        (b"content-type", b"application/json"), (b"content-length", str(len(data)).encode()),
        (b"connection", b"close")]})
    await send({"type": "http.response.body", "body": data})
