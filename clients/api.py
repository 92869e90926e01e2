"""HTTP side of the client: a keep-alive client for the allocation service, and its errors.

Every failure a user can meet is a :class:`ClientError` carrying one line and an exit status;
the CLI prints the line and exits with the status, never a traceback.
"""

from __future__ import annotations

import http.client
import json
import math
import time
from typing import Any
from urllib.parse import quote, urlencode, urlsplit

import numpy as np

from core.mapping import Allocation, check_scenario
from core.plant import MAX_AOI

# Exit statuses of the CLI (2 is argparse's usage error).
EXIT_ERROR = 1  # anything else: bad input file, invalid allocation, ...
EXIT_UNREACHABLE = 3  # service down, unreachable, timing out, or not an allocation service
EXIT_REJECTED = 4  # unknown model, 4xx / 5xx answer from the service
EXIT_SPEC = 5  # the model's card and its system spec disagree, or the spec is invalid
EXIT_VIEWER = 6  # rerun viewer not reachable / cannot be spawned
EXIT_INTERRUPTED = 130

_RETRY_STATUS = {502, 503, 504}  # a proxy or a (re)starting service: worth another try


class ClientError(Exception):
    """A failure with a one-line message for the user and the CLI's exit status."""

    def __init__(self, message: str, code: int = EXIT_ERROR, *, status: int | None = None,
                 detail: str | None = None):
        super().__init__(message)
        self.code, self.status, self.detail = code, status, detail


def format_detail(body: Any) -> str:
    """The ``detail`` of a FastAPI-style error body as one line.

    ``detail`` is a string, or a list of ``{"loc": [...], "msg": ...}`` validation errors.
    """
    detail = body.get("detail", body) if isinstance(body, dict) else body
    if isinstance(detail, list) and detail:
        parts = []
        for err in detail:
            if isinstance(err, dict):
                loc = ".".join(str(p) for p in err.get("loc", ()) if p != "body")
                msg = str(err.get("msg", err))
                parts.append(f"{loc}: {msg}" if loc and not msg.startswith(loc) else msg)
            else:
                parts.append(str(err))
        more = f" (and {len(parts) - 1} more)" if len(parts) > 1 else ""
        return parts[0] + more
    if isinstance(detail, dict):
        return json.dumps(detail, separators=(",", ":"))[:300]
    return " ".join(str(detail).split())[:300]


def _one_line(exc: BaseException) -> str:
    text = " ".join(str(exc).split())
    return text or type(exc).__name__


class _Connection:
    """One keep-alive HTTP/1.1 connection (``http.client``), reopened when it breaks.

    The standard library's connection, not httpx: its per-request overhead is a fraction of
    httpx's (benchmarks/service_latency.py), so the latency this client reports is mostly the
    service's.
    """

    def __init__(self, url: str, timeout: float, headers: dict[str, str]):
        parts = urlsplit(url)
        self._https = parts.scheme == "https"
        self._host = parts.hostname or ""
        try:
            self._port = parts.port
        except ValueError:
            raise ClientError(f"--url: bad port in {url!r}") from None
        self._prefix = parts.path.rstrip("/")
        self._timeout, self._headers = timeout, headers
        self._conn: http.client.HTTPConnection | None = None

    def close(self) -> None:
        if self._conn is not None:
            self._conn.close()
            self._conn = None

    def request(self, method: str, path: str, body: bytes | None, params: dict | None):
        """(status, body bytes); raises OSError / http.client.HTTPException on transport
        failures. A kept-alive connection the server has closed meanwhile is reopened once."""
        target = self._prefix + path + (f"?{urlencode(params)}" if params else "")
        headers = dict(self._headers)
        if body is not None:
            headers["Content-Type"] = "application/json"
        for fresh in (self._conn is None, True):
            if self._conn is None:
                cls = http.client.HTTPSConnection if self._https else http.client.HTTPConnection
                self._conn = cls(self._host, self._port, timeout=self._timeout)
            try:
                self._conn.request(method, target, body=body, headers=headers)
                response = self._conn.getresponse()
                data = response.read()
            except (ConnectionResetError, BrokenPipeError, http.client.RemoteDisconnected):
                self.close()
                if fresh:
                    raise
                continue  # the server dropped an idle keep-alive connection: reconnect once
            except (OSError, http.client.HTTPException):
                self.close()
                raise
            if response.will_close:
                self.close()
            return response.status, data
        raise AssertionError("unreachable")


class ServiceClient:
    """Keep-alive HTTP client of the allocation service (one connection, stdlib http.client).

    Parameters
    ----------
    url : base URL, e.g. ``http://127.0.0.1:8000``.
    retries : how many times a request that could not reach the service (connection refused,
        timeout, 502/503/504) is retried, with delays ``backoff * 2**i`` seconds. Every route
        is safe to repeat: the service is stateless.
    timeout : seconds per request.
    api_key : sent as ``Authorization: Bearer <key>`` when given.
    """

    def __init__(self, url: str, *, retries: int = 4, backoff: float = 0.25,
                 timeout: float = 10.0, api_key: str | None = None):
        parts = urlsplit(url)
        if parts.scheme not in ("http", "https") or not parts.hostname:
            raise ClientError(f"--url: expected http://HOST:PORT, got {url!r}")
        self.url = url.rstrip("/")
        self.retries, self.backoff = max(0, int(retries)), float(backoff)
        headers = {"Accept": "application/json", "User-Agent": "clients.simulate"}
        if api_key:
            headers["Authorization"] = f"Bearer {api_key}"
        self._http = _Connection(self.url, timeout, headers)

    def close(self) -> None:
        self._http.close()

    def __enter__(self) -> ServiceClient:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    # ------------------------------------------------------------------ transport
    def request(self, method: str, path: str, *, what: str, json_body: Any = None,
                params: dict | None = None) -> Any:
        """Send a request, retrying what could not reach the service; return the JSON body.

        Raises :class:`ClientError`: EXIT_UNREACHABLE when the service stays unreachable,
        EXIT_REJECTED for an error answer (with the service's ``detail``).
        """
        body = None if json_body is None else json.dumps(json_body,
                                                         separators=(",", ":")).encode()
        last = ""
        for attempt in range(self.retries + 1):
            if attempt:
                time.sleep(self.backoff * 2 ** (attempt - 1))
            try:
                status, data = self._http.request(method, path, body, params)
            except TimeoutError:
                last = "timed out"
                continue
            except OSError as exc:
                last = (exc.strerror or _one_line(exc)).lower()
                continue
            except http.client.HTTPException as exc:
                last = f"bad HTTP answer: {_one_line(exc)}"
                continue
            if status in _RETRY_STATUS:
                last = f"HTTP {status}: {self._detail(data)}"
                continue
            if status >= 400:
                detail = self._detail(data)
                verb = "failed on" if status >= 500 else "rejected"
                raise ClientError(f"the service {verb} {what} (HTTP {status}): {detail}",
                                  EXIT_REJECTED, status=status, detail=detail)
            try:
                return json.loads(data)
            except ValueError:
                raise ClientError(f"the service answered {what} with something that is not "
                                  f"JSON (HTTP {status})", EXIT_UNREACHABLE) from None
        tries = self.retries + 1
        raise ClientError(f"cannot reach the allocation service at {self.url} ({last}; "
                          f"{tries} attempt{'s' * (tries != 1)})", EXIT_UNREACHABLE)

    @staticmethod
    def _detail(data: bytes) -> str:
        try:
            return format_detail(json.loads(data))
        except ValueError:
            return " ".join(data.decode(errors="replace").split())[:200] or "(empty body)"

    # ------------------------------------------------------------------ routes
    def health(self) -> Any:
        try:
            return self.request("GET", "/healthz", what="GET /healthz")
        except ClientError as err:
            if err.code == EXIT_REJECTED:  # something answers there, but not our service
                raise ClientError(f"{self.url} does not look like the allocation service "
                                  f"({err})", EXIT_UNREACHABLE) from None
            raise

    def models(self) -> list[dict]:
        body = self.request("GET", "/v1/models", what="GET /v1/models")
        items = body.get("models", body) if isinstance(body, dict) else body
        if not isinstance(items, list):
            raise ClientError("GET /v1/models: expected a list of models", EXIT_REJECTED)
        return [m if isinstance(m, dict) else {"id": str(m)} for m in items]

    def card(self, model_id: str) -> dict:
        """The model's card (``GET /v1/models/{id}`` answers ``{"id", "card", "stability"}``)."""
        path = f"/v1/models/{quote(model_id, safe='')}"
        try:
            body = self.request("GET", path, what=f"GET {path}")
        except ClientError as err:
            if err.status == 404:
                raise ClientError(f"model {model_id!r} is not served by {self.url}: "
                                  f"{err.detail}", EXIT_REJECTED, status=404,
                                  detail=err.detail) from None
            raise
        card = body.get("card", body) if isinstance(body, dict) else None
        if not isinstance(card, dict):
            raise ClientError(f"GET {path}: expected a model card object", EXIT_REJECTED)
        return card

    def allocate(self, model_id: str, aoi: np.ndarray, csi: np.ndarray, slot: int,
                 policy: str | None = None) -> dict:
        path = f"/v1/models/{quote(model_id, safe='')}/allocate"
        body = {"aoi": aoi.tolist(), "csi": csi.tolist(), "slot": int(slot)}
        params = {"policy": policy} if policy else None
        what = f"the allocation request of slot {slot}" + (f" (policy {policy})" if policy else "")
        return self.request("POST", path, json_body=body, params=params, what=what)


def allocation_from_response(body: Any, scenario: int, n_sensors: int, n_channels: int,
                             p_max: float) -> tuple[Allocation, np.ndarray]:
    """Rebuild the :class:`core.mapping.Allocation` of an allocate answer and check it.

    Returns the allocation and the service's predicted ``failure_probability`` (N,).
    Raises :class:`ClientError` (EXIT_REJECTED) naming the field that breaks the contract.
    """
    n, m = n_sensors, n_channels

    def field(name):
        if not isinstance(body, dict) or name not in body:
            raise ClientError(f"the service's allocation has no {name!r} field", EXIT_REJECTED)
        return body[name]

    def array(name, shape, dtype=np.float64):
        try:
            value = np.asarray(field(name), dtype=dtype)
        except (TypeError, ValueError):
            raise ClientError(f"the service's allocation: {name} is not numeric", EXIT_REJECTED)
        if value.shape != shape:
            raise ClientError(f"the service's allocation: {name} has shape {value.shape}, "
                              f"expected {shape} (N={n}, M={m})", EXIT_REJECTED)
        if dtype is np.float64 and not np.all(np.isfinite(value)):
            raise ClientError(f"the service's allocation: {name} is not finite", EXIT_REJECTED)
        return value

    slack = p_max * (1 + 1e-9)
    failure = array("failure_probability", (n,))
    if scenario == 3:
        power = array("power_w", (n, m))
        if np.any(power < 0) or np.any(power.sum(-1) > slack):
            raise ClientError("the service's allocation: power_w must be >= 0 with a total "
                              f"<= p_max = {p_max:.4g} W per sensor", EXIT_REJECTED)
        return Allocation(None, power), failure
    channel = array("channel", (n,), dtype=np.float64)
    if np.any(channel != np.round(channel)) or np.any(channel < -1) or np.any(channel >= m):
        raise ClientError(f"the service's allocation: channel entries must be -1 or "
                          f"0..{m - 1}", EXIT_REJECTED)
    channel = channel.astype(np.int64)
    power = array("power_w", (n,))
    if np.any(power < 0) or np.any(power > slack):
        raise ClientError(f"the service's allocation: power_w must be in [0, {p_max:.4g}] W",
                          EXIT_REJECTED)
    if scenario == 1:
        used = channel[channel >= 0]
        if len(np.unique(used)) != len(used):
            raise ClientError("the service's allocation: two sensors share a channel in "
                              "scenario 1 (OMA)", EXIT_REJECTED)
    return Allocation(channel, power), failure


class RemotePolicy:
    """A policy answered by the service: the model's actor, or a baseline (``?policy=``)."""

    def __init__(self, name: str, client: ServiceClient, model_id: str, scenario: int,
                 n_sensors: int, n_channels: int, p_max: float, baseline: str | None = None):
        self.name, self.client, self.model_id, self.baseline = name, client, model_id, baseline
        self.source = "service: " + ("baseline" if baseline else "the model's actor")
        self._shape = (scenario, n_sensors, n_channels, p_max)
        self.latency_ms: float | None = None  # of the last request
        self.failure: np.ndarray | None = None  # the service's prediction, last request

    def allocate(self, aoi: np.ndarray, csi: np.ndarray, slot: int) -> Allocation:
        start = time.perf_counter()
        body = self.client.allocate(self.model_id, np.minimum(aoi, MAX_AOI), csi, slot,
                                    self.baseline)
        self.latency_ms = (time.perf_counter() - start) * 1e3
        allocation, self.failure = allocation_from_response(body, *self._shape)
        return allocation


#: The model ``make demo`` drives: the clients' default where the service serves it.
DEFAULT_MODEL = "hard-s2-n10-m5"


def choose_model(models: list[dict], wanted: str | None) -> str:
    """The model to drive among ``GET /v1/models``' rows: ``wanted`` if given, else
    :data:`DEFAULT_MODEL` if served, else the only usable model; otherwise a ClientError
    that lists them (a silent pick among many would drive a model nobody chose)."""
    if wanted:
        return wanted
    usable = sorted(str(m["id"]) for m in models if m.get("available", True) and m.get("id"))
    if DEFAULT_MODEL in usable:
        return DEFAULT_MODEL
    if len(usable) == 1:
        return usable[0]
    if not usable:
        raise ClientError("the service serves no usable model", EXIT_REJECTED)
    shown = ", ".join(usable[:12]) + (", ..." if len(usable) > 12 else "")
    raise ClientError(f"--model: the service serves {len(usable)} models and not the default "
                      f"{DEFAULT_MODEL}; give one of: {shown}", EXIT_ERROR)


def check_card(card: dict, model_id: str):
    """The model's scenario and validated :class:`core.spec.SystemSpec` from its card.

    Raises :class:`ClientError` (EXIT_SPEC) when the spec is missing or invalid, or when the
    card's ``n_sensors`` / ``n_channels`` disagree with the spec.
    """
    from pydantic import ValidationError

    from core.spec import SystemSpec, error_summary

    scenario = card.get("scenario")
    try:
        check_scenario(scenario)
    except ValueError as exc:
        raise ClientError(f"model {model_id!r}: card: {exc}", EXIT_SPEC) from None
    system = card.get("system")
    if not isinstance(system, dict):
        raise ClientError(f"model {model_id!r}: its card carries no system spec "
                          "(field 'system')", EXIT_SPEC)
    try:
        spec = SystemSpec.model_validate(system)
    except ValidationError as err:
        raise ClientError(f"model {model_id!r}: invalid system spec: system."
                          f"{error_summary(err)}", EXIT_SPEC) from None
    want = {"n_sensors": spec.n_sensors, "n_channels": spec.n_channels}
    for key, value in want.items():
        got = card.get(key, value)
        if not isinstance(got, int) or isinstance(got, bool) or got != value:
            raise ClientError(
                f"model {model_id!r}: its card says N={card.get('n_sensors')!r}, "
                f"M={card.get('n_channels')!r} but its system spec has N={spec.n_sensors}, "
                f"M={spec.n_channels}", EXIT_SPEC)
    if not (math.isfinite(spec.radio.p_max_w) and spec.radio.p_max_w > 0):
        raise ClientError(f"model {model_id!r}: p_max must be positive", EXIT_SPEC)
    return int(scenario), spec
