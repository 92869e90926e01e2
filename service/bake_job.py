"""The bakes of ``POST /v1/models``, in a child process: ``python -m service.bake_job``.

The service runs every bake here (:mod:`service.bakery`), so that no spec however costly to
validate, and no bake however slow, holds its event loop, and so that a bake past its deadline
can be killed. Each message in (framed as ``service.bakery`` says): one line of JSON (the job,
:func:`job`), then the request body as sent. Each answer: one JSON object, ``{"id": ...}`` once
the model's files are in the job's staging folder (the service then publishes it), or
``{"status": ..., "detail": ..., "field": ...}``, the error response to send.
"""

from __future__ import annotations

import os
import sys
from pathlib import Path

import orjson
from pydantic import ValidationError

from core.artifact import ACTOR_FILE, CARD_FILE, check_model_id
from core.bake import bake, baked_card, baked_id
from core.files import atomic_write_bytes
from core.spec import SystemSpec, error_summary
from service.errors import ApiError, short
from service.schemas import BakeRequest, parse_body
from service.settings import Settings

#: The sizes a bake accepts: (setting, what it bounds, how to read it off the raw spec).
_LIMITS = (
    ("bake_max_sensors", "system.plants", "sensors", lambda s: _len(s.get("plants"))),
    ("bake_max_channels", "system.channel.transitions.0", "channels",
     lambda s: _len(_first(_get(s, "channel", "transitions")))),
    ("bake_max_levels", "system.channel.gain_levels", "gain levels",
     lambda s: _len(_get(s, "channel", "gain_levels"))),
)


def job(settings: Settings, generalists: dict[str, Path], staging: Path) -> bytes:
    """The first line of a bake's standard input."""
    limits = {name: getattr(settings, name) for name in (*(n for n, *_ in _LIMITS),
                                                          "bake_max_state_dim")}
    return orjson.dumps({"generalists": {k: str(v) for k, v in generalists.items()},
                         "staging": str(staging), "limits": limits}) + b"\n"


def run(job: dict, body: bytes) -> dict:
    """Parse and validate the request, bake, write the model into the staging folder."""
    req = parse_body(BakeRequest, body)
    folder = job["generalists"].get(req.generalist)
    if folder is None:
        listed = ", ".join(sorted(job["generalists"])) or "none"
        raise ApiError(404, "generalist", f"unknown generalist {short(req.generalist)} "
                                          f"(available: {listed})")
    check_sizes(req.system, job["limits"])
    try:
        spec = SystemSpec.model_validate(req.system)
    except ValidationError as err:
        path, _, message = error_summary(err).partition(": ")
        raise ApiError(422, f"system.{path}" if message else "system", message or path) from None
    card = orjson.loads((Path(folder) / CARD_FILE).read_bytes())
    model_id = req.id or baked_id(card["id"], spec)
    try:
        check_model_id(model_id)
    except ValueError as exc:
        raise ApiError(422, "id", str(exc)) from None
    try:
        graph = bake((Path(folder) / ACTOR_FILE).read_bytes(), spec, card["scenario"],
                     card["mapping"])
    except ValueError as exc:  # a generalist of a fixed size, for another size of system
        field, _, message = str(exc).partition(": ")
        raise ApiError(422, field, message) from None
    baked = baked_card(card, spec, model_id, source="POST /v1/models")
    staging = Path(job["staging"])
    atomic_write_bytes(staging / ACTOR_FILE, graph)
    atomic_write_bytes(staging / CARD_FILE, baked.to_json())
    return {"id": model_id}


def check_sizes(system, limits: dict) -> None:
    """The size bounds of the settings, on the raw spec (before its costly validation)."""
    if not isinstance(system, dict):
        return  # the spec's validation names what is wrong
    for name, field, what, size in _LIMITS:
        have = size(system)
        if have is not None and have > limits[name]:
            raise ApiError(422, field, f"at most {limits[name]} {what} (setting {name}), "
                                       f"got {have}")
    plants = system.get("plants")
    limit = limits["bake_max_state_dim"]
    for i, plant in enumerate(plants if isinstance(plants, list) else []):
        for key in "ACWV":
            matrix = _get(plant, key)
            have = max(_len(matrix) or 0, _len(_first(matrix)) or 0)
            if have > limit:
                raise ApiError(422, f"system.plants.{i}.{key}", f"a plant's matrices are at "
                               f"most {limit} x {limit} (setting bake_max_state_dim), got "
                               f"{have} rows or columns")


def _get(obj, *keys):
    for key in keys:
        obj = obj.get(key) if isinstance(obj, dict) else None
    return obj


def _first(obj):
    return obj[0] if isinstance(obj, list) and obj else None


def _len(obj) -> int | None:
    return len(obj) if isinstance(obj, list) else None


def main() -> None:
    os.nice(10)  # a bake competes with the serving process for the cores
    # The answers get the real standard output; anything a library prints goes to stderr.
    answers = os.fdopen(os.dup(1), "wb")
    os.dup2(2, 1)
    requests = sys.stdin.buffer
    while len(head := requests.read(8)) == 8:
        job_line, _, body = requests.read(int.from_bytes(head, "big")).partition(b"\n")
        try:
            result = run(orjson.loads(job_line), body)
        except ApiError as exc:
            result = {"status": exc.status, **exc.body()}
        out = orjson.dumps(result)
        answers.write(len(out).to_bytes(8, "big") + out)
        answers.flush()


if __name__ == "__main__":
    main()
