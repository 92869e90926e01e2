"""The allocation service's contract through ``with TestClient(app)``: the routes, what they
answer (the actor through ``core.mapping``, the baselines of ``core.policies``, the physics'
constraints), the documented schema, and the fast allocate routes answering as FastAPI's own."""

from __future__ import annotations

import json

import numpy as np
import onnxruntime as ort
import pytest
from fastapi.routing import APIRoute, request_response
from fastapi.testclient import TestClient
from standin import BAD, BAD_BODIES, GOOD, JSON, POLICIES, card_of, good_body, spec_of, state

from core.access import decode
from core.mapping import Allocation, to_allocation
from core.plant import MAX_AOI, CostTable
from core.policies import BASELINES, make_policy
from core.stability import stability_report
from service.app import AllocateRoute, create_app
from service.schemas import AllocateResponse, BatchAllocateResponse, ModelDetail, ModelList
from service.settings import Settings


def _allocation(scenario, body) -> Allocation:
    channel = None if scenario == 3 else np.array(body["channel"], dtype=np.int64)
    return Allocation(channel, np.array(body["power_w"], dtype=np.float64))


def test_healthz_counts_models(client):
    r = client.get("/healthz")
    assert r.status_code == 200
    assert r.json() == {"status": "ok", "models_available": len(GOOD),
                        "models_unavailable": len(BAD)}


def test_models_list_serves_good_folders_and_explains_bad_ones(client, models_dir):
    r = client.get("/v1/models")
    assert r.status_code == 200
    rows = {m["id"]: m for m in ModelList.model_validate(r.json()).model_dump()["models"]}
    assert set(rows) == set(GOOD) | set(BAD)  # README.txt and .hidden are not model folders
    for mid, (scenario, mapping, n, m) in GOOD.items():
        row = rows[mid]
        assert row["available"] and row["reason"] is None
        assert (row["scenario"], row["mapping"], row["n_sensors"], row["n_channels"]) == \
            (scenario, mapping, n, m)
        assert row["baselines"] == sorted(BASELINES)
    for mid, reason in BAD.items():
        assert not rows[mid]["available"]
        assert reason in rows[mid]["reason"], (mid, rows[mid]["reason"])
        assert str(models_dir) not in rows[mid]["reason"]  # no server paths in public reasons


def test_model_detail_has_card_and_stability(client, models_dir):
    r = client.get("/v1/models/s3-n4-m2")
    assert r.status_code == 200
    body = ModelDetail.model_validate(r.json())
    assert body.card == card_of(models_dir, "s3-n4-m2")
    assert body.stability == stability_report(spec_of(models_dir, "s3-n4-m2"))
    assert body.stability.sufficient  # generate() keeps only stabilisable systems


def test_openapi_documents_fields_with_units(client):
    schema = client.get("/openapi.json").json()
    comps = schema["components"]["schemas"]
    assert "watts" in comps["AllocateResponse"]["properties"]["power_w"]["description"]
    assert "slots" in comps["AllocateRequest"]["properties"]["aoi"]["description"]
    assert "power gains" in comps["AllocateRequest"]["properties"]["csi"]["description"]
    post = schema["paths"]["/v1/models/{model_id}/allocate"]["post"]
    assert post["requestBody"]["content"]["application/json"]["schema"]["$ref"].endswith(
        "/AllocateRequest")
    assert {p["name"] for p in post["parameters"]} == {"model_id", "policy"}
    assert client.get("/docs").status_code == 200


@pytest.mark.parametrize("model_id", sorted(GOOD))
def test_actor_allocation_is_the_onnx_mean_mapped_by_core(client, models_dir, model_id):
    scenario, mapping, n, m = GOOD[model_id]
    spec = spec_of(models_dir, model_id)
    options = ort.SessionOptions()
    options.intra_op_num_threads = 1
    session = ort.InferenceSession(str(models_dir / model_id / "actor.onnx"), options)
    costs = CostTable(spec.plant_matrices())
    rng = np.random.default_rng(1)
    for _ in range(4):
        body = state(model_id, rng)
        r = client.post(f"/v1/models/{model_id}/allocate", json=body)
        assert r.status_code == 200, r.text
        out = AllocateResponse.model_validate(r.json())
        assert (out.model, out.scenario, out.policy, out.slot) == (model_id, scenario, "actor", 0)
        aoi, csi = np.array([body["aoi"]]), np.array([body["csi"]])
        action = session.run(["action"], {"aoi": aoi.astype(np.float32),
                                          "csi": csi.astype(np.float32)})[0]
        want = to_allocation(scenario, action, n, m, spec.radio.p_max_w, mapping, csi=csi,
                             radio=spec.radio, aoi=aoi, costs=costs)
        got = _allocation(scenario, r.json())
        if scenario == 3:
            assert out.channel is None
        else:
            np.testing.assert_array_equal(got.channel, want.channel[0])
        np.testing.assert_allclose(got.power, want.power[0], rtol=1e-6, atol=0)
        # failure probabilities: core.access on the allocation the service returned
        fail = decode(scenario, csi[0], got, spec.radio).failure()
        np.testing.assert_allclose(out.failure_probability, fail, rtol=1e-12, atol=1e-15)
        j1, jf = costs(np.ones(n, dtype=int)), costs(aoi[0] + 1)
        assert out.expected_cost == pytest.approx(float(((1 - fail) * j1 + fail * jf).sum()),
                                                  rel=1e-12)


def _check_constraints(scenario, n, m, p_max, channel, power):
    power = np.asarray(power)
    assert np.all(power >= 0)
    if scenario == 3:
        assert channel is None and power.shape == (n, m)
        assert np.all(power.sum(-1) <= p_max * (1 + 1e-12))
        return
    channel = np.asarray(channel)
    assert channel.shape == (n,) and power.shape == (n,)
    assert np.all((channel >= -1) & (channel < m))
    assert np.all(power[channel == -1] == 0) and np.all(power <= p_max * (1 + 1e-12))
    if scenario == 1:
        used = channel[channel >= 0]
        assert len(used) == len(set(used)) == min(n, m)  # one sensor per channel, all used
        np.testing.assert_allclose(power[channel >= 0], p_max)


@pytest.mark.parametrize("policy", POLICIES)
@pytest.mark.parametrize("model_id", sorted(GOOD))
def test_allocations_respect_constraints(client, models_dir, model_id, policy):
    scenario, _, n, m = GOOD[model_id]
    spec = spec_of(models_dir, model_id)
    rng = np.random.default_rng(2)
    body = {**state(model_id, rng, batch=6), "slot": list(range(6))}
    r = client.post(f"/v1/models/{model_id}/allocate/batch", params={"policy": policy},
                    json=body)
    assert r.status_code == 200, r.text
    out = BatchAllocateResponse.model_validate(r.json())
    assert out.policy == policy
    for b in range(6):
        channel = None if out.channel is None else out.channel[b]
        _check_constraints(scenario, n, m, spec.radio.p_max_w, channel, out.power_w[b])
        alloc = _allocation(scenario, {"channel": channel, "power_w": out.power_w[b]})
        fail = decode(scenario, np.array(body["csi"][b]), alloc, spec.radio).failure()
        np.testing.assert_allclose(out.failure_probability[b], fail, rtol=1e-12, atol=1e-15)
        assert all(0 <= f <= 1 for f in out.failure_probability[b])


@pytest.mark.parametrize("policy", BASELINES)
@pytest.mark.parametrize("model_id", ["s1-n4-m2", "s2-n4-m2", "s3-n5-m3"])
def test_baselines_are_core_policies(client, models_dir, model_id, policy):
    scenario = GOOD[model_id][0]
    fn = make_policy(policy, spec_of(models_dir, model_id), scenario)
    rng = np.random.default_rng(3)
    for slot in (0, 1, 7):
        body = {**state(model_id, rng), "slot": slot}
        r = client.post(f"/v1/models/{model_id}/allocate?policy={policy}", json=body)
        assert r.status_code == 200, r.text
        want = fn(np.array([body["aoi"]]), np.array([body["csi"]]), slot)
        got = _allocation(scenario, r.json())
        if scenario != 3:
            np.testing.assert_array_equal(got.channel, want.channel[0])
        np.testing.assert_array_equal(got.power, want.power[0])
        assert r.json()["policy"] == policy and r.json()["slot"] == slot


def test_round_robin_follows_the_slot(client):
    body = state("s1-n4-m2", np.random.default_rng(4))
    channels = [client.post("/v1/models/s1-n4-m2/allocate?policy=round_robin",
                            json={**body, "slot": t}).json()["channel"] for t in range(3)]
    assert channels == [[0, 1, -1, -1], [-1, -1, 0, 1], [0, 1, -1, -1]]


@pytest.mark.parametrize("policy", ["actor", "round_robin"])
@pytest.mark.parametrize("model_id", ["s2naive-n4-m2", "s3-n4-m2"])
def test_batch_equals_one_request_per_state(client, model_id, policy):
    rng = np.random.default_rng(5)
    batch = {**state(model_id, rng, batch=5), "slot": [3, 0, 1, 1, 2]}
    r = client.post(f"/v1/models/{model_id}/allocate/batch?policy={policy}", json=batch)
    assert r.status_code == 200, r.text
    out = r.json()
    for b in range(5):
        one = client.post(f"/v1/models/{model_id}/allocate?policy={policy}", json={
            "aoi": batch["aoi"][b], "csi": batch["csi"][b], "slot": batch["slot"][b]}).json()
        for key in ("power_w", "failure_probability"):
            np.testing.assert_allclose(out[key][b], one[key], rtol=1e-6, atol=1e-12)
        if out["channel"] is not None:
            assert out["channel"][b] == one["channel"]
        assert out["expected_cost"][b] == pytest.approx(one["expected_cost"], rel=1e-6)


def test_batch_shared_slot_int(client):
    body = {**state("s1-n4-m2", np.random.default_rng(6), batch=3), "slot": 1}
    r = client.post("/v1/models/s1-n4-m2/allocate/batch?policy=round_robin", json=body)
    assert r.status_code == 200 and r.json()["channel"] == [[-1, -1, 0, 1]] * 3


def test_aoi_zero_and_max_aoi_are_served(client, models_dir):
    body = state("s2-n4-m2", np.random.default_rng(7))
    body["aoi"] = [0, MAX_AOI, 1, 2]
    r = client.post("/v1/models/s2-n4-m2/allocate", json=body)
    assert r.status_code == 200, r.text
    out = r.json()
    costs = CostTable(spec_of(models_dir, "s2-n4-m2").plant_matrices())
    f = np.array(out["failure_probability"])
    jf = costs(np.array(body["aoi"]) + 1)
    with np.errstate(invalid="ignore", over="ignore"):
        want = ((1 - f) * costs.table[:, 1] + np.where(f > 0, f * jf, 0.0)).sum()
    if np.isfinite(want):
        assert out["expected_cost"] == pytest.approx(float(want), rel=1e-12)
    else:  # an unstable plant's cost overflows at tau = 10^4: reported as null, not an error
        assert out["expected_cost"] is None


@pytest.mark.parametrize("policy", POLICIES)
def test_extreme_accepted_gains_are_served_in_scenario_3(client, policy):
    # Gains of 1e9 and above made R = I + H^T H singular in float64: a 500, a whole batch lost.
    for gain in (1e9, 1e11, 1e30):
        r = client.post(f"/v1/models/s3-n5-m3/allocate?policy={policy}",
                        json={"aoi": [1] * 5, "csi": [[gain] * 3] * 5})
        assert r.status_code == 200, r.text
    rng = np.random.default_rng(13)
    body = {"aoi": [[1] * 5] * 40, "csi": (10.0 ** rng.uniform(0, 12, (40, 5, 3))).tolist()}
    r = client.post(f"/v1/models/s3-n5-m3/allocate/batch?policy={policy}", json=body)
    assert r.status_code == 200, r.text


def test_one_version_from_the_package_metadata(client):
    import tomllib
    from pathlib import Path

    import core

    pyproject = tomllib.loads((Path(__file__).parents[1] / "pyproject.toml").read_text())
    assert core.__version__ == pyproject["project"]["version"]
    assert client.get("/openapi.json").json()["info"]["version"] == core.__version__


@pytest.mark.parametrize("page", ["/docs", "/redoc"])
def test_documentation_pages_need_no_outside_host(client, page):
    import re

    r = client.get(page)
    assert r.status_code == 200 and r.headers["content-type"].startswith("text/html")
    assert not re.findall(r"(?:https?:)?//[\w.-]+\.\w+", r.text), "an outside host is referenced"
    assets = re.findall(r"""(?:src|href)=["']([^"']+)["']""", r.text)
    assets += re.findall(r"""(?:url|_url|Url)\s*[:=]\s*["']([^"']+\.(?:js|css|png))["']""", r.text)
    assert any(a.endswith(".js") for a in assets), assets
    for asset in set(assets):
        got = client.get(asset)
        assert got.status_code == 200 and len(got.content) > 100, asset
    assert client.get("/openapi.json").status_code == 200


def _requests_of_every_kind():
    good, batch = good_body(), state("s2-n4-m2", np.random.default_rng(1), batch=2)
    one, many = "/v1/models/s2-n4-m2/allocate", "/v1/models/s2-n4-m2/allocate/batch"
    text = {"content-type": "text/plain"}
    out = [(one, "", good, JSON), (many, "", batch, JSON), (one, "?policy=greedy", good, JSON),
           (many, "?policy=round_robin", {**batch, "slot": [3, 4]}, JSON),
           (one, "?policy=bogus", good, JSON), (one, "?policy=", good, JSON),
           (one, "?policy=Actor", good, JSON), (one, "?other=1", good, JSON),
           (one, "?policy=bogus&policy=actor", good, JSON), (one, "?x=1&x=2", good, text),
           (one, "", good, text), (one, "", good, {}), (one, "?policy=bogus", good, text),
           ("/v1/models/nope/allocate", "", good, JSON),
           ("/v1/models/nope/allocate", "?policy=bogus", good, JSON),
           ("/v1/models/nope/allocate", "", good, text),
           ("/v1/models/no-actor/allocate", "", good, JSON),
           (many, "", {**batch, "slot": [1]}, JSON), (many, "", {"aoi": [], "csi": []}, JSON),
           (one, "", {"aoi": [1]}, JSON), (one, "", b"{", JSON), (one, "", b"", JSON),
           (many, "", {"aoi": [[1, 1, 1, 1]] * 5, "csi": []}, JSON)]
    for field, mutate in BAD_BODIES[::3]:
        out.append((one, "", mutate(good), JSON))
    return out


def _served_by_fastapi(app):
    """``app`` with its allocate routes served by FastAPI's own handler (dependencies solved,
    the endpoint called): the reference that :class:`service.app.AllocateRoute` must match."""
    for route in app.router.routes:
        if isinstance(route, AllocateRoute):
            route.app = request_response(APIRoute.get_route_handler(route))
    return app


@pytest.mark.parametrize("key", [None, "s3cret"])
def test_allocate_routes_answer_as_fastapi_would(models_dir, key):
    """Every kind of request, good or bad, keyed or not, gets the same status, headers and
    body from the allocate routes' own handler as from FastAPI's handler of the same route."""
    settings = Settings(models_dir=models_dir, api_key=key, max_batch=4)
    auths = [{}] if key is None else [{}, {"Authorization": "Bearer wrong"},
                                      {"Authorization": f"Bearer {key}"}]
    with TestClient(create_app(settings)) as fast, \
            TestClient(_served_by_fastapi(create_app(settings))) as ref:
        for path, query, body, headers in _requests_of_every_kind():
            content = body if isinstance(body, bytes) else json.dumps(body).encode()
            for auth in auths:
                for method in ("POST", "GET"):
                    got, want = (c.request(method, path + query, content=content,
                                           headers={**headers, **auth}) for c in (fast, ref))
                    assert (got.status_code, got.content) == (want.status_code, want.content), \
                        (method, path, query, headers, auth)
                    assert {k: v for k, v in got.headers.items() if k != "date"} == \
                        {k: v for k, v in want.headers.items() if k != "date"}
        text = fast.get("/metrics", headers=auths[-1]).text
        assert 'route="/v1/models/{model_id}/allocate/batch"' in text
        assert fast.get("/openapi.json", headers=auths[-1]).json() == \
            ref.get("/openapi.json", headers=auths[-1]).json()
