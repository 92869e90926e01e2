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
from schemathesis.checks import not_a_server_error
from schemathesis.specs.openapi.checks import (content_type_conformance,
                                               response_schema_conformance,
                                               status_code_conformance)
from standin import build_models

from service.app import create_app
from service.settings import Settings

CHECKS = [not_a_server_error, status_code_conformance, content_type_conformance,
          response_schema_conformance]
REAL_MODELS = ["s1-n4-m2", "s2-n4-m2", "s3-n4-m2"]

MODELS = Path(tempfile.mkdtemp(prefix="service-schemathesis-"))
# schemathesis keeps the lifespan open until the process exits: leave the BLAS pools alone
# rather than limit them for every later test of the session.
app = create_app(Settings(models_dir=MODELS, max_body_bytes=64 * 1024, blas_threads=None))
schema = schemathesis.openapi.from_dict(app.openapi())
schema.app = app


@pytest.fixture(scope="module", autouse=True)
def _models():
    build_models(MODELS, only=[*REAL_MODELS, "garbage-actor", "bad-json"])
    yield
    shutil.rmtree(MODELS, ignore_errors=True)


@schema.parametrize()
@settings(max_examples=12, deadline=None, derandomize=True, database=None,
          suppress_health_check=list(HealthCheck))
def test_no_5xx_and_documented_responses(case):
    params = case.path_parameters
    if params and "model_id" in params:
        # Most cases on real models, so that the bodies reach the state validation.
        key = sum(map(ord, repr(case.body)[:64])) % (len(REAL_MODELS) + 1)
        if key < len(REAL_MODELS):
            params["model_id"] = REAL_MODELS[key]
    case.call_and_validate(checks=CHECKS)
