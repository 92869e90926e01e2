"""The allocation service's loading and reloading of the models folder: bad folders explained,
reloads swapping whole registries, a model corrupted on disk, the shipped models."""

from __future__ import annotations

import shutil
import threading

import numpy as np
import pytest
from fastapi.testclient import TestClient
from standin import BAD, GOOD, JSON, good_body, state

from service.app import create_app
from service.schemas import AllocateResponse
from service.settings import Settings


def test_bad_folders_are_logged_with_their_reason(models_dir, caplog):
    with caplog.at_level("WARNING", logger="service.registry"):
        with TestClient(create_app(Settings(models_dir=models_dir))) as c:
            assert c.get("/healthz").json()["models_available"] == len(GOOD)
    logged = "\n".join(r.getMessage() for r in caplog.records)
    for mid, reason in BAD.items():
        assert f"model {mid} skipped: " in logged and reason in logged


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


def test_a_model_corrupted_on_disk_keeps_its_last_good_version_on_reload(models_dir, tmp_path):
    shutil.copytree(models_dir / "s1-n4-m2", tmp_path / "s1-n4-m2")
    actor = tmp_path / "s1-n4-m2" / "actor.onnx"
    good = actor.read_bytes()
    with TestClient(create_app(Settings(models_dir=tmp_path))) as c:
        want = c.post("/v1/models/s1-n4-m2/allocate", json=good_body()).json()
        actor.write_bytes(b"not an onnx file")
        r = c.post("/v1/models/reload", headers=JSON)
        assert r.status_code == 200
        row, = r.json()["models"]
        assert row["available"] and "onnxruntime cannot load it" in row["reload_error"]
        assert c.get("/v1/models").json()["models"][0]["reload_error"] == row["reload_error"]
        assert c.post("/v1/models/s1-n4-m2/allocate", json=good_body()).json() == want
        actor.write_bytes(good)
        c.post("/v1/models/reload", headers=JSON)
        assert c.get("/v1/models").json()["models"][0]["reload_error"] is None


def test_get_on_reload_is_405(client):
    r = client.get("/v1/models/reload")
    assert r.status_code == 405 and r.headers["allow"] == "POST", r.text
