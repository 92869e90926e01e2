"""The service under a real uvicorn on a free loopback port, and a bounded concurrent load."""

from __future__ import annotations

import http.client
import json
import os
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest
from standin import state

REPO = Path(__file__).resolve().parents[1]
KEY = "load-test-key"
CLIENTS, SECONDS = 16, 3.0


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _request(conn, method, path, body=None, key=KEY):
    headers = {"Authorization": f"Bearer {key}"}
    if body is not None:
        headers["Content-Type"] = "application/json"
        body = json.dumps(body)
    conn.request(method, path, body=body, headers=headers)
    r = conn.getresponse()
    return r.status, r.getheader("content-type"), r.read()


@pytest.fixture(scope="module")
def server(models_dir):
    port = _free_port()
    env = {**os.environ, "ALLOCATOR_MODELS_DIR": str(models_dir), "ALLOCATOR_API_KEY": KEY}
    proc = subprocess.Popen(
        [sys.executable, "-m", "uvicorn", "service.app:app", "--host", "127.0.0.1",
         "--port", str(port), "--log-level", "warning"],
        cwd=REPO, env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    deadline = time.monotonic() + 90
    try:
        while True:
            if proc.poll() is not None:
                pytest.fail(f"uvicorn exited: {proc.stdout.read()}")
            try:
                conn = http.client.HTTPConnection("127.0.0.1", port, timeout=5)
                if _request(conn, "GET", "/healthz")[0] == 200:
                    conn.close()
                    break
            except OSError:
                if time.monotonic() > deadline:
                    pytest.fail("uvicorn did not start within 90 s")
                time.sleep(0.2)
        yield port
    finally:
        proc.terminate()
        try:
            proc.wait(15)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait(5)


def test_real_uvicorn_serves_every_route(server):
    conn = http.client.HTTPConnection("127.0.0.1", server, timeout=10)  # one keep-alive conn
    status, ctype, body = _request(conn, "GET", "/healthz", key="")
    assert status == 200 and ctype == "application/json"
    assert _request(conn, "GET", "/v1/models", key="wrong")[0] == 401
    status, _, body = _request(conn, "GET", "/v1/models")
    assert status == 200 and "s3-n4-m2" in {m["id"] for m in json.loads(body)["models"]}
    assert _request(conn, "GET", "/v1/models/s3-n4-m2")[0] == 200
    rng = np.random.default_rng(0)
    status, _, body = _request(conn, "POST", "/v1/models/s3-n4-m2/allocate", state("s3-n4-m2", rng))
    out = json.loads(body)
    assert status == 200 and out["channel"] is None and len(out["power_w"]) == 4
    status, _, body = _request(conn, "POST", "/v1/models/s1-n4-m2/allocate/batch?policy=greedy",
                               state("s1-n4-m2", rng, batch=3))
    assert status == 200 and len(json.loads(body)["channel"]) == 3
    status, _, body = _request(conn, "POST", "/v1/models/s1-n4-m2/allocate",
                               {"aoi": [1], "csi": [[1e-3, 1e-3]] * 4})
    assert status == 422 and json.loads(body)["field"] == "aoi"
    assert _request(conn, "POST", "/v1/models/reload", {})[0] == 200
    assert _request(conn, "GET", "/metrics", key="")[0] == 401  # it follows the key
    status, ctype, body = _request(conn, "GET", "/metrics")
    assert status == 200 and ctype.startswith("text/plain")
    assert b'allocator_requests_total{method="POST",model="s3-n4-m2"' in body
    conn.close()


def test_bounded_concurrent_load_has_no_errors(server):
    """16 keep-alive clients for 3 s on loopback: every answer a 200."""
    counts, failures = [], []
    stop_at = time.monotonic() + SECONDS

    def client(i):
        rng = np.random.default_rng(i)
        mids = ["s1-n4-m2", "s2-n4-m2", "s2naive-n4-m2", "s3-n4-m2", "s3-n5-m3"]
        conn = http.client.HTTPConnection("127.0.0.1", server, timeout=30)
        n = 0
        try:
            while time.monotonic() < stop_at and n < 2000:
                mid = mids[(i + n) % len(mids)]
                if n % 10 == 9:
                    path, body = f"/v1/models/{mid}/allocate/batch", state(mid, rng, batch=8)
                else:
                    policy = ("actor", "round_robin", "greedy", "persistent")[n % 4]
                    path = f"/v1/models/{mid}/allocate?policy={policy}"
                    body = {**state(mid, rng), "slot": n}
                status, _, payload = _request(conn, "POST", path, body)
                if status != 200:
                    failures.append((status, payload[:200]))
                n += 1
        except Exception as exc:  # a dropped connection is a failure too
            failures.append(("exception", repr(exc)))
        finally:
            conn.close()
            counts.append(n)

    threads = [threading.Thread(target=client, args=(i,)) for i in range(CLIENTS)]
    for t in threads:
        t.start()
    for t in threads:
        t.join(SECONDS + 60)
    assert not failures, failures[:5]
    assert len(counts) == CLIENTS and all(c > 0 for c in counts)
    conn = http.client.HTTPConnection("127.0.0.1", server, timeout=10)
    status, _, body = _request(conn, "GET", "/metrics")
    assert b'status="5' not in body  # no 5xx was ever counted
    conn.close()
