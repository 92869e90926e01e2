"""The service under hostile bakes, heavy batches and several workers: nothing blocks the event
loop, nothing grows without bound, every accepted state is answered."""

from __future__ import annotations

import http.client
import json
import os
import shutil
import subprocess
import sys
import threading
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import numpy as np
import pytest
from fastapi.testclient import TestClient
from standin import GOOD, costly_plant_bake, rss_mb, state
from test_service_uvicorn import _free_port, _serve

from core.artifact import check_model_id
from core.plant import MAX_AOI
from core.spec import SystemSpec, generate
from service.app import create_app
from service.settings import Settings

REPO = Path(__file__).resolve().parents[1]
SHIPPED = REPO / "models"
JSON = {"Content-Type": "application/json"}


@pytest.fixture()
def models(tmp_path) -> Path:
    """A models folder holding the shipped scenario-3 generalist and one shipped model."""
    folder = tmp_path / "models"
    for name in ("generalist-s3", "s2-n10-m5"):
        shutil.copytree(SHIPPED / name, folder / name)
    return folder


def _bake_body(spec: SystemSpec, model_id: str | None = None) -> dict:
    body = {"generalist": "generalist-s3", "system": spec.model_dump(mode="json")}
    return body if model_id is None else {**body, "id": model_id}


def _post(port: int, path: str, body: bytes, method: str = "POST") -> tuple[int, dict]:
    conn = http.client.HTTPConnection("127.0.0.1", port, timeout=120)
    try:
        conn.request(method, path, body=body, headers=JSON)
        r = conn.getresponse()
        return r.status, json.loads(r.read() or b"null")
    finally:
        conn.close()


def _get(port: int, path: str, method: str = "GET") -> int:
    conn = http.client.HTTPConnection("127.0.0.1", port, timeout=10)  # a new connection each
    try:
        conn.request(method, path)
        r = conn.getresponse()
        r.read()
        return r.status
    finally:
        conn.close()


def _server(models: Path, *args: str, **env: str):
    port = _free_port()
    environ = {**os.environ, "ALLOCATOR_MODELS_DIR": str(models), **env}
    return _serve([sys.executable, "-m", "service", "--port", str(port), "--log-level",
                   "warning", *args], environ, port), port


# -- item 1: bakes run off the event loop, bounded, with a deadline ----------------------------
@pytest.mark.slow
def test_healthz_stays_fast_during_hostile_and_valid_bakes(models):
    gen, port = _server(models)
    next(gen)
    try:
        latencies, stop = [], threading.Event()

        def poll():
            conn = http.client.HTTPConnection("127.0.0.1", port, timeout=60)
            while not stop.is_set():
                start = time.perf_counter()
                conn.request("GET", "/healthz")
                conn.getresponse().read()
                latencies.append(time.perf_counter() - start)
                time.sleep(0.005)
            conn.close()

        poller = threading.Thread(target=poll)
        poller.start()
        status, out = _post(port, "/v1/models", costly_plant_bake())
        assert status == 422 and out["field"] == "system.plants.0.A", out
        assert "bake_max_state_dim" in out["detail"]
        valid = json.dumps(_bake_body(generate(20, 10, seed=3), "plant-20-10")).encode()
        status, out = _post(port, "/v1/models", valid)
        assert status == 201, out
        stop.set()
        poller.join()
        assert len(latencies) > 20
        assert np.percentile(latencies, 99) < 0.050, sorted(latencies)[-5:]
    finally:
        next(gen, None)


@pytest.mark.slow
def test_sizes_above_the_settings_are_refused_naming_the_field(models):
    settings = Settings(models_dir=models, bake_max_sensors=5, bake_max_channels=2)
    with TestClient(create_app(settings)) as c:
        r = c.post("/v1/models", json=_bake_body(generate(6, 2, seed=0)))
        assert r.status_code == 422 and r.json()["field"] == "system.plants"
        assert "bake_max_sensors" in r.json()["detail"]
        r = c.post("/v1/models", json=_bake_body(generate(4, 3, seed=0)))
        assert r.status_code == 422 and r.json()["field"] == "system.channel.transitions.0"
        assert sorted(p.name for p in models.iterdir()) == ["generalist-s3", "s2-n10-m5"]


@pytest.mark.slow
def test_a_bake_past_its_deadline_is_killed_and_leaves_nothing(models):
    settings = Settings(models_dir=models, bake_timeout_s=0.05)
    with TestClient(create_app(settings)) as c:
        r = c.post("/v1/models", json=_bake_body(generate(4, 2, seed=0), "late"))
        assert r.status_code == 422 and "bake_timeout_s" in r.json()["detail"]
        assert sorted(p.name for p in models.iterdir()) == ["generalist-s3", "s2-n10-m5"]
        assert c.app.state.bakery.pids == []  # killed, not kept


@pytest.mark.slow
def test_bake_workers_are_reused_and_replaced_after_a_kill(models):
    with TestClient(create_app(Settings(models_dir=models, watch_interval_s=None))) as c:
        bakery = c.app.state.bakery
        assert c.post("/v1/models", json=_bake_body(generate(4, 2, seed=0), "one")).status_code == 201
        first = bakery.pids
        r = c.post("/v1/models", json=_bake_body(generate(4, 2, seed=1), "two"))
        assert r.status_code == 201 and bakery.pids == first  # the same child baked both
        os.kill(first[0], 9)  # a worker that died between bakes is replaced
        assert c.post("/v1/models", json=_bake_body(generate(4, 2, seed=2), "three")).status_code == 201
        assert len(bakery.pids) == 1 and bakery.pids != first


# -- item 2: memory and work per request are bounded ----------------------------------------
def _server_pid(port: int) -> int:
    out = subprocess.run(["ss", "-Hltnp", f"sport = :{port}"], capture_output=True, text=True)
    return int(out.stdout.split("pid=")[1].split(",")[0])


def _states(n: int, m: int, batch: int, seed: int = 0) -> bytes:
    rng = np.random.default_rng(seed)
    return json.dumps({"aoi": rng.integers(1, 30, (batch, n)).tolist(),
                       "csi": (10.0 ** rng.uniform(-8, -1, (batch, n, m))).tolist()}).encode()


@pytest.mark.slow
@pytest.mark.skipif(shutil.which("ss") is None, reason="needs ss (iproute2) to find the pid")
def test_a_heavy_batch_is_refused_before_it_is_computed_and_memory_returns(tmp_path):
    models = tmp_path / "models"
    shutil.copytree(SHIPPED / "s2-n50-m25", models / "s2-n50-m25")
    gen, port = _server(models, ALLOCATOR_MAX_BATCH_WORK=str(60 * 50 * 25))
    next(gen)
    try:
        pid = _server_pid(port)
        path = "/v1/models/s2-n50-m25/allocate/batch?policy=greedy"
        status, out = _post(port, path, _states(50, 25, 61))
        assert status == 422 and "max_batch_work" in out["detail"]
        before = rss_mb(pid)
        for seed in range(2):
            status, out = _post(port, path, _states(50, 25, 60, seed))
            assert status == 200 and len(out["channel"]) == 60
        assert rss_mb(pid) - before < 300
        assert rss_mb(pid, "VmHWM") - before < 1000  # the peak too: decided in chunks
    finally:
        next(gen, None)


def test_chunked_decisions_equal_one_call(models_dir):
    """A batch decided in chunks answers as the same states one by one."""
    with TestClient(create_app(Settings(models_dir=models_dir))) as c:
        model = c.app.state.registry.get("s3pack-n5-m3")
        body = state("s3pack-n5-m3", np.random.default_rng(3), batch=7)
        aoi, csi = np.array(body["aoi"]), np.array(body["csi"])
        import core.decision
        whole = model.decide(aoi, csi, 0, "greedy")
        old = core.decision.CHUNK_WORK
        core.decision.CHUNK_WORK = 5 * 5 * 3 * 2  # two states a chunk
        try:
            chunked = model.decide(aoi, csi, 0, "greedy")
        finally:
            core.decision.CHUNK_WORK = old
        np.testing.assert_array_equal(whole.allocation.power, chunked.allocation.power)
        np.testing.assert_array_equal(whole.failure, chunked.failure)
        np.testing.assert_array_equal(whole.expected_cost, chunked.expected_cost)


@pytest.mark.parametrize("policy", ["actor", "greedy"])
def test_batch_split_across_threads_equals_one_call(models_dir, policy, monkeypatch):
    """A batch decided in parts on threads (as the service does above offload_work) answers
    as one call, in process and over the batch route."""
    body = state("s3pack-n5-m3", np.random.default_rng(4), batch=40)
    aoi, csi = np.array(body["aoi"]), np.array(body["csi"])
    seen = []

    def map_fn(fn, chunks):
        seen.append(len(chunks))
        with ThreadPoolExecutor(2) as pool:
            return list(pool.map(fn, chunks))
    with TestClient(create_app(Settings(models_dir=models_dir))) as c:
        model = c.app.state.registry.get("s3pack-n5-m3")
        whole = model.decide(aoi, csi, 0, policy)
        model.decide(aoi, csi, 0, policy, parts=2, map_fn=map_fn)
        assert seen == []  # a millisecond's batch is not worth two threads
        monkeypatch.setattr("core.decision.MIN_PART_SECONDS", 0.0)  # split however fast
        split = model.decide(aoi, csi, 0, policy, parts=2, map_fn=map_fn)
        assert seen == [2]
        for a, b in ((whole.allocation.channel, split.allocation.channel),
                     (whole.allocation.power, split.allocation.power),
                     (whole.failure, split.failure), (whole.expected_cost, split.expected_cost)):
            np.testing.assert_array_equal(a, b)
        inline = c.post(f"/v1/models/s3pack-n5-m3/allocate/batch?policy={policy}", json=body)
    with TestClient(create_app(Settings(models_dir=models_dir, offload_work=0,
                                        compute_threads=2))) as c:
        offloaded = c.post(f"/v1/models/s3pack-n5-m3/allocate/batch?policy={policy}", json=body)
    assert inline.status_code == offloaded.status_code == 200
    assert inline.json() == offloaded.json()


# -- item 3: every accepted AoI is answered by every policy --------------------------------
AOIS = [0, 1, 2, 30, 200, 1400, 3000, MAX_AOI]


@pytest.mark.parametrize("model_id", sorted(GOOD))
@pytest.mark.parametrize("policy", ["actor", "greedy", "round_robin", "persistent"])
def test_every_policy_answers_every_accepted_aoi(models_dir, model_id, policy):
    _, _, n, m = GOOD[model_id]
    rng = np.random.default_rng(0)
    aoi = np.array([np.roll(np.resize(AOIS, n), k) for k in range(len(AOIS))])
    aoi[-1] = MAX_AOI  # every sensor at the largest AoI
    csi = 10.0 ** rng.uniform(-30, 30, (len(aoi), n, m))
    with TestClient(create_app(Settings(models_dir=models_dir))) as c:
        r = c.post(f"/v1/models/{model_id}/allocate/batch?policy={policy}",
                   json={"aoi": aoi.tolist(), "csi": csi.tolist()})
        assert r.status_code == 200, r.text
        failure = np.array(r.json()["failure_probability"])
        assert np.isfinite(failure).all() and ((failure >= 0) & (failure <= 1)).all()
        one = c.post(f"/v1/models/{model_id}/allocate?policy={policy}",
                     json={"aoi": aoi[-1].tolist(), "csi": csi[-1].tolist()})
        assert one.status_code == 200, one.text


# -- item 4: one id, one model -----------------------------------------------------------------
@pytest.mark.slow
def test_concurrent_bakes_of_one_id_give_one_201_and_one_409(models):
    gen, port = _server(models)
    next(gen)
    try:
        for round_ in range(3):
            bodies = [json.dumps(_bake_body(generate(4, 2, seed=s), f"same-{round_}")).encode()
                      for s in (10, 11)]
            results = [None, None]

            def bake(i):
                results[i] = _post(port, "/v1/models", bodies[i])
            threads = [threading.Thread(target=bake, args=(i,)) for i in (0, 1)]
            for t in threads:
                t.start()
            for t in threads:
                t.join()
            assert sorted(s for s, _ in results) == [201, 409], results
            winner = results[[s for s, _ in results].index(201)]
            card = json.loads((models / f"same-{round_}" / "card.json").read_text())
            # the model on disk is the system of the client that was told 201
            spec = SystemSpec.model_validate(card["system"])
            assert spec.to_json() == generate(4, 2, seed=10 + [s for s, _ in results].index(201)
                                              ).to_json(), winner
    finally:
        next(gen, None)


@pytest.mark.slow
def test_the_cli_refuses_an_existing_id_unless_forced(tmp_path):
    from training import export as ex
    models = tmp_path / "models"
    spec_path = tmp_path / "spec.json"
    generate(4, 2, seed=0).save(spec_path)
    args = ["--generalist", str(SHIPPED / "generalist-s3"), "--system", str(spec_path),
            "--no-eval", "--models", str(models), "--id", "mine"]
    ex.main(args)
    first = (models / "mine" / "card.json").stat().st_ino
    with pytest.raises(SystemExit, match="--force"):
        ex.main(args)
    assert (models / "mine" / "card.json").stat().st_ino == first
    ex.main([*args, "--force"])
    assert (models / "mine" / "card.json").stat().st_ino != first


# -- items 5 and 6: several workers, DELETE, bounds, incremental reloads -----------------------
@pytest.mark.slow
def test_two_workers_serve_one_registry_within_a_second(models):
    gen, port = _server(models, "--workers", "2")
    next(gen)
    try:
        body = json.dumps(_bake_body(generate(4, 2, seed=5), "shared")).encode()
        assert _post(port, "/v1/models", body)[0] == 201
        time.sleep(1.0)
        assert [_get(port, "/v1/models/shared") for _ in range(20)] == [200] * 20
        assert _post(port, "/v1/models/shared", b"", method="DELETE")[0] == 200
        time.sleep(1.0)
        assert [_get(port, "/v1/models/shared") for _ in range(20)] == [404] * 20
    finally:
        next(gen, None)


@pytest.mark.slow
def test_delete_removes_baked_models_only_and_max_models_bounds_them(models):
    settings = Settings(models_dir=models, max_models=1, watch_interval_s=None)
    with TestClient(create_app(settings)) as c:
        assert c.post("/v1/models", json=_bake_body(generate(4, 2, seed=0), "a")).status_code == 201
        r = c.post("/v1/models", json=_bake_body(generate(4, 2, seed=1), "b"))
        assert r.status_code == 507 and "max_models" in r.json()["detail"]
        r = c.delete("/v1/models/s2-n10-m5")
        assert r.status_code == 403 and "allow_delete_shipped" in r.json()["detail"]
        assert c.delete("/v1/models/generalist-s3").status_code == 403
        assert c.delete("/v1/models/nope").status_code == 404
        r = c.delete("/v1/models/a")
        assert r.status_code == 200 and r.json()["deleted"] is True
        assert c.get("/v1/models/a").status_code == 404 and not (models / "a").exists()
        assert c.post("/v1/models", json=_bake_body(generate(4, 2, seed=1), "b")).status_code == 201
    allowed = Settings(models_dir=models, allow_delete_shipped=True, watch_interval_s=None)
    with TestClient(create_app(allowed)) as c:
        assert c.delete("/v1/models/s2-n10-m5").status_code == 200


@pytest.mark.slow
def test_a_bake_reloads_only_what_changed(models):
    with TestClient(create_app(Settings(models_dir=models, watch_interval_s=None))) as c:
        before = c.app.state.registry.models["s2-n10-m5"]
        assert c.post("/v1/models", json=_bake_body(generate(4, 2, seed=0), "new")).status_code == 201
        assert c.app.state.registry.models["s2-n10-m5"] is before  # not loaded again
        assert c.post("/v1/models/reload", headers=JSON).status_code == 200
        assert c.app.state.registry.models["s2-n10-m5"] is before


def test_a_large_request_is_decided_off_the_event_loop(models_dir, monkeypatch):
    from service.registry import LoadedModel
    seen, real = [], LoadedModel.decide

    def spy(self, *args, **kwargs):
        seen.append(threading.current_thread())
        return real(self, *args, **kwargs)
    monkeypatch.setattr(LoadedModel, "decide", spy)
    # s3-n5-m3: 15 states x N x M > 14, offloaded; s1-n4-m2: 8, inline
    with TestClient(create_app(Settings(models_dir=models_dir, offload_work=14))) as c:
        loop = c.portal.call(threading.current_thread)
        for mid in ("s3-n5-m3", "s1-n4-m2"):
            body = state(mid, np.random.default_rng(0))
            assert c.post(f"/v1/models/{mid}/allocate", json=body).status_code == 200
    assert seen[0] is not loop and seen[1] is loop


# -- items 7-10: bounds, ids, HEAD, self-contained docs ---------------------------------------
@pytest.mark.parametrize("field,value", [
    ("p_max_dbm", 4000), ("p_max_dbm", 1e6), ("noise_dbm", 1e6), ("noise_dbm", -1e6),
    ("noise_dbm", -4000), ("blocklength", 10**30), ("blocklength", 10**400), ("rate", 1e9)])
def test_radio_numbers_have_physical_bounds(field, value):
    spec = generate(2, 1, seed=0).model_dump(mode="json")
    spec["radio"][field] = value
    with pytest.raises(ValueError, match=f"radio.{field}"):
        SystemSpec.model_validate_json(json.dumps(spec))


@pytest.mark.slow
def test_a_radio_extreme_bake_is_a_422_naming_the_field(models):
    spec = generate(2, 1, seed=0).model_dump(mode="json")
    spec["radio"]["noise_dbm"] = -1e6
    with TestClient(create_app(Settings(models_dir=models))) as c:
        r = c.post("/v1/models", json={"generalist": "generalist-s3", "system": spec})
        assert r.status_code == 422 and r.json()["field"] == "system.radio.noise_dbm", r.text


@pytest.mark.parametrize("bad", ["reload", "Reload", "CON", "nul", "COM1", "LPT1.", "aux.txt",
                                 "x..", "../x", ".hidden", ""])
def test_ids_that_cannot_be_served_or_moved_are_refused(bad):
    with pytest.raises(ValueError):
        check_model_id(bad)


@pytest.mark.slow
def test_a_reserved_id_is_a_422_on_bake_and_unavailable_as_a_folder(models):
    shutil.copytree(models / "s2-n10-m5", models / "CON")
    with TestClient(create_app(Settings(models_dir=models))) as c:
        r = c.post("/v1/models", json=_bake_body(generate(4, 2, seed=0), "reload"))
        assert r.status_code == 422 and r.json()["field"] == "id", r.text
        assert "device name" in c.get("/v1/models/CON").json()["detail"]


def test_head_healthz_and_docs_reach_no_outside_host(models_dir):
    with TestClient(create_app(Settings(models_dir=models_dir))) as c:
        r = c.head("/healthz")
        assert r.status_code == 200 and r.content == b""
        swagger = c.get("/docs").text
        assert '"validatorUrl": null' in swagger
        for page in ("/docs", "/redoc"):
            html = c.get(page).text
            assert "https://" not in html.replace("https://fastapi.tiangolo.com", ""), page
        redoc = c.get("/docs-assets/redoc.standalone.js")
        assert redoc.status_code == 200 and b"cdn.redoc.ly" not in redoc.content
        assert len(redoc.content) > 1_000_000


def test_report_reads_baked_cards(tmp_path):
    from training import report
    models = tmp_path / "models"
    shutil.copytree(SHIPPED / "s2-n10-m5", models / "s2-n10-m5")
    card = json.loads((SHIPPED / "s2-n10-m5" / "card.json").read_text())
    baked = {k: v for k, v in card.items() if k != "training"}
    baked.update(id="baked-one", baked_from={"generalist": "generalist-s2"}, recipe="generalist")
    (models / "baked-one").mkdir()
    (models / "baked-one" / "card.json").write_text(json.dumps(baked))
    text = report.markdown(models)
    assert "| baked-one |" in text and "| s2-n10-m5 |" in text


def test_leftovers_of_a_dead_writer_are_removed_at_start_and_live_ones_kept(models):
    from core.artifact import staging_folder
    old, fresh = staging_folder(models, "dead"), staging_folder(models, "live")
    os.utime(old, (time.time() - 3600, time.time() - 3600))
    mine = models / ".my-notes"
    mine.mkdir()
    with TestClient(create_app(Settings(models_dir=models, bake_timeout_s=60))):
        assert not old.exists() and fresh.exists() and mine.exists()
