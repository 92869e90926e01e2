"""Ablation of the learner, one change per row, on generate(N, M, seed=0) (paper channels).

Rows, per scale and scenario (each evaluated on the same seeds as every baseline, CRN):

1. ``paper``: the shipped paper-recipe actor (flat MLP, paper mapping, PPO from scratch);
2. ``+ expert start``: the same flat MLP and paper mapping, cloned from the greedy (DAgger);
3. ``+ features``: the flat MLP on the in-graph system features (training.actors), cloned;
4. ``+ structure``: the shared per-pair network with pooled contexts, paper mapping, cloned;
5. ``+ new mapping``: the same with ``assign`` (S1) / ``pack`` (S2, S3), cloned: our start;
6. ``+ PPO fine-tune``: the shipped actor of our recipe (start, then PPO, model selection).

Rows 2-5 are trained here (cloning only, the recipe's default rounds); rows 1 and 6 are read
from models/ (their training time from the card). Prints a markdown table.

    python benchmarks/ablation.py                              # (10,5) and (20,10), S1-S3
    python benchmarks/ablation.py --scales 10x5 --scenarios 1 --slots 1000

Bounded: ``--slots`` per evaluation (default 2,000 x 4 runs), cloning by the recipe's rounds.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import torch

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from core.evaluate import evaluate_policy  # noqa: E402
from core.policies import BASELINES, make_policy, virtual_action_policy  # noqa: E402
from core.spec import SystemSpec, generate  # noqa: E402
from training.evaluate import onnx_mean_fn, torch_mean_fn  # noqa: E402
from training.expert import clone  # noqa: E402
from training.ppo import make_actor  # noqa: E402
from training.recipes import config, recipe_fields  # noqa: E402

SEED = 4242  # evaluation streams of the ablation (distinct from training and the cards)
#: Rows 2-5: the paper's recipe with the greedy's expert start, the actor and the mapping of
#: the named recipe (its cloning by PPOConfig's default rounds, no PPO).
CLONED = [("+ expert start", "mlp", "paper"), ("+ features", "features", "paper"),
          ("+ structure", "pairs", "paper"), ("+ new mapping", "pairs", "ours")]


def _shipped(models: Path, mid: str):
    """(policy, training minutes, mapping, spec) of a shipped model, or None."""
    folder = models / mid
    if not (folder / "card.json").exists():
        return None
    card = json.loads((folder / "card.json").read_text())
    spec = SystemSpec.model_validate(card["system"])
    fn = onnx_mean_fn(folder / "actor.onnx")
    wall = card.get("training", {}).get("wall_s")
    return (virtual_action_policy(fn, spec, card["scenario"], card["mapping"]),
            None if wall is None else wall / 60, card["mapping"], spec)


def run_case(n: int, m: int, scenario: int, slots: int, models: Path) -> list[dict]:
    spec = generate(n, m, seed=0)
    ev = dict(slots=slots, seed=SEED, num_envs=4)
    base = {name: evaluate_policy(spec, scenario, make_policy(name, spec, scenario), **ev).mean
            for name in BASELINES}
    best = min(base.values())
    rows = []

    def add(row, policy, minutes, mapping):
        mean = evaluate_policy(spec, scenario, policy, **ev).mean
        rows.append({"scale": f"({n},{m})", "scenario": scenario, "row": row, "mapping": mapping,
                     "mean": mean, "vs_best": mean / best, "train_min": minutes,
                     "best_baseline": best})

    shipped = _shipped(models, f"paper-s{scenario}-n{n}-m{m}")
    if shipped is not None and shipped[3].to_json() == spec.to_json():
        add("paper", shipped[0], shipped[1], shipped[2])
    for row, actor_kind, mapping_of in CLONED:
        mapping = recipe_fields(mapping_of, scenario)["mapping"]
        cfg = config("paper", scenario, n, m, mapping=mapping, actor=actor_kind,
                     expert="greedy", init_std=0.05).finalize()
        torch.manual_seed(0)
        actor = make_actor(cfg, spec)
        t0 = time.perf_counter()
        clone(actor, spec, cfg, seed=0)
        minutes = (time.perf_counter() - t0) / 60
        add(row, virtual_action_policy(torch_mean_fn(actor.eval()), spec, scenario, mapping),
            minutes, mapping)
    shipped = _shipped(models, f"s{scenario}-n{n}-m{m}")
    if shipped is not None and shipped[3].to_json() == spec.to_json():
        add("+ PPO fine-tune", shipped[0], shipped[1], shipped[2])
    return rows


def main(argv=None) -> list[dict]:
    p = argparse.ArgumentParser(description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--scales", nargs="+", default=["10x5", "20x10"])
    p.add_argument("--scenarios", nargs="+", type=int, default=[1, 2, 3])
    p.add_argument("--slots", type=int, default=2000)
    p.add_argument("--models", default=str(ROOT / "models"))
    p.add_argument("--json", help="also write the rows here")
    args = p.parse_args(argv)
    torch.set_num_threads(1)
    rows = []
    for scale in args.scales:
        n, m = (int(x) for x in scale.split("x"))
        for scenario in args.scenarios:
            rows += run_case(n, m, scenario, args.slots, Path(args.models))
            print(f"done ({n},{m}) S{scenario}", file=sys.stderr, flush=True)
    print("| scale | S | row | mapping | avg sum MSE | / best baseline | training min |")
    print("|---|---|---|---|---|---|---|")
    for r in rows:
        t = "-" if r["train_min"] is None else f"{r['train_min']:.1f}"
        print(f"| {r['scale']} | {r['scenario']} | {r['row']} | {r['mapping']} | "
              f"{r['mean']:.3f} | {r['vs_best']:.4f} | {t} |")
    if args.json:
        Path(args.json).write_text(json.dumps(rows, indent=2))
    return rows


if __name__ == "__main__":
    main()
