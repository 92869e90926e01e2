"""Every command line ends a user's mistake with one ``error: ...`` line, never a traceback."""

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

pytestmark = pytest.mark.slow  # trains, runs Ray or starts servers

REPO = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def bad_spec(tmp_path_factory) -> Path:
    from core.spec import generate

    raw = json.loads(generate(3, 2, seed=0).to_json())
    raw["plants"][1]["A"] = [[1.1, 0.2, 0.0], [0.0, 0.9, 0.0]]
    path = tmp_path_factory.mktemp("cli") / "bad.json"
    path.write_text(json.dumps(raw))
    return path


def _cases(bad: Path, missing: Path):
    field = f"error: {bad}: plants.1.A: must be square, got 2x3"
    gone = f"error: {missing}: No such file or directory"
    return [
        (["-m", "core.generate", "--check", bad], field),
        (["-m", "core.generate", "--check", missing], gone),
        (["-m", "training.train", "--scenario", "1", "--system", bad], field),
        (["-m", "training.evaluate", "--system", bad, "--scenario", "1"], field),
        (["-m", "training.evaluate", "--system", missing, "--scenario", "1"], gone),
        (["-m", "training.export", "--checkpoint", missing], gone),
        (["-m", "training.export", "--generalist", missing, "--system", bad], gone),
        (["-m", "training.plot", missing.parent], f"error: {missing.parent / 'metrics.jsonl'}: "
                                                 "No such file or directory"),
        (["-m", "training.report", "--models", missing], f"error: --models: {missing} is not "
                                                         "a folder"),
        (["-m", "clients.demo", "--models", missing], f"error: --models: no model folders "
                                                      f"(with a card.json) in {missing}"),
    ]


@pytest.mark.parametrize("case", range(10))
def test_each_cli_names_the_bad_field_or_file_in_one_line(case, bad_spec, tmp_path):
    argv, want = _cases(bad_spec, tmp_path / "missing.json")[case]
    proc = subprocess.run([sys.executable, *map(str, argv)], cwd=REPO, capture_output=True,
                          text=True, timeout=300)
    assert proc.returncode == 1, proc.stderr
    assert proc.stderr.strip() == want
    assert proc.stdout == ""


def test_the_service_names_a_bad_setting(tmp_path):
    env = {**os.environ, "ALLOCATOR_INTRA_OP_THREADS": "many"}
    proc = subprocess.run([sys.executable, "-m", "service", "--port", "1"], cwd=REPO, env=env,
                          capture_output=True, text=True, timeout=120)
    assert proc.returncode == 1
    assert proc.stderr.startswith("error: settings (ALLOCATOR_* variables): intra_op_threads: ")
    assert len(proc.stderr.strip().splitlines()) == 1
