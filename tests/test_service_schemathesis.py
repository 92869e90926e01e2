"""Schemathesis against the service's OpenAPI: no 5xx, and every response as documented.

The schema is loaded eagerly (``schemathesis.pytest.from_fixture`` fails under pytest 9: it
writes ``request.node._nodeid``), so the app is made at import; its lifespan, run by
schemathesis at the first call, loads the models a module fixture has written by then.
"""

from __future__ import annotations

import shutil
import tempfile
from pathlib import Path

import pytest
import schemathesis
from hypothesis import HealthCheck, settings
from pydantic import SecretStr
from schemathesis.checks import not_a_server_error
from schemathesis.specs.openapi.checks import (content_type_conformance,
                                               response_schema_conformance,
                                               status_code_conformance)
from standin import build_models

from service.app import create_app
from service.settings import Settings

pytestmark = pytest.mark.slow  # trains, runs Ray or starts servers

CHECKS = [not_a_server_error, status_code_conformance, content_type_conformance,
          response_schema_conformance]
REAL_MODELS = ["s1-n4-m2", "s2-n4-m2", "s3-n4-m2"]

MODELS = Path(tempfile.mkdtemp(prefix="service-schemathesis-"))
KEY = "fuzz-key"
# schemathesis keeps the lifespan open until the process exits: leave the BLAS pools alone
# rather than limit them for every later test of the session.
SETTINGS = Settings(models_dir=MODELS, max_body_bytes=64 * 1024, blas_threads=None)
app = create_app(SETTINGS)
schema = schemathesis.openapi.from_dict(app.openapi())
schema.app = app
keyed_app = create_app(SETTINGS.model_copy(update={"api_key": SecretStr(KEY)}))
keyed_schema = schemathesis.openapi.from_dict(keyed_app.openapi())
keyed_schema.app = keyed_app


@pytest.fixture(scope="module", autouse=True)
def _models():
    build_models(MODELS, only=[*REAL_MODELS, "garbage-actor", "bad-json"])
    yield
    shutil.rmtree(MODELS, ignore_errors=True)


def _on_real_models(case) -> int:
    """Point most cases at real models, so that the bodies reach the state validation."""
    key = sum(map(ord, repr(case.body)[:64])) % (len(REAL_MODELS) + 1)
    params = case.path_parameters
    if params and "model_id" in params and key < len(REAL_MODELS):
        params["model_id"] = REAL_MODELS[key]
    return key


FUZZ = settings(max_examples=12, deadline=None, derandomize=True, database=None,
                suppress_health_check=list(HealthCheck))


@schema.parametrize()
@FUZZ
def test_no_5xx_and_documented_responses(case):
    _on_real_models(case)
    case.call_and_validate(checks=CHECKS)


@keyed_schema.parametrize()
@FUZZ
def test_no_5xx_and_documented_responses_with_a_key(case):
    # Most cases with the right key (they reach the routes), the others with none or a wrong one.
    key = _on_real_models(case)
    headers = {"Authorization": f"Bearer {KEY}"} if key else \
        {"Authorization": "Bearer wrong"} if len(repr(case.body)) % 2 else {}
    case.call_and_validate(checks=CHECKS, headers=headers)
