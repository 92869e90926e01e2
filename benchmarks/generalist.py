"""The shipped generalists baked for systems they never saw, against the baselines and the bound.

For each scenario, ``models/generalist-sS`` is baked (``core.bake``, no training) for
``generate(N, M, seed)`` with seeds 1000.. (never drawn in training: the generalist's systems
come from ``SeedSequence([run seed, draw index, attempt])``), at each ``--scales`` on paper
channels and at ``--hard-scales`` on ``transition`` channels, and evaluated with every baseline
on the same random numbers (``training.evaluate.evaluate_all``). Rows for the seed-0 systems of
the shipped per-system actors (``s{S}-n10-m5``, ...) put the two side by side. Then the time to
bake a (50,25) system is measured (evaluation excluded). Prints markdown tables.

    python benchmarks/generalist.py                            # the README's table
    python benchmarks/generalist.py --scenarios 1 --systems 2 --slots 500   # a quick look

Bounded: ``--systems`` per scale (default 5), ``--slots`` x 4 runs per evaluation.
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from core.bake import bake  # noqa: E402
from core.policies import virtual_action_policy  # noqa: E402
from core.spec import SystemSpec, generate  # noqa: E402
from training.common import model_id  # noqa: E402
from training.evaluate import evaluate_all, onnx_mean_fn  # noqa: E402

SEED = 4343  # evaluation streams (distinct from training, the cards and the ablation)


def _scale(text: str) -> tuple[int, int]:
    n, m = text.lower().split("x")
    return int(n), int(m)


def _policies(graph: bytes, card: dict, spec: SystemSpec, models: Path, hard: bool, tmp: Path):
    """{name: policy}: the baked generalist, and the shipped per-system actor of ``spec``."""
    scenario, mapping = card["scenario"], card["mapping"]
    path = tmp / f"{spec.n_sensors}-{spec.n_channels}-{len(list(tmp.iterdir()))}.onnx"
    path.write_bytes(bake(graph, spec, scenario, mapping))
    out = {"generalist": virtual_action_policy(onnx_mean_fn(path), spec, scenario, mapping)}
    shipped = models / model_id(scenario, spec.n_sensors, spec.n_channels, mapping, hard=hard)
    if (shipped / "card.json").exists():
        own = json.loads((shipped / "card.json").read_text())
        if SystemSpec.model_validate(own["system"]).to_json() == spec.to_json():
            out["per-system"] = virtual_action_policy(onnx_mean_fn(shipped / "actor.onnx"),
                                                      spec, scenario, own["mapping"])
    return out


def _row(label: str, report: dict) -> tuple[str, float]:
    res, best = report["results"], report["best_baseline"]
    b = float(res[best]["mean"])
    g = float(res["generalist"]["mean"])
    own = res.get("per-system")
    own_text = f"{float(own['mean']):.2f} ({float(own['mean']) / b:.4f}x)" if own else "-"
    bound = max(report["lower_bounds"].values())
    return (f"| {label} | {g:.2f} | **{g / b:.4f}x** | {own_text} | {best} {b:.2f} | "
            f"{float(res['round_robin']['mean']):.4g} | {bound:.2f} |"), g / b


def main(argv=None) -> None:
    p = argparse.ArgumentParser(description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--models", default=str(ROOT / "models"))
    p.add_argument("--scenarios", default="1,2,3")
    p.add_argument("--scales", default="10x5,20x10,30x10", help="paper-channel sizes")
    p.add_argument("--hard-scales", default="10x5", help="transition-channel sizes")
    p.add_argument("--systems", type=int, default=5, help="unseen systems per scale")
    p.add_argument("--slots", type=int, default=2000)
    p.add_argument("--bake-scale", default="50x25")
    args = p.parse_args(argv)
    models = Path(args.models)
    worst = {}
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        for scenario in (int(s) for s in args.scenarios.split(",")):
            folder = models / f"generalist-s{scenario}"
            card = json.loads((folder / "card.json").read_text())
            graph = (folder / "actor.onnx").read_bytes()
            print(f"\n### Scenario {scenario}: {folder.name} (trained on "
                  f"{json.dumps(card['training']['systems'])})\n")
            print("| system | generalist | vs best baseline | per-system actor | best baseline "
                  "| round robin | bound |")
            print("|---|---|---|---|---|---|---|")
            cases = [(f"{family} ({n},{m}) seed {seed}", n, m, seed, family)
                     for family, scales in (("paper", args.scales), ("transition", args.hard_scales))
                     for n, m in (_scale(s) for s in scales.split(",") if s)
                     for seed in [0, *range(1000, 1000 + args.systems)]]
            for label, n, m, seed, family in cases:
                spec = generate(n, m, seed, gain_levels=family)
                t0 = time.perf_counter()
                report = evaluate_all(spec, scenario, _policies(graph, card, spec, models,
                                                                family == "transition", tmp),
                                      slots=args.slots, seed=SEED)
                line, ratio = _row(label, report)
                print(line + f" <!-- {time.perf_counter() - t0:.0f} s -->", flush=True)
                if seed >= 1000:
                    worst[(scenario, family)] = max(worst.get((scenario, family), 0.0), ratio)
            big = generate(*_scale(args.bake_scale), 1000)
            t0 = time.perf_counter()
            bake(graph, big, scenario, card["mapping"])
            print(f"\nbake ({args.bake_scale}) in {time.perf_counter() - t0:.3f} s "
                  "(spec generated beforehand, evaluation excluded)")
    print("\n| scenario | channels | worst unseen system vs best baseline |\n|---|---|---|")
    for (scenario, family), ratio in sorted(worst.items()):
        print(f"| {scenario} | {family} | {ratio:.4f}x |")


if __name__ == "__main__":
    main()
