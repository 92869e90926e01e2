"""Decision compute: the service's whole decision for a shipped actor against its greedy.

For each model, batch 1, the same random states for both: ``LoadedModel.decide`` with the
actor (onnxruntime, the mapping, exact failure probabilities, expected cost) and with
``policy=greedy`` (the model-based plan, then the same failure probabilities and cost); the
actor's onnxruntime call alone is reported too. Interleaved repeats, medians, one thread.

    python benchmarks/decision_compute.py                          # the (50,25) models
    python benchmarks/decision_compute.py --models s2-n20-m10 --states 100

Bounded: ``--states`` decisions per policy and model (default 60).
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from core.timing import decision_times  # noqa: E402

DEFAULT_MODELS = ("s1-n50-m25", "s2-n50-m25", "s3-n50-m25")


def main(argv=None) -> list[dict]:
    p = argparse.ArgumentParser(description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--models", nargs="+", default=list(DEFAULT_MODELS))
    p.add_argument("--models-dir", default=str(ROOT / "models"))
    p.add_argument("--states", type=int, default=60)
    args = p.parse_args(argv)
    rows = []
    for mid in args.models:
        folder = Path(args.models_dir) / mid
        if not folder.is_dir():
            print(f"{mid}: not in {args.models_dir}, skipped")
            continue
        med = decision_times(folder, args.states)
        mapping = json.loads((folder / "card.json").read_text())["mapping"]
        rows.append({"model": mid, "mapping": mapping, **med,
                     "greedy_over_actor": med["greedy"] / med["actor"]})
    print(f"{'model':<14} {'mapping':<8} {'actor ms':>9} {'(onnx ms)':>10} {'greedy ms':>10} "
          f"{'greedy/actor':>13}")
    for r in rows:
        print(f"{r['model']:<14} {r['mapping']:<8} {r['actor']:>9.3f} {r['onnx']:>10.3f} "
              f"{r['greedy']:>10.3f} {r['greedy_over_actor']:>12.2f}x")
    return rows


if __name__ == "__main__":
    main()
