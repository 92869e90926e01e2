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

pytestmark = pytest.mark.slow  # trains, runs Ray or starts servers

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
    yield from _serve([sys.executable, "-m", "uvicorn", "service.app:app", "--host",
                       "127.0.0.1", "--port", str(port), "--log-level", "warning"], env, port)


def _serve(command: list[str], env: dict, port: int):
    """Run the server ``command``, yield ``port`` once /healthz answers, stop it after."""
    proc = subprocess.Popen(command, cwd=REPO, env=env, stdout=subprocess.PIPE,
                            stderr=subprocess.STDOUT, text=True)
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


SLOW = 500  # slow connections held open at once


@pytest.fixture(scope="module")
def deadline_server(models_dir):
    """``python -m service`` (its protocol and limits) with 2-second header and body timeouts."""
    port = _free_port()
    env = {**os.environ, "ALLOCATOR_MODELS_DIR": str(models_dir), "ALLOCATOR_API_KEY": KEY,
           "ALLOCATOR_HEADER_TIMEOUT_S": "2", "ALLOCATOR_BODY_TIMEOUT_S": "2",
           "ALLOCATOR_MAX_CONNECTIONS": str(SLOW + 100)}
    yield from _serve([sys.executable, "-m", "service", "--port", str(port), "--log-level",
                       "warning"], env, port)


def _slow_connection(port: int, i: int) -> socket.socket:
    """Half a request: headers cut short (even i) or a body that stops after 10 bytes."""
    s = socket.create_connection(("127.0.0.1", port), timeout=10)
    if i % 2 == 0:
        s.sendall(b"POST /v1/models/s1-n4-m2/allocate HTTP/1.1\r\nHost: x\r\n")
    else:
        s.sendall(b"POST /v1/models/s1-n4-m2/allocate HTTP/1.1\r\nHost: x\r\n"
                  b"Content-Type: application/json\r\nContent-Length: 1000\r\n"
                  b"Authorization: Bearer " + KEY.encode() + b"\r\n\r\n" + b'{"aoi": [1,')
    return s


def test_slow_clients_are_cut_and_others_served(deadline_server):
    """500 half-sent requests open: others are served within 10 ms p99, and the slow ones are
    closed (headers) or answered 408 (bodies) once their 2 s have passed."""
    slow = [_slow_connection(deadline_server, i) for i in range(SLOW)]
    try:
        conn = http.client.HTTPConnection("127.0.0.1", deadline_server, timeout=10)
        rng = np.random.default_rng(0)
        bodies = [state("s1-n4-m2", rng) for _ in range(16)]
        times = []
        for k in range(200):
            start = time.perf_counter()
            status, _, _ = _request(conn, "POST", "/v1/models/s1-n4-m2/allocate",
                                    bodies[k % 16])
            times.append(time.perf_counter() - start)
            assert status == 200
        assert _request(conn, "GET", "/healthz")[0] == 200
        conn.close()
        assert np.percentile(times, 99) < 0.010, np.percentile(times, [50, 99])
        for i, s in enumerate(slow):
            s.settimeout(8)
            answer = s.recv(4096)
            if i % 2 == 0:
                assert answer == b"", answer[:80]  # closed without a word
            else:
                assert answer.startswith(b"HTTP/1.1 408"), answer[:80]
    finally:
        for s in slow:
            s.close()
