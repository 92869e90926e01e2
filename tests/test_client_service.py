"""The simulation client against the real service (uvicorn on loopback), and its error lines."""

from __future__ import annotations

import json
import socket
import subprocess
import sys
import threading
import time
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from pathlib import Path

import pytest
from standin import write_model
from traces import PER_FLUSH, expected_entities, rows_per_entity, slot_rows

from clients import demo
from clients.simulate import run
from core.spec import generate

REPO = Path(__file__).resolve().parents[1]
KEY = "client-test-key"
MODEL = "s2-n4-m2"


pytestmark = pytest.mark.usefixtures("one_blas_thread")


@pytest.fixture(scope="module")
def client_models(tmp_path_factory) -> Path:
    """Two stand-ins the client drives (the service tests' folder holds broken ones too)."""
    root = tmp_path_factory.mktemp("client-models")
    write_model(root, MODEL, 2, 4, 2, seed=0)
    write_model(root, "s3-n4-m2", 3, 4, 2, seed=1)
    return root


@pytest.fixture(scope="module")
def service(client_models):
    """The real service, ``uvicorn service.app:app`` on a free 127.0.0.1 port, with an API key;
    its temporary log is removed once it is stopped."""
    with demo.Service(client_models, extra_env={"ALLOCATOR_API_KEY": KEY}) as svc:
        svc.wait_healthy()
        log = svc._log_path
        yield svc.url
    assert not log.exists()


def cli(capsys, *argv):
    """Run the CLI in-process: (exit status, stdout, stderr)."""
    code = run([str(a) for a in argv])
    out, err = capsys.readouterr()
    return code, out, err


def one_error_line(err: str) -> str:
    lines = err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: "), err
    assert "Traceback" not in err
    return lines[0]


def test_live_run_compares_policies_and_logs_every_slot(service, client_models, capsys, tmp_path):
    path = tmp_path / "trace.rrd"
    code, out, err = cli(capsys, "--url", service, "--model", MODEL, "--slots", 200,
                         "--compare", "greedy,round_robin", "--save", path, "--json",
                         "--api-key", KEY)
    assert code == 0, err
    summary = json.loads(out)
    assert summary["slots"] == 200 and summary["scenario"] == 2 and summary["model"] == MODEL
    names = [p["name"] for p in summary["policies"]]
    assert names == ["actor", "greedy", "round_robin"]  # as ?policy= names it
    for p in summary["policies"]:
        assert p["avg_sum_mse"] >= summary["floor"] - 1e-9
        assert p["latency_ms"]["p50"] > 0 and p["latency_ms"]["p99"] >= p["latency_ms"]["p50"]
        assert len(p["mean_aoi_per_sensor"]) == 4 and p["mean_aoi"] >= 1
        assert 0 <= p["delivery_rate"] <= 1
        # The service's predicted failure probabilities are core.access's on the same allocation.
        assert p["max_failure_probability_mismatch"] < 1e-9
    rows, _ = rows_per_entity(path)
    assert set(rows) == expected_entities(names, 4) | PER_FLUSH
    assert set(slot_rows(rows).values()) == {200}


def test_same_seed_gives_identical_traces_through_the_service(service, capsys):
    def digest(seed):
        code, out, err = cli(capsys, "--url", service, "--model", "s3-n4-m2", "--slots", 40,
                             "--seed", seed, "--compare", "persistent", "--no-rerun", "--json",
                             "--api-key", KEY)
        assert code == 0, err
        summary = json.loads(out)
        return summary["trace_digest"], [p["avg_sum_mse"] for p in summary["policies"]]

    a, b, c = digest(4), digest(4), digest(5)
    assert a == b and a[0] != c[0]


def test_human_summary_and_default_recording(service, capsys, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    code, out, err = cli(capsys, "--url", service, "--model", MODEL, "--slots", 20,
                         "--api-key", KEY)
    assert code == 0, err
    saved = list((tmp_path / "runs").glob("*.rrd"))
    assert len(saved) == 1
    rel = saved[0].relative_to(tmp_path)
    assert f"rerun {rel}" in out and "sum MSE (trace)" in out and "model's actor" in out


def test_connect_streams_to_a_running_viewer(service, capsys):
    """--connect against a real rerun gRPC server (the viewer binary, headless, loopback)."""
    import rerun_cli

    port = demo.free_port()
    binary = Path(rerun_cli.__file__).parent / "rerun"
    server = subprocess.Popen([str(binary), "--serve-grpc", "--bind", "127.0.0.1", "--port",
                               str(port)], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        url = f"rerun+http://127.0.0.1:{port}/proxy"
        for _ in range(100):  # until it listens (bounded)
            try:
                socket.create_connection(("127.0.0.1", port), timeout=0.2).close()
                break
            except OSError:
                time.sleep(0.1)
        code, out, err = cli(capsys, "--url", service, "--model", MODEL, "--api-key", KEY,
                             "--slots", 20, "--connect", url)
        assert code == 0, err
        assert f"streamed to the rerun viewer at {url}" in out
    finally:
        server.terminate()
        server.wait(10)


def test_service_down(capsys):
    code, _, err = cli(capsys, "--url", f"http://127.0.0.1:{demo.free_port()}", "--retries", 1,
                       "--no-rerun")
    assert code == 3
    assert "cannot reach the allocation service" in one_error_line(err) and "2 attempts" in err


def test_unknown_model(service, capsys):
    code, _, err = cli(capsys, "--url", service, "--model", "nope", "--api-key", KEY, "--no-rerun")
    assert code == 4
    line = one_error_line(err)
    assert "'nope'" in line and MODEL in line  # the service's own detail lists the models


def test_4xx_detail_is_printed(service, capsys):
    code, _, err = cli(capsys, "--url", service, "--model", MODEL, "--no-rerun")  # no API key
    assert code == 4
    line = one_error_line(err)
    assert "HTTP 401" in line and "Authorization: " in line and "API key" in line


def test_unreachable_viewer_and_bad_arguments(service, capsys, monkeypatch):
    code, _, err = cli(capsys, "--url", service, "--model", MODEL, "--api-key", KEY, "--slots", 5,
                       "--connect", f"rerun+http://127.0.0.1:{demo.free_port()}/proxy")
    assert code == 6 and "no rerun viewer at" in one_error_line(err)
    monkeypatch.delenv("DISPLAY", raising=False)
    monkeypatch.delenv("WAYLAND_DISPLAY", raising=False)
    code, _, err = cli(capsys, "--url", service, "--model", MODEL, "--api-key", KEY,
                       "--slots", 5, "--spawn")
    assert code == 6 and "--spawn: no display" in one_error_line(err)
    code, _, err = cli(capsys, "--url", "ftp://example", "--no-rerun")
    assert code == 1 and "--url" in one_error_line(err)
    code, _, err = cli(capsys, "--url", service, "--policy", "best", "--no-rerun")
    assert code == 1 and "unknown policy 'best'" in one_error_line(err)


class _Fake(BaseHTTPRequestHandler):
    """A non-conforming server: a card whose N disagrees with its spec, or an allocate 422."""

    card: dict = {}
    allocate_status = 422

    def _send(self, status, body):
        data = json.dumps(body).encode()
        self.send_response(status)
        self.send_header("content-type", "application/json")
        self.send_header("content-length", str(len(data)))
        self.end_headers()
        self.wfile.write(data)

    def do_GET(self):
        if self.path == "/healthz":
            self._send(200, {"status": "ok"})
        elif self.path.startswith("/v1/models/"):
            self._send(200, {"id": self.card["id"], "card": self.card})
        else:
            self._send(200, {"models": [{"id": self.card["id"], "available": True}]})

    def do_POST(self):
        self.rfile.read(int(self.headers.get("content-length", 0)))
        self._send(self.allocate_status, {"detail": "csi[1][0]: must be >= 1e-30"})

    def log_message(self, *args):
        pass


@pytest.fixture
def fake():
    spec = generate(3, 2, seed=0)
    _Fake.card = {"id": "fake", "scenario": 1, "n_sensors": 3, "n_channels": 2,
                  "system": json.loads(spec.to_json())}
    server = ThreadingHTTPServer(("127.0.0.1", 0), _Fake)
    thread = threading.Thread(target=server.serve_forever, kwargs={"poll_interval": 0.05},
                              daemon=True)
    thread.start()
    yield f"http://127.0.0.1:{server.server_address[1]}"
    server.shutdown()
    server.server_close()


def test_card_disagreeing_with_its_spec(fake, capsys):
    _Fake.card = {**_Fake.card, "n_sensors": 4}
    code, _, err = cli(capsys, "--url", fake, "--no-rerun")
    assert code == 5
    assert "N=4, M=2 but its system spec has N=3, M=2" in one_error_line(err)


def test_allocate_4xx_mid_run(fake, capsys):
    code, _, err = cli(capsys, "--url", fake, "--no-rerun", "--slots", 10)
    assert code == 4
    line = one_error_line(err)
    assert "HTTP 422" in line and "csi[1][0]: must be >= 1e-30" in line and "after 0 slots" in line


def test_script_entry_point_exits_with_one_line():
    """``python clients/simulate.py`` as a script: imports work, no traceback, status 3."""
    proc = subprocess.run(
        [sys.executable, "clients/simulate.py", "--url", f"http://127.0.0.1:{demo.free_port()}",
         "--retries", "0", "--no-rerun"], cwd=REPO, capture_output=True, text=True, timeout=120)
    assert proc.returncode == 3
    assert proc.stderr.strip().count("\n") == 0 and proc.stderr.startswith("error: ")
    assert "1 attempt)" in proc.stderr


def test_demo_end_to_end(client_models, tmp_path, capsys):
    out = tmp_path / "demo.rrd"
    code = demo.main(["--models", str(client_models), "--model", MODEL, "--slots", "40",
                      "--out", str(out)])
    stdout, stderr = capsys.readouterr()
    assert code == 0, stderr
    assert f"rerun {out}" in stdout and "greedy" in stdout and "persistent" in stdout
    assert "service stopped" in stderr
    rows, _ = rows_per_entity(out)
    assert set(slot_rows(rows).values()) == {40}


def test_the_default_model_is_the_demos_and_never_a_silent_pick():
    from clients.api import DEFAULT_MODEL, ClientError, choose_model
    rows = [{"id": "hard-s1-n10-m5", "available": True}, {"id": DEFAULT_MODEL, "available": True}]
    assert choose_model(rows, None) == DEFAULT_MODEL
    assert choose_model(rows, "hard-s1-n10-m5") == "hard-s1-n10-m5"
    assert choose_model(rows[:1], None) == "hard-s1-n10-m5"  # the only one served
    with pytest.raises(ClientError, match="give one of: a, b"):
        choose_model([{"id": "b"}, {"id": "a"}, {"id": "c", "available": False}], None)
