"""Request and response models of the HTTP API (DESIGN, "Service API"), with units.

Request bodies are parsed by :func:`parse_body` (pydantic's own JSON parser, about 3x faster
than FastAPI's ``json.loads`` + validation at (50, 25)); responses are written with orjson
straight from numpy arrays, and the response models below document them in the OpenAPI page.
"""

from __future__ import annotations

import json
from typing import Annotated, Any, ClassVar, Literal

from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_validator

from core.artifact import MODEL_ID, check_model_id

from core.plant import MAX_AOI
# The range of a channel power gain: the actor sees float32, whose normal range this is well
# inside (a gain of 1e-40 would reach the network as 0).
from core.spec import MAX_GAIN, MIN_GAIN
from core.stability import StabilityReport
from service.errors import ApiError, short

MAX_SLOT = 2**62

Aoi = Annotated[int, Field(ge=0, le=MAX_AOI, strict=True)]
Gain = Annotated[float, Field(ge=MIN_GAIN, le=MAX_GAIN, strict=True, allow_inf_nan=False)]
Slot = Annotated[int, Field(ge=0, le=MAX_SLOT, strict=True)]

AOI_DOC = ("Age of information tau_n of each sensor, in slots: slots since its last delivered "
           f"packet (integers 0..{MAX_AOI}; 0 = delivered this slot).")
CSI_DOC = ("Channel power gains g_nm (linear, not dB; e.g. 1e-8 ... 1e-1), one row per sensor, "
           f"one entry per channel; each in [{MIN_GAIN:g}, {MAX_GAIN:g}].")
SLOT_DOC = "Slot index t (only the round_robin policy uses it: it cycles through the sensors)."
CHANNEL_DOC = ("Channel of each sensor (0-based), -1 = not scheduled; null in scenario 3, "
               "where power_w is a per-channel matrix.")
POWER_DOC = ("Transmit power in watts: one value per sensor (scenarios 1, 2; 0 = silent) or one "
             "row of M per sensor (scenario 3; sum of a row <= p_max).")
FAILURE_DOC = ("Exact probability that each sensor's packet is not decoded this slot "
               "(core.access on the returned allocation and the request's CSI); 1 = silent.")
COST_DOC = ("Expected sum estimation MSE of the next slot, sum_n [(1 - f_n) J_n(1) + f_n "
            "J_n(tau_n + 1)] with J_n(tau) = Tr(f_n^tau(P_bar_n)) (units of the plant states, "
            "squared); null if it overflows a float.")


class _Request(BaseModel):
    model_config = ConfigDict(extra="forbid")
    #: Whether every string of a valid body is one of the model's keys (its values are only
    #: numbers and arrays): then duplicate keys are found by counting them (see parse_body).
    flat: ClassVar[bool] = False


class AllocateRequest(_Request):
    """The state of one slot: every request carries the whole state (the service keeps none)."""

    flat: ClassVar[bool] = True

    aoi: list[Aoi] = Field(description=AOI_DOC + " Length N.", examples=[[1, 3, 2]])
    csi: list[list[Gain]] = Field(description=CSI_DOC + " Shape [N][M].",
                                  examples=[[[1e-3, 1e-5], [1e-2, 1e-6], [1e-4, 1e-4]]])
    slot: Slot = Field(0, description=SLOT_DOC)


class BatchAllocateRequest(_Request):
    """B independent states, decided in one vectorised call (same fields, one leading axis)."""

    flat: ClassVar[bool] = True

    aoi: list[list[Aoi]] = Field(description=AOI_DOC + " Shape [B][N].")
    csi: list[list[list[Gain]]] = Field(description=CSI_DOC + " Shape [B][N][M].")
    slot: Slot | list[Slot] = Field(0, description=SLOT_DOC + " One int for every state, or "
                                    "a list of B ints.")


class AllocateResponse(BaseModel):
    """The real allocation of one slot, its exact failure probabilities and expected cost."""

    model: str = Field(description="Model id.")
    scenario: Literal[1, 2, 3] = Field(description="1 = OMA, 2 = NOMA with SIC per channel, "
                                       "3 = multi-channel NOMA with IRC + multi-round SIC.")
    policy: str = Field(description="'actor' (the model's exported actor, mean action, mapped "
                        "by core.mapping) or the core.policies baseline used.")
    slot: int = Field(description=SLOT_DOC)
    channel: list[int] | None = Field(description=CHANNEL_DOC)
    power_w: list[float] | list[list[float]] = Field(description=POWER_DOC)
    failure_probability: list[float] = Field(description=FAILURE_DOC)
    expected_cost: float | None = Field(description=COST_DOC)


class BatchAllocateResponse(BaseModel):
    """B allocations: the fields of AllocateResponse with a leading batch axis."""

    model: str = Field(description="Model id.")
    scenario: Literal[1, 2, 3] = Field(description="Multiple-access scenario (1, 2 or 3).")
    policy: str = Field(description="'actor' or the core.policies baseline used.")
    channel: list[list[int]] | None = Field(description=CHANNEL_DOC + " Shape [B][N].")
    power_w: list[list[float]] | list[list[list[float]]] = Field(
        description=POWER_DOC + " Shape [B][N] or [B][N][M].")
    failure_probability: list[list[float]] = Field(description=FAILURE_DOC + " Shape [B][N].")
    expected_cost: list[float | None] = Field(description=COST_DOC + " Length B.")


class ModelSummary(BaseModel):
    """One model folder: what it serves, or why it is unavailable."""

    id: str = Field(description="Model id (its folder name in the models folder).")
    available: bool = Field(description="False if the folder was skipped at load.")
    reason: str | None = Field(None, description="Why the folder was skipped (when unavailable).")
    scenario: int | None = Field(None, description="Multiple-access scenario (1, 2 or 3).")
    mapping: str | None = Field(None, description="Action mapping (core.mapping.MAPPINGS): "
                                "'proposed', 'naive', 'assign', 'pack', 'choice' or 'value'.")
    trained_by: str | None = Field(None, description="How the actor was made (the card's "
                                   "'policy': 'ppo', 'dqn', ...); allocate serves it as "
                                   "?policy=actor.")
    n_sensors: int | None = Field(None, description="N, sensors (length of aoi).")
    n_channels: int | None = Field(None, description="M, channels (length of each csi row).")
    virtual_dim: int | None = Field(None, description="D, the actor's output size.")
    baselines: list[str] = Field([], description="Baseline policies served for it (?policy=).")
    version: Any = Field(None, description="Project version that exported it (from the card).")
    reload_error: str | None = Field(None, description="Why the last reload of its folder "
                                     "failed, while its last good version is still served.")


class GeneralistSummary(BaseModel):
    """A generalist checkpoint (``models/generalist-sS``): not served, baked for a system."""

    id: str = Field(description="Generalist id (its folder name).")
    scenario: int = Field(description="Multiple-access scenario (1, 2 or 3).")
    mapping: str = Field(description="Action mapping: 'assign' (scenario 1), 'pack' or "
                         "'choice'.")
    systems: dict[str, Any] | None = Field(None, description="The systems it was trained on "
                                           "(ranges of N, M, N/M; channel families).")
    version: Any = Field(None, description="Project version that exported it.")
    reload_error: str | None = Field(None, description="Why the last reload of its folder "
                                     "failed, while its last good version is still kept.")


class ModelList(BaseModel):
    models: list[ModelSummary] = Field(description="Every model folder, available or not.")
    generalists: list[GeneralistSummary] = Field([], description="Generalists that POST "
                                                 "/v1/models can bake for a new system.")


class BakeRequest(_Request):
    """Bake a generalist for a system: a new model, ready to serve, with no training."""

    generalist: str = Field(description="Generalist id, as listed by GET /v1/models.",
                            examples=["generalist-s3"])
    system: dict[str, Any] = Field(description="The full system spec (DESIGN, 'The system "
                                   "spec'): radio, channel (gain_levels, transitions), plants.")
    id: str | None = Field(None, pattern=MODEL_ID.pattern,
                           description="Id of the new model (default: '<generalist>-n<N>-m<M>-"
                           "<8 hex digits of the spec>'). Must not exist yet; not a route "
                           "word ('reload') nor a name Windows reserves (CON, NUL, COM1, "
                           "...), and not ending with '.'.")

    @field_validator("id")
    @classmethod
    def _portable(cls, value):
        return value if value is None else check_model_id(value)


class BakeResponse(ModelSummary):
    bake_s: float = Field(description="Time the bake and write took, seconds (reload "
                          "excluded).")
    reload_s: float = Field(description="Time the registry reload took, seconds.")


class DeleteResponse(BaseModel):
    id: str = Field(description="The model removed.")
    deleted: Literal[True] = True
    reload_s: float = Field(description="Time the registry reload took, seconds.")


class ReloadResponse(ModelList):
    seconds: float = Field(description="Time the reload took, seconds.")


class ModelDetail(BaseModel):
    """A model's card (as shipped) and the stability report of its system (Proposition 1)."""

    id: str = Field(description="Model id.")
    card: dict[str, Any] = Field(description="card.json as shipped: id, scenario, mapping, "
                                 "policy, sizes, system (the full spec), training, evaluation.")
    stability: StabilityReport | None = Field(description="core.stability.stability_report "
                                              "of the card's system; null if it failed.")
    stability_error: str | None = Field(None, description="Why the stability report failed.")


class Health(BaseModel):
    status: Literal["ok"] = "ok"
    models_available: int = Field(description="Models being served.")
    models_unavailable: int = Field(description="Model folders skipped at load.")


class FieldError(BaseModel):
    field: str = Field(description="The offending field, e.g. 'csi[3][1]' or 'policy'.")
    message: str
    type: str


class ErrorResponse(BaseModel):
    """Every 4xx of the service: a message that starts with the field it is about."""

    detail: str = Field(description="'<field>: <what is wrong>'.")
    field: str | None = Field(None, description="The offending field ('body' for the body "
                              "as a whole).")
    errors: list[FieldError] | None = Field(None, description="Every problem found (at most 20).")


def field_path(loc) -> str:
    """A pydantic ``loc`` -> ``csi[3][1]``; union member tags (``'int'``, ...) are dropped."""
    if not loc:
        return "body"
    out = str(loc[0])
    for part in loc[1:]:
        if isinstance(part, int):
            out += f"[{part}]"
    return out


_GAIN_ERRORS = {"greater_than_equal", "less_than_equal", "finite_number"}
GAIN_MESSAGE = f"must be a positive finite power gain in [{MIN_GAIN:g}, {MAX_GAIN:g}]"


def errors_of(err: ValidationError) -> list[dict]:
    """The first 20 problems of a ValidationError as FieldError dicts.

    The input is echoed only when it is a short scalar (never a whole list).
    """
    out = []
    for e in err.errors(include_url=False, include_context=False)[:20]:
        field, message, value = field_path(e["loc"]), e["msg"], e.get("input")
        if field.startswith("csi[") and e["type"] in _GAIN_ERRORS:
            message = GAIN_MESSAGE
        if isinstance(value, (int, float, str)) and not isinstance(value, bool):
            message += f", got {short(value, 40)}"
        out.append({"field": field, "message": message, "type": e["type"]})
    return out


def parse_body(model: type[_Request], body: bytes) -> _Request:
    """Validate JSON ``body`` against ``model``; a 422 naming the first bad field otherwise.

    A key given twice is a 422 naming it: JSON parsers (pydantic's too) keep the last value,
    which silently resolves what the client may have meant otherwise.
    """
    try:
        parsed = model.model_validate_json(body)
    except ValidationError as err:
        errors = errors_of(err)
        # The most specific problem first: of a union (slot: int | list[int]) pydantic reports
        # every member; the one that got deepest into the input is the one meant.
        first = max(errors, key=lambda e: e["field"].count("["))
        raise ApiError(422, first["field"], first["message"], errors=errors) from None
    twice = _repeated_key(model, body, len(parsed.model_fields_set))
    if twice is not None:
        raise ApiError(422, twice, "given twice in the body; give each key once")
    return parsed


class _Repeated(Exception):
    pass


def _reject_repeats(pairs: list) -> dict:
    seen = set()
    for key, _ in pairs:
        if key in seen:
            raise _Repeated(key)
        seen.add(key)
    return dict(pairs)


def _repeated_key(model: type[_Request], body: bytes, given: int) -> str | None:
    """A key that occurs twice in an object of the (valid) JSON ``body`` that holds ``given``
    distinct keys, or None.

    A flat body without escapes (the allocate routes' bodies: every string is a key) is
    checked by counting its quotes (two per key, each key once: ``2 given``), and the key
    named by counting each; any other by a second parse, keeping every pair.
    """
    if model.flat and b"\\" not in body:
        if body.count(b'"') == 2 * given:
            return None
        return next((k for k in model.model_fields if body.count(f'"{k}"'.encode()) > 1), None)
    try:
        json.loads(body, object_pairs_hook=_reject_repeats)
    except _Repeated as twice:
        return str(twice.args[0])
    return None


REF = "#/components/schemas/{model}"
#: Parsed by the routes themselves; added to the OpenAPI components by service.app.
REQUEST_MODELS = (AllocateRequest, BatchAllocateRequest, BakeRequest)


def body_schema(model: type[BaseModel]) -> dict:
    """OpenAPI ``requestBody`` for a route that reads its body itself (see :func:`parse_body`)."""
    return {"requestBody": {"required": True, "content": {"application/json": {
        "schema": {"$ref": REF.format(model=model.__name__)}}}}}
