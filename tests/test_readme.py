"""The README's quickstart runs as typed: its serve-and-ask block, against a real server."""

import json
import os
import re
import shlex
import subprocess
import sys
from pathlib import Path

import pytest
from test_service_uvicorn import _free_port, _serve

REPO = Path(__file__).resolve().parents[1]

pytestmark = pytest.mark.slow  # starts a server


def _quickstart() -> list[str]:
    text = (REPO / "README.md").read_text()
    section = text.split("## Quickstart: serve and ask", 1)[1]
    block = re.search(r"```bash\n(.*?)```", section, re.S).group(1)
    joined = block.replace("\\\n", " ")
    return [line.split("#", 1)[0].strip() for line in joined.splitlines() if line.strip()]


def test_the_quickstart_block_is_what_this_test_runs():
    lines = _quickstart()
    assert lines[0].startswith(".venv/bin/python -m service --port 8000")
    assert sum(line.startswith("curl ") for line in lines) == 4
    assert any("@examples/request.json" in line for line in lines)
    assert any("@examples/batch_request.json" in line for line in lines)


@pytest.mark.skipif(not Path("/usr/bin/curl").exists(), reason="the quickstart uses curl")
def test_the_quickstart_runs_as_typed():
    lines = _quickstart()
    port = _free_port()
    serve = shlex.split(lines[0].rstrip("&").strip())
    serve[0] = sys.executable  # the venv's python, wherever the checkout's venv lives
    serve[serve.index("8000")] = str(port)
    gen = _serve(serve, {**os.environ}, port)
    next(gen)
    try:
        outputs = []
        for line in lines[1:]:
            command = line.replace("localhost:8000", f"127.0.0.1:{port}")
            done = subprocess.run(command, shell=True, cwd=REPO, capture_output=True, text=True,
                                  timeout=60)
            assert done.returncode == 0, (line, done.stderr)
            outputs.append(done.stdout)
        assert json.loads(outputs[0])["status"] == "ok"
        one, batch = json.loads(outputs[2]), json.loads(outputs[3])
        assert one["model"] == "s3-n10-m5" and len(one["failure_probability"]) == 10
        assert batch["policy"] == "greedy" and len(batch["failure_probability"]) == 3
    finally:
        next(gen, None)
