"""Evaluate trained allocators against every baseline: ``python -m training.evaluate``.

Average sum MSE over ``--slots`` (default 10,000, the paper's) slots in ``--num-envs`` runs,
all policies on the same seeds (common random numbers, ``core.evaluate``), with the lower
bounds of ``core.policies.lower_bounds``. Prints a table and writes JSON::

    python -m training.evaluate --checkpoint runs/s3-n10-m5/checkpoint.pt --out eval.json
    python -m training.evaluate --checkpoint runs/s1-n6-m3/checkpoint.pt \\
        --dqn runs/s1-n6-m3-dqn/checkpoint.pt
    python -m training.evaluate --onnx models/s3-n10-m5/actor.onnx      # a shipped model
    python -m training.evaluate --system sys.json --scenario 2           # baselines only
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
from pathlib import Path

import numpy as np
import torch
from tqdm import tqdm

from core.artifact import open_session
from core.cli import user_errors
from core.evaluate import evaluate_policy
from core.policies import BASELINES, lower_bounds, make_policy, virtual_action_policy
from core.spec import SystemSpec
from training.common import atomic_write_json, set_torch_threads

DEFAULT_SLOTS = 10_000
DEFAULT_SEED = 12345  # evaluation streams, distinct from every training rollout seed
DEFAULT_NUM_ENVS = 4


def torch_mean_fn(actor):
    """numpy (aoi, csi) -> numpy virtual action mean, from a torch Actor."""
    def fn(aoi, csi):
        with torch.no_grad():
            return actor.mean(torch.from_numpy(aoi), torch.from_numpy(csi)).numpy()
    return fn


def onnx_mean_fn(path):
    """numpy (aoi, csi) -> virtual action mean, from an exported actor.onnx (onnxruntime)."""
    sess = open_session(path)

    def fn(aoi, csi):
        return sess.run(["action"], {"aoi": aoi, "csi": csi})[0]
    return fn


def _cache_key(spec: SystemSpec, scenario: int, name: str, slots: int, seed: int,
               num_envs: int) -> str:
    import hashlib
    digest = hashlib.sha256(spec.to_json().encode()).hexdigest()[:16]
    return f"{digest}|s{scenario}|{name}|{slots}|{seed}|{num_envs}"


def evaluate_all(spec: SystemSpec, scenario: int, learned: dict | None = None, *,
                 mapping: str = "proposed", slots: int = DEFAULT_SLOTS,
                 seed: int = DEFAULT_SEED, num_envs: int = DEFAULT_NUM_ENVS,
                 baselines=BASELINES, cache=None, progress: bool = False) -> dict:
    """Evaluate learned policies and the baselines on the same seeds.

    Parameters
    ----------
    learned : {name: core.policies-style policy}, e.g. {"ppo": virtual_action_policy(...)}.
    mapping : the learned policies' Scenario-2 mapping (only recorded; policies return real
        allocations, so the baselines are the same for both mappings).
    cache : optional JSON file of baseline results keyed by (system hash, scenario, policy,
        slots, seed, num_envs): a baseline is deterministic given these, so e.g. the
        Scenario-2 proposed and naive cards share one greedy run (slow at (20,10)).
    progress : a progress bar over every slot to run (on a terminal), with its time left.

    Returns
    -------
    dict with ``slots``, ``seed``, ``num_envs``, ``results`` {name: {mean, ci95, wall_s}},
    ``lower_bounds``, ``best_baseline`` and, per learned policy, ``vs_best_baseline`` (relative
    difference, negative = better) and ``gap_to_lower_bound`` (relative to the largest bound).
    """
    policies = dict(learned or {})
    for name in baselines:
        policies[name] = make_policy(name, spec, scenario)
    results = {}
    store = {}
    if cache is not None and Path(cache).exists():
        store = json.loads(Path(cache).read_text())
    keys = {name: _cache_key(spec, scenario, name, slots, seed, num_envs) for name in policies}
    todo = [name for name in policies if not (name in baselines and keys[name] in store)]
    bar = tqdm(total=slots * len(todo), unit="slot", desc="evaluating", leave=False,
               disable=None if progress else True)
    for name, policy in policies.items():
        key = keys[name]
        if name not in todo:
            results[name] = dict(store[key], cached=True)
            continue
        t0 = time.perf_counter()
        bar.set_postfix_str(name)
        r = evaluate_policy(spec, scenario, policy, slots=slots, seed=seed, num_envs=num_envs,
                            progress=bar.update)
        results[name] = {"mean": r.mean, "ci95": list(r.ci95),
                         "wall_s": round(time.perf_counter() - t0, 2)}
        if cache is not None and name in baselines:
            fresh = json.loads(Path(cache).read_text()) if Path(cache).exists() else {}
            fresh[key] = _json_safe(results[name])
            atomic_write_json(cache, fresh)
    bar.close()
    bounds = lower_bounds(spec, scenario)
    best_name = min(baselines, key=lambda k: results[k]["mean"]) if baselines else None
    out = {"scenario": scenario, "mapping": mapping, "slots": slots, "seed": seed,
           "num_envs": num_envs, "results": results, "lower_bounds": bounds,
           "best_baseline": best_name}
    bound = max(bounds.values())
    for name in learned or {}:
        mean = results[name]["mean"]
        entry = {"gap_to_lower_bound": (mean - bound) / bound}
        if best_name is not None:
            best = results[best_name]["mean"]
            entry["vs_best_baseline"] = (mean - best) / best
            entry["vs_round_robin"] = (mean - results["round_robin"]["mean"]) / results["round_robin"]["mean"] \
                if "round_robin" in results else None
        out.setdefault("comparison", {})[name] = entry
    return _json_safe(out)


def _json_safe(obj):
    if isinstance(obj, dict):
        return {k: _json_safe(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_json_safe(v) for v in obj]
    if isinstance(obj, float) and not math.isfinite(obj):
        return str(obj)
    if isinstance(obj, np.generic):
        return _json_safe(obj.item())
    return obj


def format_table(report: dict) -> str:
    lines = [f"scenario {report['scenario']} ({report['mapping']} mapping), "
             f"{report['slots']} slots x {report['num_envs']} runs, seed {report['seed']}",
             f"{'policy':<14} {'avg sum MSE':>14} {'95% CI':>25}"]
    for name, r in sorted(report["results"].items(), key=lambda kv: float(kv[1]["mean"])):
        lo, hi = (float(x) for x in r["ci95"])
        lines.append(f"{name:<14} {float(r['mean']):>14.4f}   [{lo:>10.4f}, {hi:>10.4f}]")
    for name, value in report["lower_bounds"].items():
        lines.append(f"{'bound ' + name:<14} {value:>14.4f}")
    for name, c in report.get("comparison", {}).items():
        lines.append(f"{name}: {100 * c['vs_best_baseline']:+.2f}% vs best baseline "
                     f"({report['best_baseline']}), {100 * c['gap_to_lower_bound']:+.2f}% "
                     "above the lower bound")
    return "\n".join(lines)


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m training.evaluate", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--checkpoint", action="append", default=[],
                   help="PPO checkpoint (repeatable; same system and scenario)")
    p.add_argument("--dqn", help="DQN checkpoint (scenario 1)")
    p.add_argument("--onnx", action="append", default=[],
                   help="exported actor.onnx next to its card.json (repeatable)")
    p.add_argument("--system", help="system spec JSON (baselines only, or to override)")
    p.add_argument("--scenario", type=int, choices=(1, 2, 3))
    p.add_argument("--slots", type=int, default=DEFAULT_SLOTS)
    p.add_argument("--seed", type=int, default=DEFAULT_SEED)
    p.add_argument("--num-envs", type=int, default=DEFAULT_NUM_ENVS)
    p.add_argument("--out", help="write the JSON report here")
    p.add_argument("--baseline-cache", help="JSON cache of baseline results (see evaluate_all)")
    return p


def main(argv=None) -> dict:
    args = build_parser().parse_args(argv)
    with user_errors(args.system):
        return _main(args)


def _main(args) -> dict:
    set_torch_threads(1)
    learned, spec, scenario, mapping = {}, None, args.scenario, "proposed"

    def adopt(s, sc, mp):
        nonlocal spec, scenario, mapping
        if spec is not None and s.to_json() != spec.to_json():
            raise SystemExit("all policies must be trained on the same system")
        if scenario is not None and sc != scenario:
            raise SystemExit(f"scenario mismatch: {sc} vs {scenario}")
        spec, scenario, mapping = s, sc, mp

    from training.ppo import load_actor
    for path in args.checkpoint:
        actor, cfg, s = load_actor(path)
        adopt(s, cfg.scenario, cfg.mapping)
        name = "ppo" if len(args.checkpoint) == 1 else f"ppo:{Path(path).parent.name}"
        learned[name] = virtual_action_policy(torch_mean_fn(actor), s, cfg.scenario, cfg.mapping)
    for path in args.onnx:
        card = json.loads((Path(path).parent / "card.json").read_text())
        s = SystemSpec.model_validate(card["system"])
        adopt(s, card["scenario"], card["mapping"])
        name = "ppo" if len(args.onnx) == 1 and not args.checkpoint else f"onnx:{card['id']}"
        learned[name] = virtual_action_policy(onnx_mean_fn(path), s, card["scenario"], card["mapping"])
    if args.dqn:
        from training.dqn import load_dqn_policy
        policy, s = load_dqn_policy(args.dqn)
        adopt(s, 1, mapping)
        learned["dqn"] = policy
    if args.system:
        s = SystemSpec.load(args.system)
        spec = s
    if spec is None or scenario is None:
        raise SystemExit("give --checkpoint/--onnx/--dqn, or --system with --scenario")
    report = evaluate_all(spec, scenario, learned, mapping=mapping, slots=args.slots,
                          seed=args.seed, num_envs=args.num_envs, cache=args.baseline_cache,
                          progress=True)
    print(format_table(report))
    if args.out:
        atomic_write_json(args.out, report)
    return report


if __name__ == "__main__":
    main(sys.argv[1:])
