"""Decision compute: the service's whole decision for a shipped actor against its greedy.

For each model, batch 1, the same random states for all: ``Decider.decide`` with the actor
(onnxruntime, the mapping, exact failure probabilities, expected cost), the actor's
onnxruntime call alone, the decision without onnxruntime (``non-ORT``: the same actions
replayed by a stand-in session, so the mapping, decoding and cost alone) and ``policy=greedy``
(the model-based plan, then the same failure probabilities and cost). Interleaved, medians,
one thread.

    python benchmarks/decision_compute.py                          # the (50,25) models
    python benchmarks/decision_compute.py --models s2-n20-m10 --states 100
    python benchmarks/decision_compute.py --baseline /tmp/before   # before/after, one table

``--baseline DIR`` measures the same states with the checkout in DIR (its ``core``, in a
second process), repeat by repeat right after this one, and adds its figures and the ratios;
``--baseline-models DIR2`` gives it those actors instead (e.g. ``DIR/models``: the code and the
actors of that checkout, against this one's).
Bounded: ``--states`` decisions per policy, model and repeat (default 60).
"""

from __future__ import annotations

import argparse
import functools
import importlib.util
import json
import subprocess
import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
DEFAULT_MODELS = ("s1-n50-m25", "s2-n50-m25", "s3-n50-m25")
KINDS = ("actor", "onnx", "non_ort", "greedy")


@functools.cache
def _timing():
    """This checkout's ``core/timing.py``, loaded from its file once, its imports resolved
    against whatever checkout ``core`` comes from (so a baseline without it works)."""
    loader = importlib.util.spec_from_file_location("_timing", ROOT / "core" / "timing.py")
    timing = importlib.util.module_from_spec(loader)
    loader.loader.exec_module(timing)
    return timing


def measure(folder: Path, states: int, seed: int = 0) -> dict:
    """Median us per decision (batch 1) of each of :data:`KINDS` for the model in ``folder``:
    this checkout's ``core.timing.decision_times``, run on the checkout ``core`` is from."""
    return {k: 1e3 * v for k, v in _timing().decision_times(folder, states, seed).items()}


def worker(root: str) -> None:
    """Answer ``folder states`` lines on stdin with :func:`measure`'s JSON, importing core
    from ``root``."""
    sys.path.insert(0, str(Path(root).resolve()))
    for line in sys.stdin:
        folder, states = line.split()
        print(json.dumps(measure(Path(folder), int(states))), flush=True)


def main(argv=None) -> list[dict]:
    p = argparse.ArgumentParser(description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--models", nargs="+", default=list(DEFAULT_MODELS))
    p.add_argument("--models-dir", default=str(ROOT / "models"))
    p.add_argument("--states", type=int, default=60)
    p.add_argument("--repeats", type=int, default=1, help="interleaved repeats (medians)")
    p.add_argument("--baseline", metavar="DIR", help="a second checkout to compare with")
    p.add_argument("--baseline-models", metavar="DIR",
                   help="the baseline's models folder (default: --models-dir, the same actors)")
    p.add_argument("--worker", metavar="ROOT", help=argparse.SUPPRESS)
    args = p.parse_args(argv)
    if args.worker:
        return worker(args.worker)
    sys.path.insert(0, str(ROOT))
    base = None
    if args.baseline:
        base = subprocess.Popen([sys.executable, __file__, "--worker", args.baseline],
                                stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True,
                                cwd=args.baseline)
    rows = []
    for mid in args.models:
        folder = (Path(args.models_dir) / mid).resolve()
        if not folder.is_dir():
            print(f"{mid}: not in {args.models_dir}, skipped")
            continue
        new, old = [], []
        for _ in range(args.repeats):
            new.append(measure(folder, args.states))
            if base is not None:
                base_folder = (Path(args.baseline_models or args.models_dir) / mid).resolve()
                base.stdin.write(f"{base_folder} {args.states}\n")
                base.stdin.flush()
                old.append(json.loads(base.stdout.readline()))
        mapping = json.loads((folder / "card.json").read_text())["mapping"]
        row = {"model": mid, "mapping": mapping,
               **{k: float(np.median([r[k] for r in new])) for k in KINDS}}
        if old:
            row["base"] = {k: float(np.median([r[k] for r in old])) for k in KINDS}
        rows.append(row)
    if base is not None:
        base.stdin.close()
        base.wait()
    head = f"{'model':<12} {'mapping':<7} " + " ".join(f"{k + ' us':>11}" for k in KINDS)
    if base is not None:
        head += " " + " ".join(f"{'base ' + k:>12} {'x':>6}" for k in KINDS)
    print(head)
    for r in rows:
        line = f"{r['model']:<12} {r['mapping']:<7} " + " ".join(f"{r[k]:>11.1f}" for k in KINDS)
        if "base" in r:
            line += " " + " ".join(f"{r['base'][k]:>12.1f} {r['base'][k] / r[k]:>5.1f}x"
                                   for k in KINDS)
        print(line)
    return rows


if __name__ == "__main__":
    main()
