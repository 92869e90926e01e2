"""The allocation service's errors: every bad request a 4xx naming the field (never a 500),
unknown and unavailable models, hostile bodies and clients, a failing model's JSON 500."""

from __future__ import annotations

import asyncio
import json
import time

import numpy as np
import pytest
from fastapi.testclient import TestClient
from standin import BAD, BAD_BODIES, JSON, good_body, state

from service.app import create_app
from service.settings import Settings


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


@pytest.mark.parametrize("field,mutate", BAD_BODIES)
def test_bad_body_is_422_naming_the_field(client, field, mutate):
    r = client.post("/v1/models/s2-n4-m2/allocate", json=mutate(good_body()))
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
    body = good_body()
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
    r = client.post(f"/v1/models/s2-n4-m2/allocate?{query}", json=good_body())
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
        r = client.post("/v1/models/s2-n4-m2/allocate", json=mutate(good_body()))
        assert r.status_code == 422 and r.json()["field"] == field, r.text
    assert client.post("/v1/models/s2-n4-m2/allocate", json=good_body()).status_code == 200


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


def _good():  # by this name: the ids of test_post_routes_take_json_only
    return good_body()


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
    r = client.post(f"/v1/models/s2-n4-m2/allocate?{query}", json=good_body())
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
        assert c.post("/v1/models/s2-n4-m2/allocate", json=good_body()).status_code == 200
