"""The event loop during bakes and heavy batches: ``/healthz`` latency while they run.

Starts ``python -m service`` on a free loopback port over a temporary models folder holding
the shipped ``generalist-s3`` and ``s2-n50-m25``; one thread polls ``GET /healthz`` every 5 ms
over a keep-alive connection while the main thread sends, one after the other:

- a hostile bake: one plant with a 600 x 600 diagonal ``A`` (300 eigenvalues >= 1), refused
  by the size bounds (422);
- valid bakes of ``generate(N, M, seed=1)`` at (20, 10) and (100, 50) (the bound's default);
- a batch of 3,000 states to ``s2-n50-m25`` (refused by ``max_batch_work``, 422) and the
  largest accepted one, with the server's RSS before, at its peak and after.

Prints one row per request (status, seconds, healthz p50 / p99 / max during it).

    .venv/bin/python benchmarks/service_bakes.py
"""

from __future__ import annotations

import http.client
import json
import os
import shutil
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from clients.demo import free_port  # noqa: E402
from core.spec import generate  # noqa: E402
from service.settings import Settings  # noqa: E402
from tests.standin import costly_plant_bake, rss_mb  # noqa: E402


def _post(port: int, path: str, body: bytes) -> tuple[int, float]:
    conn = http.client.HTTPConnection("127.0.0.1", port, timeout=600)
    start = time.perf_counter()
    conn.request("POST", path, body=body, headers={"Content-Type": "application/json"})
    r = conn.getresponse()
    r.read()
    conn.close()
    return r.status, time.perf_counter() - start


def _bake(n: int, m: int) -> bytes:
    return json.dumps({"generalist": "generalist-s3",
                       "system": generate(n, m, seed=1).model_dump(mode="json")}).encode()


def _batch(states: int) -> bytes:
    """Gains of one digit (1 or 2: high SNR), so that 3,000 states fit the body limit."""
    rng = np.random.default_rng(0)
    csi = np.array(["1", "2"])[rng.integers(0, 2, (states, 50, 25))]
    rows = ",".join("[" + ",".join("[" + ",".join(r) + "]" for r in s) + "]" for s in csi)
    return (f'{{"aoi": {json.dumps(rng.integers(1, 30, (states, 50)).tolist())}, '
            f'"csi": [{rows}]}}').encode()


def main() -> None:
    tmp = Path(tempfile.mkdtemp(prefix="bakes-"))
    for name in ("generalist-s3", "s2-n50-m25"):
        shutil.copytree(REPO / "models" / name, tmp / name)
    port = free_port()
    server = subprocess.Popen([sys.executable, "-m", "service", "--port", str(port),
                               "--log-level", "warning"], cwd=REPO,
                              env={**os.environ, "ALLOCATOR_MODELS_DIR": str(tmp)})
    try:
        for _ in range(600):
            try:
                probe = http.client.HTTPConnection("127.0.0.1", port, timeout=5)
                probe.request("GET", "/healthz")
                if probe.getresponse().status == 200:
                    break
            except OSError:
                time.sleep(0.1)
        latencies: list[float] = []
        stop = threading.Event()

        def poll():
            conn = http.client.HTTPConnection("127.0.0.1", port, timeout=60)
            while not stop.is_set():
                start = time.perf_counter()
                try:
                    conn.request("GET", "/healthz")
                    conn.getresponse().read()
                except OSError:  # counted as the time it took, then a new connection
                    conn.close()
                    conn = http.client.HTTPConnection("127.0.0.1", port, timeout=60)
                latencies.append(time.perf_counter() - start)
                time.sleep(0.005)

        poller = threading.Thread(target=poll, daemon=True)
        poller.start()
        most = Settings().max_batch_work // (50 * 25)
        batch = "/v1/models/s2-n50-m25/allocate/batch?policy=greedy"
        requests = [("bake: 600 x 600 plant", "/v1/models", costly_plant_bake()),
                    ("bake: (20, 10)", "/v1/models", _bake(20, 10)),
                    ("bake: (100, 50)", "/v1/models", _bake(100, 50)),
                    ("batch: 3,000 states at (50, 25)", batch, _batch(3000)),
                    (f"batch: {most} states at (50, 25)", batch, _batch(most))]
        rss0 = rss_mb(server.pid, "VmRSS")
        print(f"{'request':<34} {'MB':>5} {'status':>6} {'s':>7} {'healthz p50':>12} "
              f"{'p99':>8} {'max ms':>8} {'n':>5}")
        for label, path, body in requests:
            first = len(latencies)
            status, seconds = _post(port, path, body)
            during = np.array(latencies[first:]) * 1e3
            p50, p99, top = (np.percentile(during, 50), np.percentile(during, 99),
                             during.max()) if during.size else (np.nan,) * 3
            print(f"{label:<34} {len(body) / 1e6:>5.1f} {status:>6} {seconds:>7.2f} "
                  f"{p50:>12.1f} {p99:>8.1f} {top:>8.1f} {during.size:>5}")
        stop.set()
        poller.join(5)
        print(f"\nserver RSS: {rss0:.0f} MB at the start, peak {rss_mb(server.pid, 'VmHWM'):.0f}"
              f" MB, {rss_mb(server.pid, 'VmRSS'):.0f} MB at the end")
    finally:
        server.terminate()
        server.wait(15)
        shutil.rmtree(tmp, ignore_errors=True)


if __name__ == "__main__":
    main()
