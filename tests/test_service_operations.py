"""Operating the allocation service: the API key, metrics, the registry dependency, large bodies
off the event loop."""

from __future__ import annotations

import numpy as np
from fastapi.testclient import TestClient
from standin import good_body, state

from service.app import create_app, get_registry
from service.registry import Registry
from service.settings import Settings


def test_large_bodies_are_computed_off_the_event_loop_with_the_same_result(one_model_dir):
    body = state("s2-n4-m2", np.random.default_rng(8), batch=4)
    results = []
    for offload in (10**9, 0):
        settings = Settings(models_dir=one_model_dir, offload_work=offload)
        with TestClient(create_app(settings)) as c:
            results.append(c.post("/v1/models/s2-n4-m2/allocate/batch", json=body).json())
    assert results[0] == results[1]


def test_api_key_is_enforced_on_v1_routes(one_model_dir):
    with TestClient(create_app(Settings(models_dir=one_model_dir, api_key="s3cret"))) as c:
        assert c.get("/healthz").status_code == 200  # liveness stays open
        body = good_body()
        for headers in ({}, {"Authorization": "Bearer wrong"}, {"Authorization": "s3cret"},
                        {"Authorization": "Basic s3cret"}):
            for method, path in [("GET", "/v1/models"), ("GET", "/v1/models/s2-n4-m2"),
                                 ("POST", "/v1/models/s2-n4-m2/allocate"),
                                 ("POST", "/v1/models/reload")]:
                r = c.request(method, path, headers=headers, json=body)
                assert r.status_code == 401, (headers, path)
                assert r.json()["field"] == "Authorization"
                assert r.headers["www-authenticate"] == "Bearer"
        ok = {"Authorization": "Bearer s3cret"}
        assert c.get("/v1/models", headers=ok).status_code == 200
        assert c.post("/v1/models/s2-n4-m2/allocate", headers=ok, json=body).status_code == 200
        schema = c.get("/openapi.json").json()  # /docs shows the scheme (its Authorize button)
        assert schema["components"]["securitySchemes"]["APIKey"]["scheme"] == "bearer"
        assert schema["paths"]["/v1/models"]["get"]["security"] == [{"APIKey": []}]
        assert "security" not in schema["paths"]["/healthz"]["get"]


def test_no_api_key_means_open_v1_routes(one_model_dir):
    assert Settings(models_dir=one_model_dir, api_key="").api_key is None  # empty env var
    with TestClient(create_app(Settings(models_dir=one_model_dir))) as c:
        assert c.get("/v1/models").status_code == 200
        assert "securitySchemes" not in c.get("/openapi.json").json()["components"]


def test_registry_dependency_can_be_overridden(models_dir):
    app = create_app(Settings(models_dir=models_dir / "does-not-exist"))
    with TestClient(app) as c:
        assert c.get("/healthz").json()["models_available"] == 0
        empty = Registry.build({}, {"x": "because"}, models_dir)
        app.dependency_overrides[get_registry] = lambda: empty
        assert c.get("/v1/models").json()["models"][0]["reason"] == "because"
        r = c.post("/v1/models/x/allocate", json={"aoi": [1], "csi": [[1.0]]})
        assert r.status_code == 404 and "because" in r.json()["detail"]  # it reaches them too


def test_metrics_count_requests_errors_and_latency_per_model_and_route(client):
    client.post("/v1/models/s1-n4-m2/allocate", json=state("s1-n4-m2", np.random.default_rng(0)))
    client.post("/v1/models/s1-n4-m2/allocate", json={"aoi": [1]})
    client.post("/v1/models/some-random-id-1234/allocate", json={})
    text = client.get("/metrics").text
    route = 'route="/v1/models/{model_id}/allocate"'
    assert f'allocator_requests_total{{method="POST",model="s1-n4-m2",{route}}}' in text
    assert (f'allocator_errors_total{{method="POST",model="s1-n4-m2",{route},status="422"}}'
            in text)
    bucket = f'le="0.001",method="POST",model="s1-n4-m2",{route}'
    assert f"allocator_request_duration_seconds_bucket{{{bucket}}}" in text
    assert f'allocator_errors_total{{method="POST",model="-",{route},status="404"}}' in text
    assert "some-random-id-1234" not in text  # client-chosen ids never become label values
    assert 'allocator_decisions_total{model="s1-n4-m2",policy="actor"}' in text


def test_metrics_follow_the_api_key_unless_public(one_model_dir):
    with TestClient(create_app(Settings(models_dir=one_model_dir, api_key="k"))) as c:
        assert c.get("/metrics").status_code == 401
        assert c.get("/metrics", headers={"Authorization": "Bearer k"}).status_code == 200
        schema = c.get("/openapi.json").json()
        assert schema["paths"]["/metrics"]["get"]["security"] == [{"APIKey": []}]
    public = Settings(models_dir=one_model_dir, api_key="k", metrics_public=True)
    with TestClient(create_app(public)) as c:
        assert c.get("/metrics").status_code == 200
