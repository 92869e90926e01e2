"""The allocation service through ``with TestClient(app)``: routes, physics, bad input, loading."""

from __future__ import annotations

import asyncio
import json
import shutil
import threading
import time

import numpy as np
import onnxruntime as ort
import pytest
from fastapi.routing import APIRoute, request_response
from fastapi.testclient import TestClient
from standin import BAD, GOOD, state

from core.access import decode
from core.mapping import Allocation, to_allocation
from core.plant import MAX_AOI, CostTable
from core.policies import BASELINES, make_policy
from core.spec import SystemSpec
from core.stability import stability_report
from service.app import AllocateRoute, create_app, get_registry
from service.registry import Registry
from service.schemas import AllocateResponse, BatchAllocateResponse, ModelDetail, ModelList
from service.settings import Settings

POLICIES = ("actor", *BASELINES)  # spelled out: core.policies.POLICIES is under test
JSON = {"content-type": "application/json"}


@pytest.fixture(scope="module")
def client(models_dir):
    with TestClient(create_app(Settings(models_dir=models_dir))) as c:
        yield c


@pytest.fixture(scope="module")
def one_model_dir(models_dir, tmp_path_factory):
    root = tmp_path_factory.mktemp("one")
    shutil.copytree(models_dir / "s2-n4-m2", root / "s2-n4-m2")
    return root


def _card(models_dir, model_id):
    return json.loads((models_dir / model_id / "card.json").read_text())


def _spec(models_dir, model_id) -> SystemSpec:
    return SystemSpec.model_validate(_card(models_dir, model_id)["system"])


def _allocation(scenario, body) -> Allocation:
    channel = None if scenario == 3 else np.array(body["channel"], dtype=np.int64)
    return Allocation(channel, np.array(body["power_w"], dtype=np.float64))


# -- GET routes ------------------------------------------------------------------------------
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


def test_bad_folders_are_logged_with_their_reason(models_dir, caplog):
    with caplog.at_level("WARNING", logger="service.registry"):
        with TestClient(create_app(Settings(models_dir=models_dir))) as c:
            assert c.get("/healthz").json()["models_available"] == len(GOOD)
    logged = "\n".join(r.getMessage() for r in caplog.records)
    for mid, reason in BAD.items():
        assert f"model {mid} skipped: " in logged and reason in logged


def test_model_detail_has_card_and_stability(client, models_dir):
    r = client.get("/v1/models/s3-n4-m2")
    assert r.status_code == 200
    body = ModelDetail.model_validate(r.json())
    assert body.card == _card(models_dir, "s3-n4-m2")
    assert body.stability == stability_report(_spec(models_dir, "s3-n4-m2"))
    assert body.stability.sufficient  # generate() keeps only stabilisable systems


@pytest.mark.parametrize("path", ["/v1/models/nope", "/v1/models/nope/allocate",
                                  "/v1/models/..%5C..%5Cetc/allocate", "/v1/models/%2E%2E/allocate",
                                  "/v1/models/s1-n4-m2%00/allocate"])
def test_unknown_model_is_404_naming_model_id(client, path):
    r = client.get(path) if path.endswith("nope") else client.post(path, json={})
    assert r.status_code == 404
    assert r.json()["field"] == "model_id" and "unknown model" in r.json()["detail"]


def test_model_ids_are_never_paths(client):
    # A decoded '/' splits the path: no route matches, and ids are dict keys anyway.
    r = client.post("/v1/models/..%2F..%2Fetc%2Fpasswd/allocate", json={})
    assert r.status_code == 404


def test_unavailable_model_is_404_with_its_reason(client):
    r = client.post("/v1/models/garbage-actor/allocate", json={})
    assert r.status_code == 404
    assert "unavailable" in r.json()["detail"] and BAD["garbage-actor"] in r.json()["detail"]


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


# -- allocation: the actor, core.mapping and core.access -------------------------------------
@pytest.mark.parametrize("model_id", sorted(GOOD))
def test_actor_allocation_is_the_onnx_mean_mapped_by_core(client, models_dir, model_id):
    scenario, mapping, n, m = GOOD[model_id]
    spec = _spec(models_dir, model_id)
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
                             radio=spec.radio)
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
    spec = _spec(models_dir, model_id)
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
    fn = make_policy(policy, _spec(models_dir, model_id), scenario)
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
    costs = CostTable(_spec(models_dir, "s2-n4-m2").plant_matrices())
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


def test_large_bodies_are_computed_off_the_event_loop_with_the_same_result(one_model_dir):
    body = state("s2-n4-m2", np.random.default_rng(8), batch=4)
    results = []
    for offload in (10**9, 0):
        settings = Settings(models_dir=one_model_dir, offload_work=offload)
        with TestClient(create_app(settings)) as c:
            results.append(c.post("/v1/models/s2-n4-m2/allocate/batch", json=body).json())
    assert results[0] == results[1]


# -- bad requests: a 4xx naming the field, never a 500 ---------------------------------------
def _good():
    return state("s2-n4-m2", np.random.default_rng(9))


BAD_BODIES = [
    ("aoi", lambda b: {**b, "aoi": b["aoi"][:3]}),  # wrong N
    ("aoi", lambda b: {**b, "aoi": b["aoi"] + [1]}),
    ("csi", lambda b: {**b, "csi": b["csi"][:3]}),
    ("csi[2]", lambda b: {**b, "csi": b["csi"][:2] + [[1e-3]] + b["csi"][3:]}),  # wrong M
    ("csi[0]", lambda b: {**b, "csi": [[1e-3, 1e-3, 1e-3]] + b["csi"][1:]}),
    ("aoi[1]", lambda b: {**b, "aoi": [1, -1, 2, 3]}),  # negative AoI
    ("aoi[0]", lambda b: {**b, "aoi": [MAX_AOI + 1, 1, 2, 3]}),
    ("aoi[2]", lambda b: {**b, "aoi": [1, 2, 2.5, 3]}),  # wrong types
    ("aoi[0]", lambda b: {**b, "aoi": ["1", 2, 3, 4]}),
    ("aoi[3]", lambda b: {**b, "aoi": [1, 2, 3, True]}),
    ("aoi", lambda b: {**b, "aoi": "1,2,3,4"}),
    ("csi[1][0]", lambda b: {**b, "csi": [b["csi"][0], [0.0, 1e-3]] + b["csi"][2:]}),
    ("csi[1][1]", lambda b: {**b, "csi": [b["csi"][0], [1e-3, -1e-3]] + b["csi"][2:]}),
    ("csi[0][0]", lambda b: {**b, "csi": [["x", 1e-3]] + b["csi"][1:]}),
    ("csi[0]", lambda b: {**b, "csi": [1e-3] + b["csi"][1:]}),
    ("slot", lambda b: {**b, "slot": -1}),
    ("slot", lambda b: {**b, "slot": "3"}),
    ("aoi", lambda b: {"csi": b["csi"]}),  # missing field
    ("extra", lambda b: {**b, "extra": 1}),  # unknown field (typo of a real one, say)
]


@pytest.mark.parametrize("field,mutate", BAD_BODIES)
def test_bad_body_is_422_naming_the_field(client, field, mutate):
    r = client.post("/v1/models/s2-n4-m2/allocate", json=mutate(_good()))
    assert r.status_code == 422, r.text
    body = r.json()
    assert body["field"] == field and body["detail"].startswith(f"{field}: ")


@pytest.mark.parametrize("raw,field", [
    ('{"aoi": [1, 2, 3, 4], "csi": [[NaN, 1e-3], [1e-3, 1e-3], [1e-3, 1e-3], [1e-3, 1e-3]]}',
     "csi[0][0]"),
    ('{"aoi": [1, 2, 3, 4], "csi": [[1e-3, Infinity], [1e-3, 1e-3], [1e-3, 1e-3], [1, 1]]}',
     "csi[0][1]"),
    ('{"aoi": [1, 2, 3, 4], "csi": [[1e-3, 1e-3], [1e999, 1e-3], [1e-3, 1e-3], [1, 1]]}',
     "csi[1][0]"),
    ('{"aoi": [1, 2, 3, 99999999999999999999999], "csi": []}', "aoi[3]"),
    ('{"aoi": [1, 2, 3, 4], "csi": ', "body"),  # not JSON
    ("", "body"),
    ("[1, 2]", "body"),
])
def test_non_finite_and_malformed_json_are_422(client, raw, field):
    r = client.post("/v1/models/s2-n4-m2/allocate", content=raw,
                    headers={"content-type": "application/json"})
    assert r.status_code == 422, r.text
    assert r.json()["field"] == field


def test_gain_messages_say_what_a_gain_must_be(client):
    body = _good()
    body["csi"][1][0] = 0.0
    detail = client.post("/v1/models/s2-n4-m2/allocate", json=body).json()["detail"]
    assert detail.startswith("csi[1][0]: must be a positive finite power gain")
    assert "got 0" in detail


@pytest.mark.parametrize("field,mutate", [
    ("aoi", lambda b: {**b, "aoi": [], "csi": []}),  # empty batch
    ("csi", lambda b: {**b, "csi": b["csi"][:1]}),  # B mismatch
    ("aoi[1]", lambda b: {**b, "aoi": [b["aoi"][0], b["aoi"][1][:3]]}),
    ("csi[1][2]", lambda b: {**b, "csi": [b["csi"][0],
                                          b["csi"][1][:2] + [[1.0]] + b["csi"][1][3:]]}),
    ("slot", lambda b: {**b, "slot": [0]}),
    ("slot[1]", lambda b: {**b, "slot": [0, -2]}),
    ("aoi[0][0]", lambda b: {**b, "aoi": [[-1, 1, 1, 1], b["aoi"][1]]}),
])
def test_bad_batch_is_422_naming_the_field(client, field, mutate):
    good = state("s2-n4-m2", np.random.default_rng(10), batch=2)
    r = client.post("/v1/models/s2-n4-m2/allocate/batch", json=mutate(good))
    assert r.status_code == 422, r.text
    assert r.json()["field"] == field


def test_batch_size_limit(one_model_dir):
    with TestClient(create_app(Settings(models_dir=one_model_dir, max_batch=3))) as c:
        r = c.post("/v1/models/s2-n4-m2/allocate/batch",
                   json=state("s2-n4-m2", np.random.default_rng(11), batch=4))
    assert r.status_code == 422 and r.json()["field"] == "aoi" and "max_batch" in r.json()["detail"]


@pytest.mark.parametrize("query", ["policy=nope", "policy=", "policy=ACTOR"])
def test_unknown_policy_is_422_naming_policy(client, query):
    r = client.post(f"/v1/models/s2-n4-m2/allocate?{query}", json=_good())
    assert r.status_code == 422 and r.json()["field"] == "policy"


def test_body_too_large_is_413(one_model_dir):
    body = json.dumps(state("s2-n4-m2", np.random.default_rng(12), batch=20)).encode()
    with TestClient(create_app(Settings(models_dir=one_model_dir, max_body_bytes=1000))) as c:
        r = c.post("/v1/models/s2-n4-m2/allocate/batch", content=body,
                   headers={"content-type": "application/json"})
        assert r.status_code == 413 and r.json()["field"] == "body"
        # without Content-Length (chunked): counted while reading
        r = c.post("/v1/models/s2-n4-m2/allocate/batch", headers=JSON,
                   content=iter([body[i:i + 300] for i in range(0, len(body), 300)]))
        assert r.status_code == 413 and r.json()["field"] == "body"
        assert "the request body is above the limit of 1000 bytes" in r.json()["detail"]
        small = json.dumps(state("s2-n4-m2", np.random.default_rng(12))).encode()
        assert len(small) < 1000
        assert c.post("/v1/models/s2-n4-m2/allocate", content=small,
                      headers=JSON).status_code == 200


def test_the_service_keeps_serving_after_bad_requests(client):
    for field, mutate in BAD_BODIES:
        r = client.post("/v1/models/s2-n4-m2/allocate", json=mutate(_good()))
        assert r.status_code == 422 and r.json()["field"] == field, r.text
    assert client.post("/v1/models/s2-n4-m2/allocate", json=_good()).status_code == 200


# -- API key ---------------------------------------------------------------------------------
def test_api_key_is_enforced_on_v1_routes(one_model_dir):
    with TestClient(create_app(Settings(models_dir=one_model_dir, api_key="s3cret"))) as c:
        assert c.get("/healthz").status_code == 200  # liveness stays open
        body = _good()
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


# -- reload ----------------------------------------------------------------------------------
def test_reload_swaps_the_registry(models_dir, tmp_path):
    shutil.copytree(models_dir / "s1-n4-m2", tmp_path / "s1-n4-m2")
    with TestClient(create_app(Settings(models_dir=tmp_path))) as c:
        assert [m["id"] for m in c.get("/v1/models").json()["models"]] == ["s1-n4-m2"]
        shutil.copytree(models_dir / "s3-n4-m2", tmp_path / "s3-n4-m2")
        shutil.copytree(models_dir / "garbage-actor", tmp_path / "garbage-actor")
        r = c.post("/v1/models/reload", headers=JSON)
        assert r.status_code == 200 and r.json()["seconds"] >= 0
        rows = {m["id"]: m["available"] for m in r.json()["models"]}
        assert rows == {"s1-n4-m2": True, "s3-n4-m2": True, "garbage-actor": False}
        assert c.post("/v1/models/s3-n4-m2/allocate",
                      json=state("s3-n4-m2", np.random.default_rng(13))).status_code == 200
        shutil.rmtree(tmp_path / "s1-n4-m2")
        c.post("/v1/models/reload", headers=JSON)
        r = c.post("/v1/models/s1-n4-m2/allocate", json=state("s1-n4-m2", np.random.default_rng(0)))
        assert r.status_code == 404


def test_requests_during_reloads_see_a_whole_registry(models_dir, tmp_path):
    for mid in ("s1-n4-m2", "s2-n4-m2"):
        shutil.copytree(models_dir / mid, tmp_path / mid)
    app = create_app(Settings(models_dir=tmp_path))
    statuses, stop = [], threading.Event()
    with TestClient(app) as c:
        def hammer(mid):
            rng = np.random.default_rng(0)
            while not stop.is_set():
                r = c.post(f"/v1/models/{mid}/allocate", json=state(mid, rng))
                statuses.append(r.status_code)

        threads = [threading.Thread(target=hammer, args=(mid,)) for mid in ("s1-n4-m2", "s2-n4-m2")]
        for t in threads:
            t.start()
        seen = set()
        for _ in range(3):
            before = app.state.registry
            assert c.post("/v1/models/reload", headers=JSON).status_code == 200
            assert app.state.registry is not before  # a new object, swapped whole
            seen.add(id(app.state.registry))
        stop.set()
        for t in threads:
            t.join(10)
    assert len(seen) == 3 and statuses and set(statuses) == {200}


def test_registry_dependency_can_be_overridden(models_dir):
    app = create_app(Settings(models_dir=models_dir / "does-not-exist"))
    with TestClient(app) as c:
        assert c.get("/healthz").json()["models_available"] == 0
        empty = Registry.build({}, {"x": "because"}, models_dir)
        app.dependency_overrides[get_registry] = lambda: empty
        assert c.get("/v1/models").json()["models"][0]["reason"] == "because"
        r = c.post("/v1/models/x/allocate", json={"aoi": [1], "csi": [[1.0]]})
        assert r.status_code == 404 and "because" in r.json()["detail"]  # it reaches them too


# -- metrics ---------------------------------------------------------------------------------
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


def test_a_model_failure_is_a_json_500_and_the_service_goes_on(tmp_path):
    """An actor finite on the load-time test state but NaN elsewhere: the model's fault."""
    from onnx import TensorProto, helper, numpy_helper

    from core.spec import generate
    from standin import card

    graph = helper.make_graph(
        [helper.make_node("Sub", ["c", "aoi"], ["x"]), helper.make_node("Sqrt", ["x"], ["action"]),
         helper.make_node("Identity", ["csi"], ["unused"])], "nan_actor",
        [helper.make_tensor_value_info("aoi", TensorProto.FLOAT, ["batch", 4]),
         helper.make_tensor_value_info("csi", TensorProto.FLOAT, ["batch", 4, 2])],
        [helper.make_tensor_value_info("action", TensorProto.FLOAT, ["batch", 4])],
        [numpy_helper.from_array(np.array(1.5, dtype=np.float32), "c")])
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17)])
    model.ir_version = 8
    folder = tmp_path / "nan-actor"
    folder.mkdir()
    (folder / "actor.onnx").write_bytes(model.SerializeToString())
    (folder / "card.json").write_text(json.dumps(card("nan-actor", 1, generate(4, 2, 0))))
    with TestClient(create_app(Settings(models_dir=tmp_path)), raise_server_exceptions=False) as c:
        body = {"aoi": [1, 1, 1, 1], "csi": [[1e-3, 1e-3]] * 4}
        assert c.post("/v1/models/nan-actor/allocate", json=body).status_code == 200
        r = c.post("/v1/models/nan-actor/allocate", json={**body, "aoi": [1, 2, 1, 1]})
        assert r.status_code == 500 and r.json()["field"] == "model"
        assert c.post("/v1/models/nan-actor/allocate?policy=greedy",
                      json={**body, "aoi": [1, 2, 1, 1]}).status_code == 200


def test_the_shipped_models_all_load_and_answer():
    """models/ (the service's default) holds only servable models; each answers a request."""
    settings = Settings()  # the environment's, default models dir: the repository's models/
    folders = [p for p in settings.models_dir.iterdir() if p.is_dir()] \
        if settings.models_dir.is_dir() else []
    if not folders:
        pytest.skip("no models shipped yet")
    with TestClient(create_app(settings.model_copy(update={"api_key": None}))) as c:
        rows = c.get("/v1/models").json()["models"]
        assert [r for r in rows if not r["available"]] == []
        rng = np.random.default_rng(0)
        for row in rows:
            n, m = row["n_sensors"], row["n_channels"]
            body = {"aoi": rng.integers(1, 10, n).tolist(),
                    "csi": (10.0 ** -rng.integers(1, 9, (n, m))).tolist()}
            r = c.post(f"/v1/models/{row['id']}/allocate", json=body)
            assert r.status_code == 200, (row["id"], r.text)
            assert AllocateResponse.model_validate(r.json()).scenario == row["scenario"]


def test_one_version_from_the_package_metadata(client):
    import tomllib
    from pathlib import Path

    import core

    pyproject = tomllib.loads((Path(__file__).parents[1] / "pyproject.toml").read_text())
    assert core.__version__ == pyproject["project"]["version"]
    assert client.get("/openapi.json").json()["info"]["version"] == core.__version__


# -- hostile input ----------------------------------------------------------------------------
POSTS = [("/v1/models/s2-n4-m2/allocate", _good), ("/v1/models/s2-n4-m2/allocate/batch",
         lambda: state("s2-n4-m2", np.random.default_rng(1), batch=2)),
         ("/v1/models/reload", dict), ("/v1/models", lambda: {"generalist": "none", "system": {}})]


@pytest.mark.parametrize("path,body", POSTS)
@pytest.mark.parametrize("ctype", [None, "text/plain", "application/x-www-form-urlencoded",
                                   "multipart/form-data; boundary=x", "application/jsonx"])
def test_post_routes_take_json_only(client, path, body, ctype):
    # A cross-origin text/plain or form POST needs no preflight: it must not act.
    headers = {} if ctype is None else {"content-type": ctype}
    r = client.post(path, content=json.dumps(body()), headers=headers)
    assert r.status_code == 415, r.text
    assert r.json()["field"] == "Content-Type"
    ok = client.post(path, content=json.dumps(body()),
                     headers={"content-type": "Application/JSON; charset=utf-8"})
    assert ok.status_code != 415


@pytest.mark.parametrize("raw,field", [
    (b'{"aoi": [1, 1, 1, 1], "aoi": [2, 2, 2, 2], "csi": [[1e-3, 1e-3]]}', "aoi"),
    (b'{"aoi": [1, 1, 1, 1], "csi": [[1e-3, 1e-3], [1e-3, 1e-3], [1e-3, 1e-3], [1e-3, 1e-3]],'
     b' "slot": 1, "slot": 2}', "slot"),
    (b'{"aoi": [1, 1, 1, 1], "csi": [[1e-3, 1e-3], [1e-3, 1e-3], [1e-3, 1e-3], [1e-3, 1e-3]],'
     b' "sl\\u006ft": 1, "slot": 2}', "slot")])  # an escaped key is the same key
def test_duplicate_keys_are_422_naming_the_key(client, raw, field):
    r = client.post("/v1/models/s2-n4-m2/allocate", content=raw, headers=JSON)
    assert r.status_code == 422 and r.json()["field"] == field, r.text


def test_duplicate_keys_in_a_bake_request_are_422(client):
    r = client.post("/v1/models", headers=JSON, content=b'{"generalist": "g", "system": '
                    b'{"radio": {}, "radio": {}}, "generalist": "h"}')
    assert r.status_code == 422 and r.json()["field"] in ("generalist", "radio"), r.text


@pytest.mark.parametrize("query,field", [("policy=bogus&policy=actor", "policy"),
                                         ("policy=actor&policy=actor", "policy"),
                                         ("policy=actor&x=1&x=2", "x")])
def test_repeated_query_parameters_are_422(client, query, field):
    r = client.post(f"/v1/models/s2-n4-m2/allocate?{query}", json=_good())
    assert r.status_code == 422 and r.json()["field"] == field, r.text


def test_max_batch_is_checked_before_the_parse(one_model_dir):
    # Many states and then garbage: the count answers before any parse would see the garbage.
    body = b'{"aoi": [' + b"[1, 1, 1, 1], " * 4 + b'], "csi": [' + \
        b"[[1e-3, 1e-3], [1e-3, 1e-3], [1e-3, 1e-3], [1e-3, 1e-3]], " * 4 + b"garbage"
    with TestClient(create_app(Settings(models_dir=one_model_dir, max_batch=3))) as c:
        r = c.post("/v1/models/s2-n4-m2/allocate/batch", content=body, headers=JSON)
        assert r.status_code == 422 and r.json()["field"] == "aoi", r.text
        assert r.json()["detail"] == "aoi: at most 3 states per batch (setting max_batch), got 4"
        for b in (3, 1):  # exactly at the limit, with a list of slots too
            ok = state("s2-n4-m2", np.random.default_rng(b), batch=b)
            assert c.post("/v1/models/s2-n4-m2/allocate/batch", json=ok).status_code == 200
            ok["slot"] = list(range(b))
            assert c.post("/v1/models/s2-n4-m2/allocate/batch", json=ok).status_code == 200


def _raw_post(app, path: str, receive) -> list[dict]:
    """POST ``path`` to the ASGI ``app`` with messages from ``receive``; what it sent back."""
    sent = []

    async def send(message):
        sent.append(message)

    scope = {"type": "http", "asgi": {"version": "3.0"}, "http_version": "1.1",
             "method": "POST", "scheme": "http", "path": path, "raw_path": path.encode(),
             "query_string": b"", "root_path": "",
             "headers": [(b"content-type", b"application/json")],
             "client": ("127.0.0.1", 1), "server": ("127.0.0.1", 80)}
    return app(scope, receive, send), sent


def _first_chunk_then(then):
    """A receive(): the first bytes of a body, then ``then()`` for every later message."""
    chunks = [{"type": "http.request", "body": b'{"aoi": [1, ', "more_body": True}]

    async def receive():
        return chunks.pop(0) if chunks else await then()

    return receive


def test_a_client_hanging_up_mid_body_is_no_5xx_and_no_traceback(one_model_dir, caplog):
    app = create_app(Settings(models_dir=one_model_dir))

    async def gone():
        return {"type": "http.disconnect"}

    with caplog.at_level("INFO"), TestClient(app) as c:
        call, _ = _raw_post(app, "/v1/models/s2-n4-m2/allocate", _first_chunk_then(gone))
        c.portal.call(lambda: call)
        text = c.get("/metrics").text
    assert 'status="5' not in text
    assert not [r for r in caplog.records if r.levelname in ("ERROR", "CRITICAL") or r.exc_info]
    assert any("client left" in r.getMessage() for r in caplog.records)


def test_a_stalled_body_is_cut_with_408(one_model_dir):
    app = create_app(Settings(models_dir=one_model_dir, body_timeout_s=0.2))

    async def stall():
        await asyncio.sleep(60)

    with TestClient(app) as c:
        call, sent = _raw_post(app, "/v1/models/s2-n4-m2/allocate", _first_chunk_then(stall))
        start = time.monotonic()
        c.portal.call(lambda: call)
        assert time.monotonic() - start < 5
        assert sent[0]["status"] == 408
        assert dict(sent[0]["headers"])[b"connection"] == b"close"
        assert json.loads(sent[1]["body"])["field"] == "body"
        assert c.post("/v1/models/s2-n4-m2/allocate", json=_good()).status_code == 200


def test_metrics_follow_the_api_key_unless_public(one_model_dir):
    with TestClient(create_app(Settings(models_dir=one_model_dir, api_key="k"))) as c:
        assert c.get("/metrics").status_code == 401
        assert c.get("/metrics", headers={"Authorization": "Bearer k"}).status_code == 200
        schema = c.get("/openapi.json").json()
        assert schema["paths"]["/metrics"]["get"]["security"] == [{"APIKey": []}]
    public = Settings(models_dir=one_model_dir, api_key="k", metrics_public=True)
    with TestClient(create_app(public)) as c:
        assert c.get("/metrics").status_code == 200


def test_a_model_corrupted_on_disk_keeps_its_last_good_version_on_reload(models_dir, tmp_path):
    shutil.copytree(models_dir / "s1-n4-m2", tmp_path / "s1-n4-m2")
    actor = tmp_path / "s1-n4-m2" / "actor.onnx"
    good = actor.read_bytes()
    with TestClient(create_app(Settings(models_dir=tmp_path))) as c:
        want = c.post("/v1/models/s1-n4-m2/allocate", json=_good()).json()
        actor.write_bytes(b"not an onnx file")
        r = c.post("/v1/models/reload", headers=JSON)
        assert r.status_code == 200
        row, = r.json()["models"]
        assert row["available"] and "onnxruntime cannot load it" in row["reload_error"]
        assert c.get("/v1/models").json()["models"][0]["reload_error"] == row["reload_error"]
        assert c.post("/v1/models/s1-n4-m2/allocate", json=_good()).json() == want
        actor.write_bytes(good)
        c.post("/v1/models/reload", headers=JSON)
        assert c.get("/v1/models").json()["models"][0]["reload_error"] is None


def test_get_on_reload_is_405(client):
    r = client.get("/v1/models/reload")
    assert r.status_code == 405 and r.headers["allow"] == "POST", r.text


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


# -- the fast allocate routes are the documented FastAPI routes ------------------------------
def _requests_of_every_kind():
    good, batch = _good(), state("s2-n4-m2", np.random.default_rng(1), batch=2)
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
