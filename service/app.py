"""The allocation service: ``uvicorn service.app:app`` (DESIGN, "Service API").

Routes: ``GET /healthz`` (and ``HEAD``), ``GET /metrics``, ``GET /v1/models``, ``GET
/v1/models/{id}``, ``DELETE /v1/models/{id}`` (a baked model), ``POST
/v1/models/{id}/allocate``, ``POST /v1/models/{id}/allocate/batch`` (both with
``?policy=actor|round_robin|greedy|persistent``), ``POST /v1/models/reload`` and ``POST
/v1/models`` (bake a generalist for a new system, ``core.bake``, in a child process:
``service.bake_job``). The OpenAPI page at ``/docs`` documents every field with its units.

Performance choices (measured, see benchmarks/service_latency.py): routes are ``async def`` and
compute inline (a small decision takes well under a millisecond, less than a threadpool hop),
except requests above a work threshold (states x N x M, setting ``offload_work``), computed in
a bounded pool of worker threads so the event loop keeps serving (a batch among them split
into parts decided at once on as many threads);
bodies are parsed by pydantic's JSON parser and responses written by orjson from numpy;
onnxruntime runs one thread per session (scale with ``--workers``); uvicorn's access log is off
unless ``ALLOCATOR_ACCESS_LOG=true``; the two allocate routes are FastAPI routes (documented as
any other) whose handler does their checks itself, without FastAPI's per-request dependency
solving (:class:`AllocateRoute`).
"""

from __future__ import annotations

import asyncio
import contextlib
import functools
import inspect
import logging
import secrets
import shutil
import time
from concurrent.futures import ThreadPoolExecutor
from enum import Enum
from pathlib import Path as FilePath
from typing import Annotated

import fastapi_offline
import numpy as np
import orjson
from fastapi import APIRouter, Depends, FastAPI, Path, Query, Request
from fastapi.routing import APIRoute
from fastapi.exceptions import RequestValidationError
from fastapi.openapi.docs import get_redoc_html, get_swagger_ui_html
from pydantic import TypeAdapter, ValidationError
from prometheus_client import CONTENT_TYPE_LATEST, generate_latest
from anyio import CapacityLimiter, to_thread
from starlette.concurrency import run_in_threadpool
from starlette.middleware import Middleware
from starlette.requests import ClientDisconnect
from starlette.responses import HTMLResponse, Response
from starlette.staticfiles import StaticFiles
from threadpoolctl import threadpool_limits

from core import __version__, kernels
from core.artifact import (TooManyModels, publish, remove_leftovers, remove_model,
                           staging_folder)
from core.policies import POLICIES
from service import bake_job
from service.bakery import BakeBusy, Bakery, BakeTimeout
from service.errors import ApiError, short
from service.middleware import (BodyLimitMiddleware, BodyTimeout, BodyTooLarge, Metrics,
                                MetricsMiddleware, too_large_body)
from service.registry import LoadedModel, Registry, load_registry
from service.schemas import (AllocateRequest, AllocateResponse, BakeRequest, BakeResponse,
                             BatchAllocateRequest, BatchAllocateResponse, DeleteResponse,
                             ErrorResponse, Health, ModelDetail, ModelList, ReloadResponse, REF,
                             REQUEST_MODELS, body_schema, field_path, parse_body)
from service.settings import Settings, get_settings

log = logging.getLogger("service")

_NUMPY = orjson.OPT_SERIALIZE_NUMPY


class JSONBytes(Response):
    """A JSON response from bytes, or from any object orjson writes (numpy arrays included)."""

    media_type = "application/json"

    def render(self, content) -> bytes:
        return content if isinstance(content, bytes) else orjson.dumps(content, option=_NUMPY)


PolicyName = Enum("PolicyName", {p: p for p in POLICIES}, type=str)
PolicyName.__doc__ = "The allocation policy: the model's actor, or a core.policies baseline."


def _error(status: int, description: str) -> dict:
    return {status: {"model": ErrorResponse, "description": description}}


AUTH_ERRORS = _error(401, "Missing or wrong API key (when the service has one).")
MODEL_ERRORS = {**AUTH_ERRORS, **_error(404, "Unknown or unavailable model.")}
POST_ERRORS = {**_error(408, "The request body was not received in time."),
               **_error(415, "Content-Type is not application/json.")}
ALLOCATE_ERRORS = {**MODEL_ERRORS, **POST_ERRORS, **_error(413, "Request body too large."),
                   **_error(422, "Invalid state (the message names the field).")}


# -- dependencies ----------------------------------------------------------------------------
async def get_registry(request: Request) -> Registry:
    """The registry of the moment (taken once per request: a reload never changes it mid-way).

    The allocate routes (:class:`AllocateRoute`) call it, or its override, themselves.
    """
    return request.app.state.registry


RegistryDep = Annotated[Registry, Depends(get_registry)]


def check_api_key(request: Request) -> None:
    """Every /v1 route of an app with an API key: ``Authorization: Bearer <key>``."""
    key = request.app.state.settings.api_key
    header = request.headers.get("authorization", "")
    scheme, _, given = header.partition(" ")
    if scheme.lower() != "bearer":
        raise ApiError(401, "Authorization", "missing API key (expected 'Bearer <key>')",
                       headers={"WWW-Authenticate": "Bearer"})
    if not secrets.compare_digest(given.strip().encode(), key.get_secret_value().encode()):
        raise ApiError(401, "Authorization", "wrong API key",
                       headers={"WWW-Authenticate": "Bearer"})


def check_json(request: Request) -> None:
    """POST routes take ``application/json`` only.

    Browsers send a cross-origin POST of ``text/plain`` or a form without a preflight: were it
    accepted, any web page could make a visitor's browser reload or bake on a keyless service.
    """
    given = request.headers.get("content-type")
    if given is None or given.partition(";")[0].strip().lower() != "application/json":
        raise ApiError(415, "Content-Type", "expected application/json, got "
                                            f"{'none' if given is None else short(given, 60)}")


def check_single_query_values(request: Request) -> None:
    """Every query parameter at most once: FastAPI would silently keep the last value."""
    if request.scope["query_string"]:
        params = request.query_params
        if len(params.multi_items()) != len(params):
            twice = next(k for k in params if len(params.getlist(k)) > 1)
            raise ApiError(422, short(twice, 40).strip("'"), "given more than once in the "
                                                               "query; give it once")


# As FastAPI dependencies (async: a plain ``def`` one would run in the threadpool). The key is
# attached only when one is set, so that a keyless service pays nothing for it.
async def require_api_key(request: Request) -> None:
    check_api_key(request)


async def require_json(request: Request) -> None:
    check_json(request)


async def single_query_values(request: Request) -> None:
    check_single_query_values(request)


JSON_BODY = [Depends(require_json)]
ModelId = Annotated[str, Path(description="Model id, as listed by GET /v1/models.")]
PolicyQuery = Annotated[PolicyName, Query(description="'actor' (default): the model's exported "
                                          "actor; or a baseline of core.policies.")]


# -- routes ----------------------------------------------------------------------------------
root = APIRouter()
v1 = APIRouter(prefix="/v1")


@root.get("/healthz", response_model=Health, tags=["service"])
async def healthz(registry: RegistryDep) -> Response:
    """Liveness: the process serves; how many models it has (``HEAD`` too, for load
    balancers)."""
    return JSONBytes({"status": "ok", "models_available": len(registry.models),
                      "models_unavailable": len(registry.unavailable)})


root.add_api_route("/healthz", healthz, methods=["HEAD"], include_in_schema=False)


#: /metrics on its own router: it lists the model ids and their traffic, so it follows the API
#: key unless the setting metrics_public says otherwise.
metrics_router = APIRouter()


@metrics_router.get("/metrics", tags=["service"], response_class=Response, responses={
    **AUTH_ERRORS, 200: {"content": {"text/plain": {}}, "description": "Prometheus text."}})
async def metrics(request: Request) -> Response:
    """Prometheus metrics: requests, errors and latency by route and model; decisions."""
    return Response(generate_latest(request.app.state.metrics.registry),
                    media_type=CONTENT_TYPE_LATEST)


@v1.get("/models", response_model=ModelList, responses=AUTH_ERRORS, tags=["models"])
async def list_models(registry: RegistryDep) -> Response:
    """Every model folder: what each serves, or why it was skipped."""
    return JSONBytes(registry.list_json)


@v1.post("/models/reload", response_model=ReloadResponse,
         responses={**AUTH_ERRORS, **POST_ERRORS}, dependencies=JSON_BODY, tags=["models"])
async def reload_models(request: Request) -> Response:
    """Load the models folder again and swap the registry atomically.

    Loading runs in a worker thread: requests keep being served by the old registry until the
    new one replaces it in a single assignment.
    """
    registry, seconds = await _reload(request.app)
    return JSONBytes({**orjson.loads(registry.list_json), "seconds": seconds})


async def _reload(app: FastAPI) -> tuple[Registry, float]:
    async with app.state.reload_lock:
        start = time.perf_counter()
        registry = await run_in_threadpool(load_registry, app.state.settings,
                                           app.state.registry)
        app.state.registry = registry
        seconds = time.perf_counter() - start
    log.info("reloaded %d models (%d unavailable) in %.2f s", len(registry.models),
             len(registry.unavailable), seconds)
    return registry, seconds


BAKE_ERRORS = {**AUTH_ERRORS, **POST_ERRORS, **_error(404, "Unknown generalist."),
               **_error(409, "A model of that id exists."), **_error(413, "Body too large."),
               **_error(422, "Invalid request or system spec, a system above the bake size "
                             "settings, or a bake past bake_timeout_s (the message names the "
                             "field)."),
               **_error(503, "Every bake worker stayed busy for bake_timeout_s."),
               **_error(507, "max_models baked models exist: DELETE one first.")}


@v1.post("/models", response_model=BakeResponse, status_code=201, responses=BAKE_ERRORS,
         openapi_extra=body_schema(BakeRequest), dependencies=JSON_BODY, tags=["models"])
async def bake_model(request: Request, registry: RegistryDep) -> Response:
    """Bake a generalist for a new system: a servable model in seconds, with no training.

    Request body: ``BakeRequest`` (``generalist``, ``system``, optional ``id``). The system's
    constants go into the generalist's graph (``core.bake``), in a bake worker process
    (``service.bakery``, reused between bakes) with a deadline (setting ``bake_timeout_s``)
    and size bounds (``bake_max_*``); the model folder appears whole or not at all, then the
    registry loads it. The card is not evaluated here (``python -m training.export
    --generalist ... --system ...`` evaluates it beside the baselines).
    """
    app, settings = request.app, request.app.state.settings
    body = await request.body()
    if registry.n_baked() >= settings.max_models:
        raise _too_many(settings.max_models)
    staging = await run_in_threadpool(staging_folder, registry.models_dir, "bake")
    try:
        start = time.perf_counter()
        model_id = await _bake_in_worker(app, registry, staging, body)
        bake_s = time.perf_counter() - start
        try:
            await run_in_threadpool(functools.partial(publish, staging, model_id,
                                                      max_baked=settings.max_models))
        except FileExistsError:
            raise ApiError(409, "id", f"model {model_id!r} already exists") from None
        except TooManyModels as exc:
            raise _too_many(exc.limit) from None
    finally:
        await run_in_threadpool(shutil.rmtree, staging, True)  # gone already once published
    registry, reload_s = await _reload(app)
    if model_id not in registry.models:  # never expected of a fresh bake: say why, remove it
        reason = registry.unavailable.get(model_id, "not loaded")
        await run_in_threadpool(remove_model, registry.models_dir, model_id)
        await _reload(app)
        raise ApiError(422, "system", f"the baked model cannot be served: {reason}")
    log.info("baked %s in %.2f s", model_id, bake_s)
    return JSONBytes({**registry.models[model_id].summary(), "bake_s": bake_s,
                      "reload_s": reload_s}, status_code=201)


def _too_many(limit: int) -> ApiError:
    return ApiError(507, "id", f"{limit} baked models exist (setting max_models): delete one "
                               "with DELETE /v1/models/{id} first")


async def _bake_in_worker(app: FastAPI, registry: Registry, staging, body: bytes) -> str:
    """Bake ``body`` in a bake worker; the new model's id, its files in ``staging``."""
    settings = app.state.settings
    generalists = {k: registry.models_dir / k for k in registry.generalists}
    try:
        result = await app.state.bakery.bake(bake_job.job(settings, generalists, staging) + body)
    except BakeBusy:
        raise ApiError(503, "body", f"every bake worker (setting bake_workers = "
                                    f"{settings.bake_workers}) stayed busy for "
                                    f"{settings.bake_timeout_s:g} s; retry later",
                       headers={"Retry-After": "10"}) from None
    except BakeTimeout:
        raise ApiError(422, "system", f"the bake did not finish within "
                                      f"{settings.bake_timeout_s:g} s (setting bake_timeout_s)"
                       ) from None
    if "status" in result:
        raise ApiError(result["status"], result["field"], result["detail"].partition(": ")[2],
                       errors=result.get("errors"))
    return result["id"]


DELETE_ERRORS = {**MODEL_ERRORS, **_error(403, "A model that was not baked (setting "
                                               "allow_delete_shipped), or a generalist.")}


@v1.delete("/models/{model_id}", response_model=DeleteResponse, responses=DELETE_ERRORS,
           tags=["models"])
async def delete_model(model_id: ModelId, request: Request, registry: RegistryDep) -> Response:
    """Remove a baked model: its folder goes at once, and every worker stops serving it.

    Models that were not baked (shipped or exported) are refused unless the setting
    ``allow_delete_shipped`` is true; generalists always are.
    """
    if model_id in registry.generalists:
        raise ApiError(403, "model_id", f"{model_id!r} is a generalist: remove its folder by "
                                        "hand if you mean it")
    if model_id not in registry.models and model_id not in registry.unavailable:
        registry.get(model_id)  # the 404 naming the field
    if not registry.baked(model_id) and not request.app.state.settings.allow_delete_shipped:
        raise ApiError(403, "model_id", f"{model_id!r} was not baked: deleting shipped models "
                                        "needs the setting allow_delete_shipped")
    try:
        await run_in_threadpool(remove_model, registry.models_dir, model_id)
    except FileNotFoundError:  # removed by another worker meanwhile
        raise ApiError(404, "model_id", f"model {model_id!r} does not exist") from None
    registry, seconds = await _reload(request.app)
    return JSONBytes({"id": model_id, "deleted": True, "reload_s": seconds})


@v1.get("/models/{model_id}", response_model=ModelDetail, tags=["models"], responses={
    **MODEL_ERRORS, **_error(405, "GET /v1/models/reload: reload is POST only.")})
async def get_model(model_id: ModelId, registry: RegistryDep) -> Response:
    """A model's card (with its full system spec) and the stability report of that system."""
    if model_id == "reload":  # the path of POST /v1/models/reload, which this route shadows
        raise ApiError(405, "method", "reload is POST /v1/models/reload",
                       headers={"Allow": "POST"})
    return JSONBytes(registry.get(model_id).detail_json)


ALLOCATE_PATH = "/v1/models/{model_id}/allocate"
BATCH_PATH = ALLOCATE_PATH + "/batch"


class AllocateRoute(APIRoute):
    """An allocate route: documented by FastAPI like any other (its endpoint's signature and
    the router's dependencies make its OpenAPI), served by a plain handler that runs the same
    checks in the same order, with none of FastAPI's per-request dependency solving (what that
    saves: README, "Service latency"): the query once (:func:`check_single_query_values`),
    the API key when one is set (:func:`check_api_key`), the Content-Type (:func:`check_json`),
    the policy, the model (``get_registry`` or its override)."""

    def get_route_handler(self):
        batch = self.path.endswith("/batch")

        async def handler(request: Request) -> Response:
            check_single_query_values(request)
            if request.app.state.settings.api_key is not None:
                check_api_key(request)
            check_json(request)
            policy = _policy_of(request)
            registry = await _registry_of(request)
            return await _allocate(request, registry.get(request.path_params["model_id"]),
                                   policy, batch)
        return handler


async def _registry_of(request: Request) -> Registry:
    """:func:`get_registry`, or its override (one that takes no parameters), for a handler
    that does not solve dependencies."""
    override = request.app.dependency_overrides.get(get_registry)
    if override is None:
        return request.app.state.registry
    value = override()
    return await value if inspect.isawaitable(value) else value


async def allocate(model_id: ModelId, request: Request, registry: RegistryDep,
                   policy: PolicyQuery = PolicyName.actor) -> Response:
    """Allocate one slot: channels and powers, exact failure probabilities, expected cost.

    Request body: ``AllocateRequest`` (``aoi`` [N], ``csi`` [N][M], optional ``slot``).
    """
    return await _allocate(request, registry.get(model_id), policy.value, batch=False)


async def allocate_batch(model_id: ModelId, request: Request, registry: RegistryDep,
                         policy: PolicyQuery = PolicyName.actor) -> Response:
    """Allocate B independent slots in one vectorised call (onnxruntime and core batched).

    Request body: ``BatchAllocateRequest`` (``aoi`` [B][N], ``csi`` [B][N][M], ``slot``).
    """
    return await _allocate(request, registry.get(model_id), policy.value, batch=True)


for _path, _endpoint, _response, _body in (
        (ALLOCATE_PATH, allocate, AllocateResponse, AllocateRequest),
        (BATCH_PATH, allocate_batch, BatchAllocateResponse, BatchAllocateRequest)):
    v1.add_api_route(_path.removeprefix("/v1"), _endpoint, methods=["POST"],
                     response_model=_response, responses=ALLOCATE_ERRORS,
                     openapi_extra=body_schema(_body), dependencies=JSON_BODY,
                     tags=["allocate"], route_class_override=AllocateRoute)
# the allocate routes are matched first: every request walks the routes in order, and these
# are the hot path (the other /v1 paths have other segment counts, so none can shadow them)
v1.routes.sort(key=lambda route: not isinstance(route, AllocateRoute))


async def _allocate(request: Request, model: LoadedModel, policy: str, batch: bool) -> Response:
    if batch:
        states = _bound_batch(request.app.state.settings, model, await request.body())
        return await _serve(request, model, policy, _parse_many, _respond_many, states)
    return await _serve(request, model, policy, _parse_one, _respond_one, 1)


_POLICY = TypeAdapter(PolicyName)


def _policy_of(request: Request) -> str:
    """The ``policy`` query parameter, checked as FastAPI checks ``PolicyQuery``."""
    given = request.query_params.get("policy") if request.scope["query_string"] else None
    if given is None:
        return PolicyName.actor.value
    try:
        return _POLICY.validate_python(given).value
    except ValidationError as err:
        raise RequestValidationError([{**e, "loc": ("query", "policy")}
                                      for e in err.errors(include_url=False)]) from None


def _bound_batch(settings: Settings, model: LoadedModel, body: bytes) -> int:
    """The number of states B of a batch body, bounded by max_batch and max_batch_work before
    the parse (a 4 MB body costs ~1 s of it, then a 422 anyway).

    A valid batch of B states holds ``2 + B (N + 2)`` brackets (one per aoi row, one per csi
    state and row, the two outer lists; one more for a list of slots): counting them, at
    memory speed, gives B exactly. An invalid body that only looks large is a 422 either way.
    """
    states = max(1, (body.count(b"[") - 2) // (model.n_sensors + 2))
    if states > settings.max_batch:
        raise ApiError(422, "aoi", f"at most {settings.max_batch} states per batch (setting "
                                   f"max_batch), got {states}")
    size = model.n_sensors * model.n_channels
    if states * size > settings.max_batch_work:
        raise ApiError(422, "aoi", f"at most {settings.max_batch_work // size} states per "
                                   f"batch for model {model.id!r} (setting max_batch_work = "
                                   f"{settings.max_batch_work} states x N x M), got {states}")
    return states


async def _serve(request: Request, model: LoadedModel, policy: str, parse, respond,
                 states: int) -> Response:
    """Parse, decide, respond: inline for small requests, in a worker thread of the bounded
    pool (setting compute_threads) for those of more than offload_work states x N x M.

    Inline work never waits: a request whose AoI lies beyond the model's cost table (first
    use of a large AoI) has the table extended in a worker thread first.
    """
    app = request.app
    body = await request.body()
    if _offloaded(app, model, states):
        return await to_thread.run_sync(lambda: respond(app, model, policy,
                                                        parse(app, model, body)),
                                        limiter=app.state.compute_limiter)
    state = parse(app, model, body)
    tau_max = int(state[1].max()) + 1
    if not model.costs.covers(tau_max):
        await run_in_threadpool(model.costs.reserve, tau_max)
    return respond(app, model, policy, state)


def _offloaded(app: FastAPI, model: LoadedModel, states: int) -> bool:
    """Whether a request of ``states`` states is parsed and decided in a worker thread."""
    return states * model.n_sensors * model.n_channels > app.state.settings.offload_work


def _parse_one(app: FastAPI, model: LoadedModel, body: bytes):
    req = parse_body(AllocateRequest, body)
    aoi, csi = model.state_arrays(req.aoi, req.csi, batch=False)
    return req.slot, aoi, csi


def _respond_one(app: FastAPI, model: LoadedModel, policy: str, state) -> Response:
    slot, aoi, csi = state
    d = model.decide(aoi, csi, slot, policy)
    app.state.metrics.decisions.labels(model.id, policy).inc()
    channel = d.allocation.channel
    return JSONBytes({
        "model": model.id, "scenario": model.scenario, "policy": policy, "slot": slot,
        "channel": None if channel is None else channel[0],
        "power_w": d.allocation.power[0], "failure_probability": d.failure[0],
        "expected_cost": float(d.expected_cost[0])})


def _parse_many(app: FastAPI, model: LoadedModel, body: bytes):
    req = parse_body(BatchAllocateRequest, body)
    aoi, csi = model.state_arrays(req.aoi, req.csi, batch=True)
    slot = req.slot
    if isinstance(slot, list):
        if len(slot) != len(aoi):
            raise ApiError(422, "slot", f"expected one int or {len(aoi)} ints (one per state), "
                                        f"got {len(slot)}")
        slot = np.array(slot, dtype=np.int64)
    return slot, aoi, csi


def _respond_many(app: FastAPI, model: LoadedModel, policy: str, state) -> Response:
    slot, aoi, csi = state
    if _offloaded(app, model, len(aoi)):  # in a worker thread (_serve): split it
        d = model.decide(aoi, csi, slot, policy, parts=app.state.settings.compute_threads,
                         map_fn=app.state.decide_pool.map)
    else:
        d = model.decide(aoi, csi, slot, policy)
    app.state.metrics.decisions.labels(model.id, policy).inc(len(aoi))
    return JSONBytes({
        "model": model.id, "scenario": model.scenario, "policy": policy,
        "channel": d.allocation.channel, "power_w": d.allocation.power,
        "failure_probability": d.failure, "expected_cost": d.expected_cost})


# -- documentation pages, self-hosted --------------------------------------------------------
#: Swagger UI's and ReDoc's files, as the fastapi-offline package ships them. FastAPI's default
#: pages load them (and Google's fonts) from public CDNs: blank on a plant network.
DOCS_ASSETS = FilePath(fastapi_offline.__file__).parent / "static"
ASSETS_URL = "/docs-assets"
docs = APIRouter(include_in_schema=False)


def _docs_page(render, title: str, **assets: str):
    """A route rendering FastAPI's page ``render`` with its ``assets`` (url argument -> file)."""
    async def page(request: Request) -> HTMLResponse:
        base = request.scope.get("root_path", "").rstrip("/")
        urls = {arg: f"{base}{ASSETS_URL}/{name}" for arg, name in assets.items()}
        return render(openapi_url=base + request.app.openapi_url,
                      title=f"{request.app.title} - {title}", **urls)
    return page


docs.add_api_route("/docs", _docs_page(
    # Swagger UI sends the schema to its public validator unless told not to
    functools.partial(get_swagger_ui_html, swagger_ui_parameters={"validatorUrl": None}),
    "Swagger UI", swagger_js_url="swagger-ui-bundle.js", swagger_css_url="swagger-ui.css",
    swagger_favicon_url="favicon.png"))
docs.add_api_route("/redoc", _docs_page(
    functools.partial(get_redoc_html, with_google_fonts=False), "ReDoc",
    redoc_js_url="redoc.standalone.js", redoc_favicon_url="favicon.png"))

#: ReDoc's footer loads its maker's logo from a CDN: that one URL, made an empty image.
REDOC_LOGO = b"https://cdn.redoc.ly/redoc/logo-mini.svg"


@functools.cache
def _redoc_js() -> bytes:
    return (DOCS_ASSETS / "redoc.standalone.js").read_bytes().replace(REDOC_LOGO, b"data:,")


@docs.get(f"{ASSETS_URL}/redoc.standalone.js")
async def redoc_js() -> Response:
    return Response(_redoc_js(), media_type="text/javascript")


# -- errors ----------------------------------------------------------------------------------
async def _api_error(request: Request, exc: ApiError) -> Response:
    return JSONBytes(exc.body(), status_code=exc.status, headers=exc.headers)


async def _validation_error(request: Request, exc: RequestValidationError) -> Response:
    """FastAPI's own checks (query and path parameters): the same body as every other 4xx."""
    errors = [{"field": field_path(_strip_location(e.get("loc", ()))),
               "message": e.get("msg", "invalid"), "type": e.get("type", "value_error")}
              for e in exc.errors()[:20]]
    if not errors:  # pragma: no cover - FastAPI always reports at least one
        errors = [{"field": "body", "message": "invalid request", "type": "value_error"}]
    first = errors[0]
    return JSONBytes({"detail": f"{first['field']}: {first['message']}", "field": first["field"],
                      "errors": errors}, status_code=422)


def _strip_location(loc) -> tuple:
    loc = tuple(loc)
    return loc[1:] if loc and loc[0] in ("query", "path", "header", "cookie", "body") else loc


async def _body_too_large(request: Request, exc: BodyTooLarge) -> Response:
    return JSONBytes(too_large_body(exc.limit), status_code=413, headers={"connection": "close"})


async def _body_timeout(request: Request, exc: BodyTimeout) -> Response:
    return JSONBytes({"detail": f"body: not complete within {exc.seconds:g} s of the headers "
                                "(setting body_timeout_s)", "field": "body"}, status_code=408,
                     headers={"connection": "close"})


async def _client_gone(request: Request, exc: ClientDisconnect) -> Response:
    """A client that hung up mid-body: nobody reads the answer, and it is not the service's
    error (a 500 here let any client inflate the error rate and the logs)."""
    log.info("client left during the body of %s %s", request.method, request.url.path)
    return Response(status_code=499)  # nginx's "client closed request"; never sent


async def _unexpected(request: Request, exc: Exception) -> Response:
    log.exception("unexpected error on %s %s", request.method, request.url.path)
    return JSONBytes({"detail": "internal error", "field": None}, status_code=500)


# -- the app ---------------------------------------------------------------------------------
@contextlib.asynccontextmanager
async def lifespan(app: FastAPI):
    settings: Settings = app.state.settings
    if not settings.access_log:
        # What uvicorn's --no-access-log does; its protocols check for handlers per connection.
        access = logging.getLogger("uvicorn.access")
        access.handlers = []
        access.propagate = False
    with contextlib.ExitStack() as stack:
        if settings.blas_threads is not None:
            stack.enter_context(threadpool_limits(settings.blas_threads, user_api="blas"))
        kernels.warm()  # from numba's cache: no request pays for a compilation
        for name in remove_leftovers(settings.models_dir, 2 * settings.bake_timeout_s):
            log.warning("removed %s, left in the models folder by a process that died", name)
        app.state.registry = load_registry(settings)
        app.state.reload_lock = asyncio.Lock()
        app.state.compute_limiter = CapacityLimiter(settings.compute_threads)
        app.state.decide_pool = stack.enter_context(ThreadPoolExecutor(
            settings.compute_threads, thread_name_prefix="decide"))
        app.state.bakery = Bakery(settings.bake_workers, settings.bake_timeout_s)
        log.info("serving %d models from %s (%d unavailable)", len(app.state.registry.models),
                 settings.models_dir, len(app.state.registry.unavailable))
        watcher = (None if settings.watch_interval_s is None
                   else asyncio.create_task(_watch(app, settings.watch_interval_s)))
        try:
            yield
        finally:
            if watcher is not None:
                watcher.cancel()
            await app.state.bakery.close()


async def _watch(app: FastAPI, interval: float) -> None:
    """Reload whatever changed in the models folder: how a bake, a delete or a reload on one
    worker process reaches the others (each has its own registry)."""
    while True:
        await asyncio.sleep(interval)
        try:
            if app.state.registry.changed():
                await _reload(app)
        except Exception:  # a watcher that dies would leave this worker stale for good
            log.exception("checking the models folder failed")


def create_app(settings: Settings | None = None) -> FastAPI:
    """A new app (own settings, registry and metrics); ``app`` below uses the environment's."""
    settings = get_settings() if settings is None else settings
    metrics_ = Metrics()
    app = FastAPI(
        title="Remote-estimation radio resource allocator",
        version=__version__,
        description="Per-slot channel and power allocation for wireless remote state estimation "
                    "by exported DRL actors (ONNX), with the exact decoding failure "
                    "probabilities and the expected next-slot estimation cost. Stateless: every "
                    "request carries the whole state (AoI and CSI).",
        lifespan=lifespan,
        docs_url=None, redoc_url=None,  # self-hosted below
        middleware=[Middleware(MetricsMiddleware, metrics=metrics_),
                    Middleware(BodyLimitMiddleware, max_bytes=settings.max_body_bytes,
                               timeout_s=settings.body_timeout_s)],
        exception_handlers={ApiError: _api_error, RequestValidationError: _validation_error,
                            BodyTooLarge: _body_too_large, BodyTimeout: _body_timeout,
                            ClientDisconnect: _client_gone,
                            Exception: _unexpected},
        dependencies=[Depends(single_query_values)],
    )
    app.state.settings = settings
    app.state.metrics = metrics_
    keyed = [Depends(require_api_key)] if settings.api_key is not None else []
    app.include_router(v1, dependencies=keyed)  # first: it holds the allocate routes
    app.include_router(root)
    app.include_router(docs)
    app.mount(ASSETS_URL, StaticFiles(directory=DOCS_ASSETS), name="docs-assets")
    app.include_router(metrics_router, dependencies=[] if settings.metrics_public else keyed)
    app.openapi = lambda: _openapi(app)
    return app


def _openapi(app: FastAPI) -> dict:
    """FastAPI's schema plus the request models the allocate routes parse themselves."""
    if app.openapi_schema is None:
        schema = FastAPI.openapi(app)
        components = schema.setdefault("components", {})
        for model in REQUEST_MODELS:
            components.setdefault("schemas", {})[model.__name__] = model.model_json_schema(
                ref_template=REF)
        if app.state.settings.api_key is not None:
            components["securitySchemes"] = {"APIKey": {
                "type": "http", "scheme": "bearer",
                "description": "The service's API key (setting ALLOCATOR_API_KEY)."}}
            for path, operations in schema["paths"].items():
                if path.startswith("/v1/") or (path == "/metrics"
                                               and not app.state.settings.metrics_public):
                    for operation in operations.values():
                        operation["security"] = [{"APIKey": []}]
    return app.openapi_schema


app = create_app()
