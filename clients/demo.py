"""``make demo``: the whole system end to end on this machine.

Starts the allocation service (``uvicorn service.app:app``) on the shipped models in the
background on a free loopback port, waits for ``/healthz``, runs the simulation client for a few
thousand slots comparing the model's trained actor with the baselines on the same randomness,
saves ``demo.rrd``, prints the summary and how to open the recording, and stops the service
(also on Ctrl-C and on errors).

    python -m clients.demo [--models DIR] [--model ID] [--slots 2000] [--seed 0] [--out demo.rrd]

It serves the shipped models in ``models/``; pass ``--models DIR`` to serve another folder.
Exit statuses are those of ``clients/simulate.py`` (:mod:`clients.api`).
"""

from __future__ import annotations

import argparse
import os
import signal
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from clients.api import (DEFAULT_MODEL, EXIT_ERROR, EXIT_INTERRUPTED, EXIT_UNREACHABLE,
                         ClientError)
from core.policies import BASELINES

REPO = Path(__file__).resolve().parents[1]
DEFAULT_MODELS = REPO / "models"
HEALTH_TIMEOUT_S = 60.0
#: The baselines the actor is compared with, the model-based reference (greedy) first.
COMPARE = ",".join(sorted(BASELINES, key=lambda name: name != "greedy"))


def free_port() -> int:
    """A TCP port free on 127.0.0.1 right now."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def model_folders(root: Path) -> list[Path]:
    """Sub-folders of ``root`` that look like model folders (hold a card.json)."""
    if not root.is_dir():
        return []
    return sorted(p for p in root.iterdir() if p.is_dir() and (p / "card.json").is_file())


class Service:
    """``uvicorn service.app:app`` in a child process on 127.0.0.1; a context manager that always
    stops it (SIGTERM, then SIGKILL after ``grace`` seconds)."""

    def __init__(self, models_dir: Path, port: int | None = None, log_path: Path | None = None,
                 extra_env: dict | None = None, grace: float = 5.0):
        self.models_dir, self.port = Path(models_dir), port or free_port()
        self.url = f"http://127.0.0.1:{self.port}"
        self.grace = grace
        self._log_path = log_path
        self._own_log = log_path is None  # a temporary file, removed if it ran until stopped
        self._env = {**os.environ, "ALLOCATOR_MODELS_DIR": str(self.models_dir),
                     **(extra_env or {})}
        self.process: subprocess.Popen | None = None

    def __enter__(self) -> Service:
        if self._log_path is None:
            fd, name = tempfile.mkstemp(prefix="allocator-service-", suffix=".log")
            os.close(fd)
            self._log_path = Path(name)
        self._log = open(self._log_path, "wb")
        cmd = [sys.executable, "-m", "uvicorn", "service.app:app", "--host", "127.0.0.1",
               "--port", str(self.port), "--log-level", "warning", "--no-access-log"]
        self.process = subprocess.Popen(cmd, cwd=REPO, env=self._env, stdout=self._log,
                                        stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL)
        return self

    def wait_healthy(self, timeout: float = HEALTH_TIMEOUT_S) -> None:
        """Poll ``/healthz`` until it answers; RuntimeError with the log tail otherwise."""
        from clients.api import ClientError, ServiceClient

        deadline = time.monotonic() + timeout
        with ServiceClient(self.url, retries=0, timeout=1.0) as client:
            while time.monotonic() < deadline:
                if self.process.poll() is not None:
                    raise RuntimeError(f"the service exited with status "
                                       f"{self.process.returncode}: {self.log_tail()}")
                try:
                    client.health()
                    return
                except ClientError:
                    time.sleep(0.1)
        raise RuntimeError(f"the service did not answer {self.url}/healthz within "
                           f"{timeout:.0f} s: {self.log_tail()}")

    def log_tail(self, lines: int = 5) -> str:
        try:
            text = Path(self._log_path).read_text(errors="replace").strip().splitlines()
        except OSError:
            return "(no log)"
        return " | ".join(text[-lines:]) or "(empty log)"

    def stop(self) -> None:
        p = self.process
        ran = p is not None and p.poll() is None  # still up: nothing in its log to keep
        if ran:
            p.send_signal(signal.SIGTERM)
            try:
                p.wait(self.grace)
            except subprocess.TimeoutExpired:
                p.kill()
                p.wait()
        if getattr(self, "_log", None) is not None:
            self._log.close()
            self._log = None
            if self._own_log and ran:
                self._log_path.unlink(missing_ok=True)
                self._log_path = None

    def __exit__(self, *exc) -> None:
        self.stop()


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m clients.demo", description=__doc__.split("\n")[0])
    p.add_argument("--models", type=Path, default=DEFAULT_MODELS,
                   help="models folder to serve (default: the repo's models/)")
    p.add_argument("--model", help=f"model id to run (default: {DEFAULT_MODEL} where served, "
                   "else the only model served)")
    p.add_argument("--slots", type=int, default=2000, help="slots to simulate (default 2000)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--compare", default=COMPARE, help=f"baselines (default {COMPARE})")
    p.add_argument("--out", default="demo.rrd", help="rerun recording (default demo.rrd)")
    p.add_argument("--json", action="store_true", help="summary as JSON")
    return p


def _pick_model(url: str, wanted: str | None) -> str:
    """:func:`clients.api.choose_model` among the served models (the unavailable ones noted)."""
    from clients.api import ServiceClient, choose_model

    with ServiceClient(url, retries=2) as client:
        models = client.models()
    for m in models:
        if not m.get("available"):
            print(f"note: model {m.get('id')} is unavailable: {m.get('reason')}", file=sys.stderr)
    return choose_model(models, wanted)


def _sigterm(signum, frame):  # make `kill` behave like Ctrl-C: finally blocks run
    raise KeyboardInterrupt


def main(argv=None) -> int:
    args = _parser().parse_args(argv)
    from clients import simulate

    previous = signal.signal(signal.SIGTERM, _sigterm)
    try:
        models = args.models
        if not model_folders(models):
            print(f"error: --models: no model folders (with a card.json) in {models}",
                  file=sys.stderr)
            return EXIT_ERROR
        print(f"starting the allocation service on {models} ...", file=sys.stderr)
        with Service(models) as service:
            service.wait_healthy()
            try:
                model = _pick_model(service.url, args.model)
            except ClientError as exc:
                print(f"error: {exc} (models folder {models})", file=sys.stderr)
                return exc.code
            print(f"service up at {service.url}; simulating model {model} for {args.slots} "
                  f"slots against {args.compare} ...", file=sys.stderr)
            argv = ["--url", service.url, "--model", model, "--slots", str(args.slots),
                    "--seed", str(args.seed), "--compare", args.compare, "--save", args.out]
            if args.json:
                argv.append("--json")
            code = simulate.run(argv)
        print("service stopped.", file=sys.stderr)
        return code
    except KeyboardInterrupt:
        print("interrupted; service stopped.", file=sys.stderr)
        return EXIT_INTERRUPTED
    except RuntimeError as exc:  # the service did not start or answer
        print(f"error: {exc}", file=sys.stderr)
        return EXIT_UNREACHABLE
    finally:
        signal.signal(signal.SIGTERM, previous)


if __name__ == "__main__":
    sys.exit(main())
