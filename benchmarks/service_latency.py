"""Latency and throughput of the allocation service, beside its floors.

Starts ``python -m service`` (uvicorn, one worker, no access log) on a free loopback port and
measures, for every model:

- ``ort``: the bare onnxruntime call of the actor (batch 1, one thread), in this process;
- ``decide``: the service's whole computation without HTTP (actor + ``core.mapping`` +
  ``core.access`` failure probabilities + expected cost), in this process;
- ``app``: the whole ASGI app called in this process (FastAPI routing and dependencies,
  middleware, body parsing, decide, JSON), no socket and no server;
- ``p50``/``p99``: one-slot ``POST /v1/models/{id}/allocate`` over one keep-alive connection;
- ``req/s``: the same with 8 connections;
- ``batch dec/s``: decisions per second of ``/allocate/batch`` (B states a request, 1 connection);

and the same latency and throughput for ``GET /healthz``, the no-op route (same app,
middleware and dependencies, no computation). Requests cycle through 64 random states per
model (gains drawn from the spec's levels, AoI 1..10). HTTP is measured with wrk (Debian
package ``wrk``) when it is installed, else with a lean keep-alive socket client (not httpx,
which alone adds ~1 ms a request).

Two measurements behind the service's and the client's settings (loaded 2-core machine): a
multi-threaded OpenBLAS makes tiny solves slow (a 4x4 triangular solve 29 ms instead of
0.14 ms; a 2x2 solve inside scipy's DARE 49 ms), hence one BLAS thread in ``service`` and
``clients``; httpx costs 1-3 ms a request (GET /healthz 3.4 ms vs 0.5 ms with ``http.client``),
hence the client's stdlib connection.

Models: the shipped ones in models/ (or ``--models DIR``; ``--only REGEX`` keeps those whose
id matches), and for each size of ``--standins`` (default: the sizes of ``--sizes``, (10, 5)
and (50, 25), that no shipped model has) untrained stand-ins of the paper's actor size (hidden
ceil(70K), ceil(50K), ceil(30K)) for scenarios 1-3 and the paper's mappings, built with
onnx.helper (tests/standin.py; the widths of training.common.hidden_sizes).

Before/after in one run: ``--baseline DIR`` serves the same models from a second checkout (say
the commit before a change, ``git archive <commit> | tar -x -C DIR``) by a second server beside
this one, and measures each model's HTTP runs on both servers one after the other; the table
then adds the baseline's p50 and CPU per request and the ratios new / baseline (the ratios
are what to compare: both servers see the same load at nearly the same time).
``--baseline-models DIR`` has the baseline server serve that models folder instead (the
models before a retraining, under the same ids), with this checkout's code unless
``--baseline`` names another.

    .venv/bin/python benchmarks/service_latency.py            # ~5 minutes
    .venv/bin/python benchmarks/service_latency.py --seconds 2 --sizes 10x5
    .venv/bin/python benchmarks/service_latency.py --baseline /tmp/before --only 'n10-m5'
    .venv/bin/python benchmarks/service_latency.py --baseline-models /tmp/before/models
"""

from __future__ import annotations

import argparse
import os
import re
import shutil
import socket
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")  # as the service does (service/__init__)

import numpy as np  # noqa: E402
import orjson  # noqa: E402

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from service.registry import load_registry  # noqa: E402
from service.settings import DEFAULT_MODELS_DIR, Settings  # noqa: E402

STATES = 64


# -- models ----------------------------------------------------------------------------------
def build_standins(root: Path, sizes, scenarios) -> None:
    from tests.standin import write_model
    from training.common import hidden_sizes

    for n, m in sizes:
        for s in scenarios:
            write_model(root, f"s{s}-n{n}-m{m}-standin", s, n, m, seed=s,
                        hidden=hidden_sizes(n, m))


def link_models(source: Path, dest: Path) -> set:
    """Link every model folder of ``source`` into ``dest`` (made if missing); the (N, M) of
    the servable ones (generalists are baked, not served)."""
    dest.mkdir(parents=True, exist_ok=True)
    have = set()
    folders = sorted(p for p in source.iterdir() if p.is_dir()) if source.is_dir() else []
    for folder in folders:
        if (folder / "actor.onnx").is_file() and (folder / "card.json").is_file():
            (dest / folder.name).symlink_to(folder.resolve(), target_is_directory=True)
            card = orjson.loads((folder / "card.json").read_bytes())
            if card.get("kind") != "generalist":
                have.add((card["n_sensors"], card["n_channels"]))
    return have


def random_states(model, rng, count):
    levels = model.spec.gain_levels_array
    n, m = model.n_sensors, model.n_channels
    aoi = rng.integers(1, 11, (count, n))
    csi = levels[rng.integers(0, len(levels), (count, n, m))]
    return aoi, csi


def percentiles_us(samples) -> tuple[float, float]:
    a = np.asarray(samples) * 1e6
    return float(np.percentile(a, 50)), float(np.percentile(a, 99))


def time_calls(fn, args_list, seconds: float, max_calls: int = 20000) -> list[float]:
    out, end, i = [], time.perf_counter() + seconds, 0
    while time.perf_counter() < end and i < max_calls:
        args = args_list[i % len(args_list)]
        t = time.perf_counter()
        fn(*args)
        out.append(time.perf_counter() - t)
        i += 1
    return out


# -- the app in this process, without a server (FastAPI + middleware + parse + decide + JSON) --
class InProcessApp:
    """Calls the ASGI app directly (lifespan run once): the app's share of a request."""

    def __init__(self, models_dir: Path):
        import asyncio

        from service.app import create_app

        self.loop = asyncio.new_event_loop()
        self.app = create_app(Settings(models_dir=models_dir))
        self._inbox, self._outbox = asyncio.Queue(), asyncio.Queue()
        scope = {"type": "lifespan", "asgi": {"version": "3.0"}, "state": {}}
        self.loop.run_until_complete(self._inbox.put({"type": "lifespan.startup"}))
        self._task = self.loop.create_task(self.app(scope, self._inbox.get, self._outbox.put))
        self.loop.run_until_complete(self._outbox.get())

    def close(self) -> None:
        self.loop.run_until_complete(self._inbox.put({"type": "lifespan.shutdown"}))
        self.loop.run_until_complete(self._outbox.get())
        self.loop.run_until_complete(self._task)
        self.loop.close()

    def _call(self, path: str, body: bytes):
        scope = {"type": "http", "asgi": {"version": "3.0"}, "http_version": "1.1",
                 "method": "POST", "scheme": "http", "path": path, "raw_path": path.encode(),
                 "query_string": b"", "root_path": "", "client": ("127.0.0.1", 1),
                 "server": ("127.0.0.1", 80), "state": {},
                 "headers": [(b"content-type", b"application/json"),
                             (b"content-length", str(len(body)).encode())]}
        status = []

        async def receive():
            return {"type": "http.request", "body": body, "more_body": False}

        async def send(message):
            if message["type"] == "http.response.start":
                status.append(message["status"])

        self.loop.run_until_complete(self.app(scope, receive, send))
        assert status == [200], status

    def time(self, path: str, bodies: list[bytes], seconds: float) -> float:
        """p50 in microseconds of POST ``path`` over the bodies, for ``seconds``."""
        return percentiles_us(time_calls(self._call, [(path, b) for b in bodies], seconds,
                                         2000))[0]


# -- server ----------------------------------------------------------------------------------
def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def start_server(models_dir: Path, port: int, code: Path = REPO) -> subprocess.Popen:
    """``python -m service`` of the checkout ``code`` serving ``models_dir`` on ``port``."""
    env = {**os.environ, "ALLOCATOR_MODELS_DIR": str(models_dir), "PYTHONPATH": str(code)}
    env.pop("ALLOCATOR_API_KEY", None)  # measured without the key check
    proc = subprocess.Popen([sys.executable, "-m", "service", "--port", str(port),
                             "--log-level", "warning"], cwd=code, env=env)
    proc.port = port
    deadline = time.monotonic() + 120
    while time.monotonic() < deadline:
        if proc.poll() is not None:
            raise SystemExit("the server exited during start-up")
        try:
            client = LeanClient(port)
            status, _ = client.request(b"GET", "/healthz")
            client.sock.close()
            if status == 200:
                return proc
        except OSError:
            time.sleep(0.2)
    proc.terminate()
    raise SystemExit("the server did not start within 120 s")


# -- HTTP load: wrk, or a lean keep-alive client ---------------------------------------------
class LeanClient:
    """HTTP/1.1 keep-alive over one socket; requests prebuilt as bytes; minimal parsing."""

    def __init__(self, port: int):
        self.sock = socket.create_connection(("127.0.0.1", port), timeout=60)
        self.sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        self.buf = b""

    @staticmethod
    def build(method: bytes, path: str, body: bytes = b"") -> bytes:
        head = (method + b" " + path.encode() + b" HTTP/1.1\r\nHost: 127.0.0.1\r\n")
        if body:
            head += b"Content-Type: application/json\r\nContent-Length: %d\r\n" % len(body)
        return head + b"\r\n" + body

    def send(self, raw: bytes) -> int:
        self.sock.sendall(raw)
        while b"\r\n\r\n" not in self.buf:
            self._read()
        head, self.buf = self.buf.split(b"\r\n\r\n", 1)
        status = int(head[9:12])
        length = int(re.search(rb"(?i)content-length: *(\d+)", head).group(1))
        while len(self.buf) < length:
            self._read()
        self.buf = self.buf[length:]
        return status

    def request(self, method: bytes, path: str, body: bytes = b""):
        return self.send(self.build(method, path, body)), None

    def _read(self):
        chunk = self.sock.recv(1 << 20)
        if not chunk:
            raise OSError("connection closed")
        self.buf += chunk


def lean_load(port, requests: list[bytes], conns: int, seconds: float) -> dict:
    lat, bad, done = [], [0], []
    end = time.perf_counter() + seconds

    def run(k):
        c, i, mine = LeanClient(port), k, []
        while time.perf_counter() < end:
            t = time.perf_counter()
            if c.send(requests[i % len(requests)]) != 200:
                bad[0] += 1
            mine.append(time.perf_counter() - t)
            i += 1
        lat.extend(mine)
        done.append(len(mine))

    start = time.perf_counter()
    threads = [threading.Thread(target=run, args=(k,)) for k in range(conns)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    p50, p99 = percentiles_us(lat)
    return {"p50": p50, "p99": p99, "rps": sum(done) / (time.perf_counter() - start),
            "count": sum(done), "non2xx": bad[0]}


_UNIT = {"us": 1.0, "ms": 1e3, "s": 1e6}


def wrk_load(port, path: str, bodies: list[bytes] | None, conns: int, seconds: float) -> dict:
    script = ["local i = 0"]
    if bodies:
        items = ",\n".join("[==[" + b.decode() + "]==]" for b in bodies)
        script += [f"local bodies = {{{items}}}",
                   'local headers = {["Content-Type"] = "application/json"}',
                   "request = function()", "  i = i % #bodies + 1",
                   f'  return wrk.format("POST", "{path}", headers, bodies[i])', "end"]
    with tempfile.NamedTemporaryFile("w", suffix=".lua", delete=False) as f:
        f.write("\n".join(script) + "\n")
    try:
        out = subprocess.run(
            ["wrk", "-t1", f"-c{conns}", f"-d{max(1, round(seconds))}s", "--timeout", "30s",
             "--latency",
             "-s", f.name, f"http://127.0.0.1:{port}{path}"],
            capture_output=True, text=True, timeout=seconds + 60, check=True).stdout
    finally:
        os.unlink(f.name)
    pct = dict(re.findall(r"^\s+(\d+)%\s+([\d.]+\w+)", out, re.M))

    def us(text):
        value, unit = re.match(r"([\d.]+)(\w+)", text).groups()
        return float(value) * _UNIT[unit]

    non2xx = re.search(r"Non-2xx or 3xx responses: (\d+)", out)
    errors = re.search(r"Socket errors: (.*)", out)
    return {"p50": us(pct["50"]), "p99": us(pct["99"]),
            "rps": float(re.search(r"Requests/sec:\s+([\d.]+)", out).group(1)),
            "count": int(re.search(r"(\d+) requests in", out).group(1)),
            "non2xx": int(non2xx.group(1)) if non2xx else 0,
            "errors": errors.group(1) if errors else ""}


def cpu_seconds(pid: int) -> float:
    """User + system CPU time of process ``pid`` so far (Linux /proc)."""
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def load(server, path, bodies, conns, seconds, use_wrk) -> dict:
    """One load run against ``server`` (its Popen); adds the server's CPU us per request."""
    port = server.port
    before = cpu_seconds(server.pid)
    if use_wrk:
        out = wrk_load(port, path, bodies, conns, seconds)
    else:
        method = b"POST" if bodies else b"GET"
        reqs = [LeanClient.build(method, path, b) for b in (bodies or [b""])]
        out = lean_load(port, reqs, conns, seconds)
    out["cpu_us"] = 1e6 * (cpu_seconds(server.pid) - before) / max(out["count"], 1)
    return out


# -- main ------------------------------------------------------------------------------------
def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--models", type=Path, default=None,
                    help="folder of shipped models (default: the repository's models/)")
    ap.add_argument("--sizes", default="10x5,50x25",
                    help="sizes NxM,... to time; stand-ins for those no shipped model has")
    ap.add_argument("--standins", default=None,
                    help="sizes NxM,... of stand-ins (default: the --sizes no shipped model has)")
    ap.add_argument("--scenarios", default="1,2,3", help="stand-in scenarios")
    ap.add_argument("--only", default=None, help="regex: time only the models whose id matches")
    ap.add_argument("--baseline", type=Path, default=None,
                    help="another checkout to serve beside this one (before/after ratios)")
    ap.add_argument("--baseline-models", type=Path, default=None,
                    help="the baseline server's models folder, under the same ids (default: "
                         "the same models; alone: this checkout serves both)")
    ap.add_argument("--seconds", type=float, default=3.0, help="length of each HTTP run")
    ap.add_argument("--client", choices=("auto", "wrk", "lean"), default="auto")
    args = ap.parse_args(argv)
    use_wrk = args.client == "wrk" or (args.client == "auto" and shutil.which("wrk") is not None)

    # One folder to serve: the shipped models (linked) plus stand-ins for the sizes they miss;
    # with --baseline-models, a second one for the baseline server, the same stand-ins in it.
    tmp = Path(tempfile.mkdtemp(prefix="service-bench-"))
    shipped_dir = args.models or DEFAULT_MODELS_DIR
    have = link_models(shipped_dir, tmp / "new")
    sizes = [tuple(int(x) for x in s.split("x")) for s in args.sizes.split(",")]
    missing = [nm for nm in sizes if nm not in have] if args.standins is None else \
        [tuple(int(x) for x in s.split("x")) for s in args.standins.split(",")]
    build_standins(tmp / "standins", missing, [int(s) for s in args.scenarios.split(",")])
    link_models(tmp / "standins", tmp / "new")
    base_dir = tmp / "new"
    if args.baseline_models is not None:
        base_dir = tmp / "base"
        link_models(args.baseline_models, base_dir)
        link_models(tmp / "standins", base_dir)
    source = (f"shipped models of {shipped_dir} at {sorted(have) or 'no size'}; untrained "
              f"stand-ins (paper actor sizes, onnx.helper) at {missing or 'no size'}")
    models_dir = tmp / "new"
    try:
        registry = load_registry(Settings(models_dir=models_dir))
        in_process = InProcessApp(models_dir)
        if registry.unavailable:
            print("unavailable:", registry.unavailable)
        rng = np.random.default_rng(0)
        rows = []
        proc = start_server(models_dir, free_port())
        compare = args.baseline is not None or args.baseline_models is not None
        base = None if not compare else start_server(base_dir, free_port(),
                                                     (args.baseline or REPO).resolve())
        servers = [proc] if base is None else [proc, base]

        def runs(path, bodies, conns):
            """One load run per server, this one first: [new] or [new, baseline]."""
            return [load(srv, path, bodies, conns, args.seconds, use_wrk) for srv in servers]

        try:
            noop_1, noop_8 = runs("/healthz", None, 1), runs("/healthz", None, 8)
            chosen = [(mid, model) for mid, model in registry.models.items()
                      if args.only is None or re.search(args.only, mid)]
            for mid, model in sorted(chosen, key=lambda kv: (kv[1].n_sensors, kv[1].scenario,
                                                             kv[0])):
                aoi, csi = random_states(model, rng, STATES)
                one = [(aoi[i:i + 1], csi[i:i + 1]) for i in range(STATES)]
                ort_p50, _ = percentiles_us(time_calls(model.actor_action, one, 1.0))
                dec_p50, _ = percentiles_us(time_calls(
                    lambda a, c: model.decide(a, c, 0, "actor"), one, 1.0, 2000))
                bodies = [orjson.dumps({"aoi": aoi[i], "csi": csi[i]},
                                       option=orjson.OPT_SERIALIZE_NUMPY) for i in range(STATES)]
                path = f"/v1/models/{mid}/allocate"
                app_p50 = in_process.time(path, bodies, 1.0)
                lat, thr = runs(path, bodies, 1), runs(path, bodies, 8)
                b = 256 if model.n_sensors <= 20 else 64
                batch_bodies = []
                for k in range(4):
                    ab, cb = random_states(model, rng, b)
                    batch_bodies.append(orjson.dumps({"aoi": ab, "csi": cb},
                                                     option=orjson.OPT_SERIALIZE_NUMPY))
                bat = runs(path + "/batch", batch_bodies, 1)
                bad = sum(r["non2xx"] for r in lat + thr + bat)
                rows.append((mid, f"({model.n_sensors},{model.n_channels})", model.scenario,
                             model.mapping, ort_p50, dec_p50, app_p50, lat, thr, b, bat, bad))
        finally:
            for srv in servers:
                srv.terminate()
                srv.wait(15)
            in_process.close()
    finally:
        shutil.rmtree(tmp, ignore_errors=True)

    load_avg = os.getloadavg()
    print(f"\nservice_latency: {source}; client {'wrk' if use_wrk else 'lean socket client'}; "
          f"one uvicorn worker; {os.cpu_count()} cores; load average "
          f"{load_avg[0]:.1f} {load_avg[1]:.1f} {load_avg[2]:.1f}\n")
    head = ["model", "(N,M)", "sc", "mapping", "ort p50", "decide p50", "app p50", "HTTP p50",
            "HTTP p99", "server CPU/req", "req/s 8c", "B", "batch dec/s", "batch CPU/dec",
            "non-2xx"]
    if compare:
        head += ["base HTTP p50", "p50 new/base", "base CPU/req", "CPU new/base",
                 "base batch dec/s", "batch dec/s new/base"]
    print("| " + " | ".join(head) + " |")
    print("|" + "|".join("---" for _ in head) + "|")

    def ratio_cells(lat, bat, b):
        if not compare:
            return ""
        new, old = lat
        return (f" {old['p50'] / 1e3:.3f} ms | {new['p50'] / old['p50']:.2f} | "
                f"{old['cpu_us']:.0f} us | {new['cpu_us'] / old['cpu_us']:.2f} |"
                + ("" if bat is None else f" {bat[1]['rps'] * b:.0f} | "
                   f"{bat[0]['rps'] / bat[1]['rps']:.2f} |"))

    bad = sum(r["non2xx"] for r in noop_1 + noop_8)
    print(f"| no-op GET /healthz | - | - | - | - | - | - | {noop_1[0]['p50'] / 1e3:.3f} ms | "
          f"{noop_1[0]['p99'] / 1e3:.3f} ms | {noop_1[0]['cpu_us']:.0f} us | "
          f"{noop_8[0]['rps']:.0f} | - | - | - | {bad} |"
          + ratio_cells(noop_1, None, 0) + (" - | - |" if compare else ""))
    for mid, nm, sc, mapping, o, d, a, lat, thr, b, bat, bad in rows:
        print(f"| {mid} | {nm} | {sc} | {mapping} | {o:.0f} us | {d:.0f} us | {a:.0f} us | "
              f"{lat[0]['p50'] / 1e3:.3f} ms | {lat[0]['p99'] / 1e3:.3f} ms | "
              f"{lat[0]['cpu_us']:.0f} us | {thr[0]['rps']:.0f} | {b} | "
              f"{bat[0]['rps'] * b:.0f} | {bat[0]['cpu_us'] / b:.1f} us | {bad} |"
              + ratio_cells(lat, bat, b))
    print("\nort, decide: in this process, batch 1; app: the whole ASGI app called in this "
          "process (FastAPI, middleware, parsing, decide, JSON; no socket). "
          "HTTP p50/p99: one keep-alive connection. "
          "server CPU/req: the server process's CPU time per request over that run (robust to "
          "a loaded machine, unlike wall-clock figures). req/s 8c: 8 connections. batch dec/s: "
          "B states per request, one connection; batch CPU/dec: server CPU per decision there."
          + ("" if not compare else
             f" base: the same runs against the checkout {args.baseline or REPO} serving "
             f"{args.baseline_models or shipped_dir}, beside this one, each right after this "
             "one's; new/base: this one's figure over the baseline's (below 1: faster, for p50 "
             "and CPU; above 1 for dec/s)."))
    return 0


if __name__ == "__main__":
    sys.exit(main())
