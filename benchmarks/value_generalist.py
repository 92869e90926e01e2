"""One after-state critic for many small systems, learnt from other systems' exact optimum.

``training.value_generalist``'s critic (the ``value`` generalist: a pool of
``generate(N, M, seed=1000 + 17 k + N, gain_levels="transition")`` solved by ``core.optimal``,
flat MLPs fitted to the log of the optimum's after-state values, on features with no system
identity), judged exactly: the ``value`` mapping over every action with that critic, given
each unseen system's constants only, on ``generate(N, M, seed)`` for ``--seeds`` (cost /
optimum), beside the greedy; each member alone, their ensemble (the shipped form), and, with
``--held-out H``, the member that is best on H more draws of the pool's kind (after the
members' joint tune, ``--tune-epochs``, a member alone is only a part of the ensemble)::

    python benchmarks/value_generalist.py --pool 32 --rows 0   # (2,1): one critic, 32 systems
    python benchmarks/value_generalist.py --members 8 --held-out 8  # the shipped recipe
    python benchmarks/value_generalist.py --members 8 --tune-epochs 2  # and the joint tune
    python benchmarks/value_generalist.py --generalist models/generalist-s2value-n2-m1 \
        --seeds 0 1 2 3 4 5 6 7 8 9 10 11 12 13 14

Bounded: ``--pool`` solves and fits, one exact evaluation per system and member; a member
takes about 14 minutes at (2,1) with the defaults, beside another job on the 2 cores.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
sys.path.insert(0, str(Path(__file__).resolve().parent))

from core.optimal import CappedMDP  # noqa: E402
from core.plant import CostTable  # noqa: E402
from core.policies import make_policy  # noqa: E402
from core.spec import generate  # noqa: E402
from critic_lookahead import SCENARIO, Lookahead  # noqa: E402
from training.common import set_torch_threads  # noqa: E402
from training.value_generalist import (ValueGeneralistConfig, exact_ratios,  # noqa: E402
                                       export, learn, pool_seed, pool_system)


def monotone_values(value: np.ndarray) -> np.ndarray:
    """(B, 2^N) after-state values made non-increasing in the delivered set: ``v'(S) = max
    over T >= S of v(T)``, S, T bit masks. The true value has that order (a sensor delivered
    leaves its AoI at 1 instead of tau + 1, and the cost to go grows with every AoI); a critic
    that breaks it can make withholding a delivery look better."""
    out = value.copy()
    n = int(np.log2(value.shape[-1]))
    for bit in range(n):  # superset maxima, one sensor at a time (sum over subsets, with max)
        has = (np.arange(value.shape[-1]) >> bit) & 1 == 1
        out[:, ~has] = np.maximum(out[:, ~has], out[:, has])
    return out


def judge_export(folder: Path, seeds: list[int], aoi_cap: int | None = None) -> dict:
    """The table of an exported generalist (``models/<id>``) baked for each unseen seed, on
    the MDP capped at ``aoi_cap`` (default: its training's cap)."""
    card = json.loads((folder / "card.json").read_text())
    cfg = ValueGeneralistConfig(**card["training"]["config"])
    cap = cfg.aoi_cap if aoi_cap is None else aoi_cap
    specs = [generate(cfg.sensors, cfg.channels, seed=seed, gain_levels="transition")
             for seed in seeds]
    rows = exact_ratios((folder / "actor.onnx").read_bytes(), specs, cfg.scenario, cap)
    print(f"\n({cfg.sensors},{cfg.channels}) transition, scenario {cfg.scenario}, AoI cap "
          f"{cap}, cost / optimum (exact); {card['id']} baked for each system, "
          "onnxruntime through the value mapping\n")
    print("| policy | " + " | ".join(f"seed {seed}" for seed in seeds) + " | mean / worst |")
    print("|---|" + "---|" * (len(seeds) + 1))
    for key, label in (("greedy_over_optimal", "greedy"), ("actor_over_optimal", card["id"])):
        v = [r[key] for r in rows]
        print(f"| {label} | " + " | ".join(f"{x:.4f}" for x in v)
              + f" | {np.mean(v):.4f} / {np.max(v):.4f} |")
    return dict(zip(seeds, rows))


def main(argv=None) -> dict:
    defaults = ValueGeneralistConfig()
    p = argparse.ArgumentParser(description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--sensors", type=int, default=defaults.sensors)
    p.add_argument("--channels", type=int, default=defaults.channels)
    p.add_argument("--pool", type=int, default=defaults.pool, help="training systems")
    p.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2, 3, 4])
    p.add_argument("--rows", type=int, default=defaults.rows,
                   help="after-states of each training system drawn for the fit (0: all)")
    p.add_argument("--export", metavar="MODELS_DIR/ID",
                   help="also write the ensemble as training.value_generalist would")
    p.add_argument("--aoi-cap", type=int,
                   help=f"the MDP's (default {defaults.aoi_cap}; with --generalist, its own)")
    p.add_argument("--epochs", type=int, default=defaults.epochs)
    p.add_argument("--hidden", type=int, default=defaults.hidden)
    p.add_argument("--seed", type=int, default=defaults.seed,
                   help="the first member's initialisation and order (member i: seed + i)")
    p.add_argument("--members", type=int, default=1, help="critics fitted apart, averaged")
    p.add_argument("--tune-epochs", type=int, default=defaults.tune_epochs,
                   help="epochs of the members' joint tune on their decisions (0: none)")
    p.add_argument("--held-out", type=int, default=0,
                   help="draws after the pool, not trained on, to select a member by")
    p.add_argument("--monotone", action="store_true",
                   help="also the ensemble with values made monotone in the delivered set")
    p.add_argument("--generalist", metavar="FOLDER",
                   help="judge this exported value generalist (baked, onnxruntime) instead")
    args = p.parse_args(argv)
    set_torch_threads(1)
    if args.generalist:
        return judge_export(Path(args.generalist), args.seeds, args.aoi_cap)
    args.aoi_cap = defaults.aoi_cap if args.aoi_cap is None else args.aoi_cap
    cfg = ValueGeneralistConfig(
        scenario=SCENARIO, sensors=args.sensors, channels=args.channels, pool=args.pool,
        rows=args.rows, aoi_cap=args.aoi_cap, hidden=args.hidden, members=args.members,
        epochs=args.epochs, seed=args.seed, tune_epochs=args.tune_epochs)
    n, m, cap = args.sensors, args.channels, args.aoi_cap
    start = time.perf_counter()
    critic, record = learn(cfg, log=lambda line: print(line, file=sys.stderr, flush=True))
    if args.export:
        export(critic, cfg, record, Path(args.export).name, Path(args.export).parent)
    members = [[i] for i in range(args.members)]
    judged = members + [list(range(args.members))] * (args.members > 1)
    unseen = [(f"seed {seed}", generate(n, m, seed=seed, gain_levels="transition"))
              for seed in args.seeds]
    held = [(f"held-out {pool_seed(cfg, k)}", pool_system(cfg, k))
            for k in range(args.pool, args.pool + args.held_out)]
    rows = {}
    for name, spec in held + unseen:
        costs = CostTable(spec.plant_matrices())
        mdp = CappedMDP(spec, SCENARIO, cap, costs=costs)
        optimum = mdp.solve().cost
        critic.set_system(spec, costs)
        row = {"greedy": mdp.evaluate(make_policy("greedy", spec, SCENARIO, costs)).cost}
        for use in judged:
            critic.use = use
            row[tuple(use)] = mdp.evaluate(Lookahead(mdp, critic.q, True)).cost
        if args.monotone:
            row["monotone"] = mdp.evaluate(Lookahead(
                mdp, lambda a, c: monotone_values(critic.q(a, c)), True)).cost
        rows[name] = {k: v / optimum for k, v in row.items()}
        print(f"{name}: " + ", ".join(f"{k} {v:.4f}" for k, v in rows[name].items()),
              file=sys.stderr, flush=True)
    names = [name for name, _ in unseen]
    held_names = [name for name, _ in held]
    labels = {"greedy": "greedy"}
    labels.update({(i,): f"member {i} (seed {args.seed + i})" for i in range(args.members)})
    labels[tuple(range(args.members))] = (f"ensemble of {args.members}" if args.members > 1
                                          else labels[(0,)])
    if args.monotone:
        labels["monotone"] = "the same, values made monotone in the delivered set"
    if held:
        best = min(members, key=lambda use: np.mean([rows[h][tuple(use)] for h in held_names]))
        labels["selected"] = f"selected on the held-out systems: member {best[0]}"
        for name in rows:
            rows[name]["selected"] = rows[name][tuple(best)]
    print(f"\n({n},{m}) transition, scenario {SCENARIO}, AoI cap {cap}, cost / optimum (exact); "
          f"critics from the optimum of {args.pool} other systems, {args.epochs} epochs, hidden "
          f"{args.hidden}, {time.perf_counter() - start:.0f} s\n")
    held_col = ["held-out mean / worst"] if held else []
    print("| policy | " + " | ".join(held_col + names) + " | mean / worst |")
    print("|---|" + "---|" * (len(names) + len(held_col) + 1))
    for key, label in labels.items():
        h = [rows[x][key] for x in held_names]
        v = [rows[x][key] for x in names]
        print(f"| {label} | " + (f"{np.mean(h):.4f} / {np.max(h):.4f} | " if held else "")
              + " | ".join(f"{x:.4f}" for x in v) + f" | {np.mean(v):.4f} / {np.max(v):.4f} |")
    return rows


if __name__ == "__main__":
    main()
