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
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from service.registry import LoadedModel  # noqa: E402
from service.settings import Settings  # noqa: E402

DEFAULT_MODELS = ("s1-n50-m25", "s2-n50-m25", "s3-n50-m25")


def states(spec, count: int, rng):
    """(count) random states: AoI 1..4, gains drawn from the spec's levels."""
    n, m = spec.n_sensors, spec.n_channels
    aoi = rng.integers(1, 5, (count, 1, n))
    csi = spec.gain_levels_array[rng.integers(0, spec.gain_levels_array.size, (count, 1, n, m))]
    return aoi, csi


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
        model = LoadedModel(folder, Settings(models_dir=args.models_dir))
        aoi, csi = states(model.spec, args.states, np.random.default_rng(0))
        model.decide(aoi[0], csi[0], 0, "actor")  # warm the session and the cost table
        times = {"actor": [], "greedy": [], "onnx": []}
        for a, c in zip(aoi, csi):  # interleaved, so load drifts hit both alike
            for name in ("actor", "greedy"):
                t0 = time.perf_counter()
                model.decide(a, c, 0, name)
                times[name].append(time.perf_counter() - t0)
            t0 = time.perf_counter()
            model.actor_action(a, c)
            times["onnx"].append(time.perf_counter() - t0)
        med = {k: 1e3 * float(np.median(v)) for k, v in times.items()}
        rows.append({"model": mid, "mapping": model.mapping, **med,
                     "greedy_over_actor": med["greedy"] / med["actor"]})
    print(f"{'model':<14} {'mapping':<8} {'actor ms':>9} {'(onnx ms)':>10} {'greedy ms':>10} "
          f"{'greedy/actor':>13}")
    for r in rows:
        print(f"{r['model']:<14} {r['mapping']:<8} {r['actor']:>9.3f} {r['onnx']:>10.3f} "
              f"{r['greedy']:>10.3f} {r['greedy_over_actor']:>12.2f}x")
    return rows


if __name__ == "__main__":
    main()
